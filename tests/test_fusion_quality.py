"""orientation_<id>.csv's quality columns: mag_calibrated, mag_used, heading_settled (fusion/quality.py)."""
import csv

import numpy as np
from gyromag.acquire.sim import scenarios
from gyromag.acquire.wire import encode_samples
from gyromag.fusion.orientation import FLAG_ACC, FLAG_MAG, FLAG_MAG_DISTURBED
from gyromag.fusion.quality import orientation_quality
from gyromag.viz.cli import main


def test_settled_after_settle_s_of_accepted_field_and_again_after_a_long_rejection():
    fs = 100
    t = np.arange(60 * fs) / fs
    flags = np.full(len(t), FLAG_MAG | FLAG_ACC, np.uint8)
    flags[:50] = FLAG_ACC  # no field yet
    flags[10 * fs:15 * fs] = FLAG_MAG_DISTURBED | FLAG_ACC  # 5 s rejected: shorter than recovery_s
    flags[30 * fs:55 * fs] = FLAG_MAG_DISTURBED  # 25 s rejected: the field is taken as it is at 20 s
    q = orientation_quality(t, flags, True, settle_s=0.3, recovery_s=20.0)
    settled, used = q["heading_settled"], q["mag_used"]
    assert (q["mag_calibrated"] == 1).all()
    assert used[:50].sum() == 0 and used[10 * fs:15 * fs].sum() == 0 and used[20 * fs] == 1
    first = int(np.argmax(settled == 1))
    assert first == 50 + 29  # 0.3 s (30 samples) of accepted field after the first 0.5 s
    assert settled[first:30 * fs].all()  # through the 5 s rejection
    assert settled[30 * fs:50 * fs - 1].all()  # until the run reaches recovery_s
    assert not settled[50 * fs - 1:55 * fs + 29].any()  # re-set at 50 s: not settled until 0.3 s accepted again
    assert settled[55 * fs + 29:].all()
    assert not orientation_quality(t, flags, False, 0.3, 20.0)["heading_settled"].any()


def _bin(path, s):
    path.write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                    s["mag_uT"]).tobytes())
    return path


def _orientation(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


def test_process_flags_a_disturbed_field_and_an_uncalibrated_sensor(tmp_path):
    s = scenarios.generate("walk-park", seed=1, duration_s=40.0).samples.copy()
    m2 = s["sensor_id"] == 2
    t = s["device_time_s"]
    win = m2 & (t > 25.0) & (t < 29.0)
    s["mag_uT"][win] += [60.0, 0.0, 0.0]  # a magnet beside the shank for 4 s
    assert main(["process", str(_bin(tmp_path / "walk.bin", s)), "--out", str(tmp_path / "o")]) == 0
    head, a = _orientation(tmp_path / "o" / "orientation_2.csv")
    assert head == ["device_time_s", "qw", "qx", "qy", "qz", "mag_calibrated", "mag_used", "heading_settled"]
    tt, used, settled = a[:, 0], a[:, 6], a[:, 7]
    assert (a[:, 5] == 1).all()
    inside = (tt > 25.05) & (tt < 28.95)
    assert used[inside].mean() < 0.05 and used[(tt > 5) & ~inside].mean() > 0.9
    assert settled[0] == 0 and settled[tt > 2].all()  # a 4 s rejection does not unsettle the heading
    _, a1 = _orientation(tmp_path / "o" / "orientation_1.csv")
    assert a1[a1[:, 0] > 5, 6].mean() > 0.9

    still = scenarios.generate("static", seed=0, duration_s=5.0).samples
    assert main(["process", str(_bin(tmp_path / "still.bin", still)), "--out", str(tmp_path / "s")]) == 0
    _, b = _orientation(tmp_path / "s" / "orientation_1.csv")
    assert (b[:, 5] == 0).all() and (b[:, 7] == 0).all()  # never rotated: not calibrated, never settled
