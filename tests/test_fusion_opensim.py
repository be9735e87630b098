"""process --opensim: orientations.sto and knee.mot, read by a parser written to OpenSim's documented
formats (a header of key=value lines ended by "endheader", tab-separated columns, a time column first;
OpenSense's orientations: DataType=Quaternion, one "<body>_imu" column per IMU of "w,x,y,z" cells)."""
import csv

import numpy as np
import pytest
from gyromag.acquire.sim import scenarios
from gyromag.acquire.wire import encode_samples
from gyromag.fusion import quat
from gyromag.fusion.opensim import Q_GROUND_ENU, to_ground
from gyromag.viz.cli import main


def parse_opensim(path):
    """(header dict, first line if it names the file, column labels, rows of cells)."""
    with open(path, encoding="ascii") as f:
        lines = f.read().split("\n")
    end = lines.index("endheader")
    head, name = {}, None
    for i, line in enumerate(lines[:end]):
        if "=" in line:
            k, v = line.split("=", 1)
            head[k] = v
        elif i == 0:
            name = line
        else:
            assert line == "", line
    labels = lines[end + 1].split("\t")
    rows = [ln.split("\t") for ln in lines[end + 2:] if ln]
    assert all(len(r) == len(labels) for r in rows)
    return head, name, labels, rows


def _csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def test_ground_frame_is_y_up_with_x_east():
    up = quat.to_matrix(to_ground(np.array([[1.0, 0, 0, 0]])))[0]  # a sensor flat, its axes on ENU
    np.testing.assert_allclose(up @ [0, 0, 1], [0, 1, 0], atol=1e-15)  # sensor z (up) -> ground Y
    np.testing.assert_allclose(up @ [1, 0, 0], [1, 0, 0], atol=1e-15)  # east -> X
    np.testing.assert_allclose(up @ [0, 1, 0], [0, 0, -1], atol=1e-15)  # north -> -Z


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A walk as a .bin (no host times; the shank's clock 0.37 s ahead), processed with --opensim."""
    d = tmp_path_factory.mktemp("osim")
    sim = scenarios.generate("walk-park", seed=0, duration_s=40.0)
    s = sim.samples
    (d / "walk.bin").write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"],
                                                s["gyro_dps"], s["mag_uT"]).tobytes())
    assert main(["process", str(d / "walk.bin"), "--out", str(d / "o"), "--opensim"]) == 0
    return sim, d / "o"


def test_orientations_sto_is_opensense_format_on_the_thighs_time(walk):
    sim, out = walk
    head, _, labels, rows = parse_opensim(out / "orientations.sto")
    assert head["DataType"] == "Quaternion" and head["version"] == "3" and head["OpenSimVersion"]
    assert float(head["DataRate"]) == pytest.approx(100.0, rel=1e-3)
    assert labels == ["time", "femur_r_imu", "tibia_r_imu"]
    t = np.array([float(r[0]) for r in rows])
    q = {k: np.array([[float(v) for v in r[i].split(",")] for r in rows]) for i, k in ((1, "th"), (2, "sh"))}
    for v in q.values():
        assert v.shape == (len(rows), 4)
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-8)
    # the thigh's rows are orientation_1.csv's samples (the shank's data reaches nearly all), in Y-up ground
    _, o1 = _csv(out / "orientation_1.csv")
    t1 = np.array([float(r[0]) for r in o1])
    assert np.isin(t, t1).all() and len(t) >= 0.98 * len(t1) and (np.diff(t) > 0).all()
    q1 = np.array([[float(v) for v in r[1:5]] for r in o1])[np.isin(t1, t)]
    back = quat.mul(quat.conj(Q_GROUND_ENU), q["th"])
    np.testing.assert_allclose(np.abs(np.sum(back * q1, axis=1)), 1.0, atol=1e-8)
    # one common time base: thigh-to-shank rotation against the truth at the same true time
    tr1, tr2 = sim.truth[1], sim.truth[2]
    true_t = np.interp(t, tr1.device_time_s, tr1.t_s)
    rel_est = quat.angle_rad(quat.mul(quat.conj(q["th"]), q["sh"]))

    def rel_true(shift_s):
        a = quat.interp(tr1.t_s, tr1.q_world_sensor, true_t)
        b = quat.interp(tr2.t_s, tr2.q_world_sensor, true_t + shift_s)
        return quat.angle_rad(quat.mul(quat.conj(a), b))

    gait = true_t > 8.0
    err = np.degrees(rel_est - rel_true(0.0))[gait]
    assert np.sqrt(np.mean(err ** 2)) < 3.0
    slipped = np.degrees(rel_est - rel_true(0.37))[gait]  # what the raw clocks would have paired
    assert np.sqrt(np.mean(slipped ** 2)) > 10.0


def test_knee_mot_is_opensim_storage_with_knee_csv_values(walk):
    _, out = walk
    head, name, labels, rows = parse_opensim(out / "knee.mot")
    assert name == "knee" and head["version"] == "1" and head["inDegrees"] == "yes"
    assert int(head["nRows"]) == len(rows) and int(head["nColumns"]) == len(labels) == 4
    assert labels == ["time", "knee_flexion_r", "knee_adduction_r", "knee_rotation_r"]
    _, knee = _csv(out / "knee.csv")
    want = np.array([[float(c) for c in r] for r in knee if r[1] != ""])
    got = np.array([[float(c) for c in r] for r in rows])
    np.testing.assert_array_equal(got, want)  # the same numbers, the same rows (where the shank reaches)
    assert got[:, 1].max() > 40  # a walking knee flexes


def test_one_sensor_writes_no_opensim_files_and_says_so(tmp_path, capsys):
    s = scenarios.generate("static", seed=0, duration_s=5.0).samples
    p = tmp_path / "one.bin"
    p.write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                 s["mag_uT"]).tobytes())
    assert main(["process", str(p), "--out", str(tmp_path / "o"), "--opensim"]) == 0
    err = capsys.readouterr().err
    assert "--opensim: no orientations.sto or knee.mot" in err
    assert not (tmp_path / "o" / "orientations.sto").exists() and not (tmp_path / "o" / "knee.mot").exists()
