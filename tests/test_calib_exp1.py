"""gyromag reproduce exp1 --quick: writes the table and a readable .rrd, production filter meets its target."""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from gyromag.calib import exp1


def test_exp1_quick(tmp_path):
    assert exp1.main(argparse.Namespace(out=str(tmp_path), quick=True)) == 0
    md = (tmp_path / "exp1.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| jig-park")]
    assert len(rows) == 6
    prod = next(r for r in rows if "production" in r).split("|")
    ell = next(r for r in rows if "axis-aligned" in r).split("|")
    assert float(prod[3]) <= 1.2 * float(ell[3])  # heading error target
    conv_rot_s = float(prod[6].split("(")[1].rstrip(") "))
    assert conv_rot_s <= 30.0
    rrd = tmp_path / "exp1.rrd"
    rerun = Path(sys.executable).with_name("rerun")
    r = subprocess.run([str(rerun), "rrd", "print", "-v", str(rrd)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for plane in ("xy", "yz", "zx"):
        assert f"/jig-park/{plane}/corrected" in r.stdout and f"/jig-park/{plane}/raw" in r.stdout


def test_production_on_sim_floor28_with_2dps_bias_and_1khz():
    from gyromag.calib import batch_fit
    from gyromag.calib.evaluate import scores
    from gyromag.calib.production import ProductionCalibrator

    for ov in (dict(gyro_bias_dps=(2.0, -2.0, 2.0)), dict(fs_hz=1000.0)):
        d = exp1.jig_data("jig-floor28", **ov)
        cal = ProductionCalibrator(d["fs_hz"])
        cal.update(d["t_s"], d["gyro_dps"], d["mag_uT"])
        res = cal.result()
        assert res.converged, res.reason
        assert exp1.rotation_s_before(d, res.converged_at_s) <= 30.0
        h = scores(res, d["mag_uT"], d["m_true"], d["q"])["heading_rms_deg"]
        e = scores(batch_fit.fit_ellipsoid_aligned(d["mag_uT"]), d["mag_uT"], d["m_true"], d["q"])["heading_rms_deg"]
        assert h <= 1.2 * e


def test_production_converges_walking_indoors_on_sim():
    import numpy as np
    from gyromag.acquire.samples import by_sensor
    from gyromag.acquire.sim import scenarios
    from gyromag.calib.evaluate import scores
    from gyromag.calib.production import ProductionCalibrator

    sim = scenarios.generate("walk-floor28", seed=0)
    for sid, rows in by_sensor(sim.samples).items():
        tr = sim.truth[sid]
        M = np.rint(rows["mag_uT"] / 0.15) * 0.15
        g = np.rint(rows["gyro_dps"] * 16.4) / 16.4
        cal = ProductionCalibrator(sim.fs_hz)
        cal.update(rows["device_time_s"], g, M)
        res = cal.result()
        assert res.converged, (sid, res.reason)
        assert scores(res, M, tr.m_unit, tr.q_world_sensor)["heading_rms_deg"] < 4.0
