"""gyromag calibrate: JSON output, calibration file, and one-line errors on bad input."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from gyromag.acquire.wire import encode_samples
from gyromag.calib import jigsim, load_calibration

CLI = [sys.executable, "-c", "import sys; from gyromag.viz.cli import main; sys.exit(main())"]


def _bin(tmp_path, sim, sid=1):
    n = len(sim.t_s)
    frames = encode_samples(sid, np.arange(n), (sim.t_s * 1e6).astype(np.int64), np.zeros((n, 3)),
                            sim.gyro_dps, sim.mag_uT)
    p = tmp_path / "jig.bin"
    p.write_bytes(frames.tobytes())
    return p


def _run(*args):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=240)


def test_calibrate_json_and_file(tmp_path):
    p = _bin(tmp_path, jigsim.jig_site("jig-park"))
    out = tmp_path / "cal.json"
    r = _run("calibrate", str(p), "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)  # stdout is ONLY the JSON
    s = doc["sensors"]["1"]
    assert s["converged"] and len(s["gain"]) == 3 and np.array(s["matrix"]).shape == (3, 3)
    assert np.allclose(np.array(s["matrix"]), np.diag(1 / np.array(s["gain"])))
    assert load_calibration(out)[1].method == "ekf"
    r2 = _run("calibrate", str(p), "--method", "ekf-prior", "--prior", str(out), "--json")
    assert r2.returncode == 0, r2.stderr
    assert json.loads(r2.stdout)["sensors"]["1"]["converged"]


def test_calibrate_json_is_accepted_as_a_calibration_file(tmp_path):
    """`calibrate --json > cal.json` then `--prior cal.json` / `--calibration cal.json`."""
    p = _bin(tmp_path, jigsim.jig_site("jig-park"))
    r = _run("calibrate", str(p), "--json")
    assert r.returncode == 0, r.stderr
    printed = tmp_path / "printed.json"
    printed.write_text(r.stdout)
    assert load_calibration(printed)[1].converged
    r2 = _run("calibrate", str(p), "--method", "ekf-prior", "--prior", str(printed), "--json")
    assert r2.returncode == 0 and "Traceback" not in r2.stderr, r2.stderr
    out = tmp_path / "cal.json"
    r3 = _run("calibrate", str(p), "--out", str(out))
    assert r3.returncode == 0, r3.stderr
    assert json.loads(out.read_text()) == json.loads(r.stdout)  # one document, printed or written


def test_calibrate_errors_are_one_line(tmp_path):
    p = _bin(tmp_path, jigsim.jig_site("jig-park", seg_s=2.0))
    for args in (["calibrate", str(p), "--method", "ekf-prior"],
                 ["calibrate", str(tmp_path / "missing.bin")],
                 ["calibrate", str(p), "--method", "ekf-prior", "--prior", str(p)]):
        r = _run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 1000)
    r = _run("calibrate", str(junk))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_unconverged_calibration_file_is_safe_to_apply(tmp_path):
    """A sensor that never turned: the file holds no correction (converged false, the reason, the
    estimate only as a diagnostic), and `process --calibration` says so in one line and uses the raw field."""
    from types import SimpleNamespace

    from gyromag.calib import apply_calibration

    rng = np.random.default_rng(3)
    n = 3000
    mag = np.array([20.0, 5.0, -40.0]) + rng.normal(0, 0.4, (n, 3))
    sim = SimpleNamespace(t_s=np.arange(n) / 100.0, gyro_dps=rng.normal(0, 0.1, (n, 3)), mag_uT=mag)
    p = _bin(tmp_path, sim, sid=7)
    out = tmp_path / "cal.json"
    r = _run("calibrate", str(p), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)["sensors"]["7"]
    assert s["converged"] is False and s["reason"]
    assert "rotat" in s["reason"] and "no correction" in s["reason"]
    assert np.allclose(s["offset"], 0.0) and np.allclose(s["gain"], np.linalg.norm(mag, axis=1).mean(), rtol=1e-3)
    res = load_calibration(out)[7]
    m = apply_calibration(res, mag)
    np.testing.assert_allclose(m, mag / np.linalg.norm(mag, axis=1, keepdims=True), atol=1e-12)  # the raw direction
    r2 = _run("process", str(p), "--out", str(tmp_path / "proc"), "--calibration", str(out))
    assert r2.returncode == 0, r2.stderr
    lines = [ln for ln in r2.stderr.splitlines() if "did not converge" in ln]
    assert len(lines) == 1 and "sensor 7" in lines[0] and "raw field" in lines[0]
