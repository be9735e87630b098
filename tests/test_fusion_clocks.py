"""The thigh's and shank's clocks without host times (fusion/clocks.py): the frames' order in one
stream, the user's word (--clocks synced, --clock-offset ID=SECONDS), the motion, and a clear
line when none of them tells."""
from __future__ import annotations

import re

import numpy as np
import pytest
from gyromag.acquire.samples import by_sensor
from gyromag.acquire.sim import scenarios
from gyromag.acquire.wire import encode_samples
from gyromag.fusion.scan import scan
from gyromag.fusion.stream_order import OrderBrackets, order_line
from gyromag.viz.cli import main


def _bin(path, s):
    path.write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                    s["mag_uT"]).tobytes())
    return path


def _renumbered(s, ids):
    out = s.copy()
    for old, new in ids.items():
        out["sensor_id"][s["sensor_id"] == old] = new
    return out


def _flexion_rmse(sim, path):
    import csv

    with open(path) as f:
        rows = list(csv.reader(f))
    k = np.array([[float(c) if c else np.nan for c in r[:2]] for r in rows[1:]])
    walking = k[:, 0] >= sim.truth[1].device_time_s[0] + 8.0
    e = k[walking, 1] - np.interp(k[walking, 0], sim.knee["t_s"], sim.knee["knee_deg"])
    return float(np.sqrt(np.nanmean(e ** 2))), float(np.isfinite(e).mean())


@pytest.fixture(scope="module")
def walk():
    return scenarios.generate("walk-park", seed=5, duration_s=40.0, clock_offset_s={2: 0.37}, clock_drift_ppm={2: 40.0})


def test_the_frames_order_brackets_the_offset_chunk_by_chunk(walk):
    """The brackets gathered in chunks of any size give the same line, within a frame period of
    the truth; the order of frames sorted by sensor tells nothing."""
    s = walk.samples
    true = float(np.interp(20.0, walk.truth[1].t_s, walk.truth[2].device_time_s) - 20.0)
    lines = []
    for rows in (len(s), 997, 64):
        br = OrderBrackets()
        for i in range(0, len(s), rows):
            br.add(s["sensor_id"][i:i + rows], s["device_time_s"][i:i + rows])
        a = order_line(br, 1, 2)
        assert a.found and a.method == "order", a
        lines.append(float(a.offset_at_s(20.0)))
    assert max(lines) - min(lines) < 1e-9 and abs(lines[0] - true) <= 0.006, (lines, true)
    by_id = s[np.argsort(s["sensor_id"], kind="stable")]
    br = OrderBrackets()
    br.add(by_id["sensor_id"], by_id["device_time_s"])
    a = order_line(br, 1, 2)
    assert not a.found and "do not interleave" in a.reason


def test_sensors_that_stamp_the_same_instants_share_one_clock(walk, tmp_path, capsys):
    """Synchronised sensors (one logger, or clocks synced before the walk) stamp the same
    instants: the brackets alone put the offset half a frame off, the shared stamps say 0. Two
    clocks that differ (the walk fixture's 0.37 s and 40 ppm) are not taken for one."""
    sim = scenarios.generate("walk-park", seed=5, duration_s=40.0, clock_offset_s=0.0, clock_drift_ppm=0.0)
    a = order_line(scan([sim.samples]).order, 1, 2)
    assert a.found and a.shared and a.offset_s == 0.0 and a.drift_ppm == 0.0, a
    b = order_line(scan([walk.samples]).order, 1, 2)
    assert b.found and not b.shared and abs(b.offset_at_s(20.0) - 0.37) < 0.011, b
    assert main(["process", str(_bin(tmp_path / "x.bin", sim.samples)), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "the two sensors stamp the same instants, one clock" in err and "offset +0.0000 s" in err, err


def test_the_frames_order_of_two_recordings_one_after_the_other_is_refused(walk):
    """A stream whose order does not follow one pair of clocks: the second half's shank frames
    sit 5 s later in the stream than their clock says."""
    s = walk.samples.copy()
    late = (s["sensor_id"] == 2) & (s["device_time_s"] > 20.0)
    s["device_time_s"][late] -= 5.0
    rs = scan([s])
    a = order_line(rs.order, 1, 2)
    assert not a.found and "does not follow one pair of clocks" in a.reason, a


def test_ids_9_and_5_with_the_shanks_clock_ahead_in_a_bin(walk, tmp_path, capsys):
    s = _renumbered(walk.samples, {1: 9, 2: 5})
    path = _bin(tmp_path / "walk.bin", s)
    assert main(["process", str(path), "--thigh", "9", "--shank", "5", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert re.search(r"sensor 5's clock aligned to sensor 9's from the frames' order in the stream", err), err
    rmse, cover = _flexion_rmse(walk, tmp_path / "o" / "knee.csv")
    assert cover > 0.99 and rmse < 2.0, (rmse, cover)


def test_the_users_word_pairs_files_without_order_or_host_times(walk, tmp_path, capsys):
    """One .bin per sensor: --clock-offset says where the shank's clock is, and is used as given
    (a wrong word gives a worse knee, which shows it is used)."""
    per = by_sensor(walk.samples)
    files = [str(_bin(tmp_path / f"s{sid}.bin", per[sid])) for sid in (1, 2)]
    true = float(np.interp(20.0, walk.truth[1].t_s, walk.truth[2].device_time_s) - 20.0)
    assert main(["process", *files, "--clock-offset", f"2={true}", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert f"sensor 2's clock taken as {true:+.4f} s from sensor 1's, as given" in err, err
    good, cover = _flexion_rmse(walk, tmp_path / "o" / "knee.csv")
    assert cover > 0.99 and good < 2.0
    assert main(["process", *files, "--clocks", "synced", "--out", str(tmp_path / "w")]) == 0
    wrong, _ = _flexion_rmse(walk, tmp_path / "w" / "knee.csv")  # 0.37 s off: the knee shows it
    assert wrong > good + 5.0, (good, wrong)


@pytest.mark.parametrize("args, says", [
    (["--clock-offset", "2"], "--clock-offset 2: give ID=SECONDS"),
    (["--clock-offset", "x=1"], "--clock-offset x=1: give ID=SECONDS"),
    (["--clock-offset", "7=0.1"], "--clock-offset 7=...: sensor 7 is not in the input (sensors: 1, 2)"),
    (["--clock-offset", "2=0.1", "--clock-offset", "2=0.2"], "--clock-offset given twice for sensor 2"),
])
def test_a_bad_clock_option_is_one_line(walk, tmp_path, capsys, args, says):
    path = _bin(tmp_path / "walk.bin", walk.samples[:2000])
    for cmd in (["process", str(path), "--out", str(tmp_path / "o")], ["replay", str(path), "--speed", "max",
                                                                        "--save", str(tmp_path / "r.rrd")]):
        assert main(cmd + args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
