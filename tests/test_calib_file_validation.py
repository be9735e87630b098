"""Calibration files hold only what can be applied: no NaN literals, no non-finite, singular or
misshapen matrices, no zero uncertainty; read or written, a bad one is a one-line error. Column
maps with impossible values are one-line errors too."""
from __future__ import annotations

import json

import numpy as np
import pytest
from gyromag.acquire.errors import UserError
from gyromag.acquire.sim import scenarios
from gyromag.acquire.sim.stream import build_stream, write_session_log
from gyromag.calib import batch_fit, load_calibration, save_calibration
from gyromag.calib.result import from_diag, safe_to_apply
from gyromag.viz.cli import main


def _good_entry() -> dict:
    g = [45.0, 46.0, 44.0]
    return {"gain": g, "offset": [1.0, -2.0, 3.0], "matrix": np.diag(1 / np.array(g)).tolist(), "converged": True,
            "coverage": 0.9, "cov": (np.eye(6) * 0.01).tolist(), "model": "diag", "method": "ekf"}


def _file(tmp_path, name: str, entry: dict | None = None, text: str | None = None):
    p = tmp_path / name
    if text is None:
        text = json.dumps({"format": "gyromag-calibration", "version": 1, "sensors": {"1": entry, "2": entry}})
    p.write_text(text)
    return p


BAD = {
    "nan-matrix": lambda e: e.update(matrix=[[float("nan")] * 3] * 3),
    "zero-matrix": lambda e: e.update(matrix=[[0.0] * 3] * 3),
    "singular": lambda e: e.update(matrix=[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0.0]]),
    "2x2": lambda e: e.update(matrix=[[1.0, 0.0], [0.0, 1.0]]),
    "ragged": lambda e: e.update(matrix=[[1.0, 0.0, 0.0], [0.0, 1.0]]),
    "zero-gain": lambda e: e.update(gain=[0.0, 45.0, 45.0]),
    "inf-offset": lambda e: e.update(offset=[1e400, 0, 0]),
    "zero-cov": lambda e: e.update(cov=np.zeros((6, 6)).tolist()),
    "short-gain": lambda e: e.update(gain=[45.0, 45.0]),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_reading_a_bad_calibration_file_is_one_line(tmp_path, kind):
    e = _good_entry()
    BAD[kind](e)
    p = _file(tmp_path, f"{kind}.json", e)
    with pytest.raises(UserError) as err:
        load_calibration(p)
    msg = str(err.value)
    assert "\n" not in msg and ("sensor 1" in msg or "damaged" in msg or "not JSON" in msg), msg


def test_nan_literals_are_not_json(tmp_path):
    text = json.dumps({"format": "gyromag-calibration", "version": 1, "sensors": {"1": _good_entry()}})
    for lit in ("NaN", "Infinity", "-Infinity"):
        p = _file(tmp_path, "lit.json", text=text.replace('"coverage": 0.9', f'"coverage": {lit}'))
        with pytest.raises(UserError, match="not JSON"):
            load_calibration(p)
    assert load_calibration(_file(tmp_path, "ok.json", _good_entry()))[1].converged


def test_process_live_replay_refuse_a_bad_calibration_in_one_line(tmp_path, capsys):
    log = tmp_path / "w.log"
    write_session_log(build_stream(scenarios.generate("walk", seed=0, fs_hz=100, duration_s=3.0)), log)
    for kind in ("nan-matrix", "zero-matrix", "2x2"):
        e = _good_entry()
        BAD[kind](e)
        cal = _file(tmp_path, f"{kind}.json", e)
        for argv in (["process", str(log), "--out", str(tmp_path / "p"), "--calibration", str(cal)],
                     ["replay", str(log), "--speed", "max", "--save", str(tmp_path / "r.rrd"), "--calibration", str(cal)],
                     ["live", "--simulate", "walk", "--duration", "1", "--save", str(tmp_path / "l.rrd"),
                      "--calibration", str(cal)]):
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "p").exists() and not (tmp_path / "r.rrd").exists() and not (tmp_path / "l.rrd").exists()


def test_writing_refuses_what_cannot_be_applied_and_never_writes_nan(tmp_path):
    bad = from_diag([45.0, 45.0, 45.0], [0.0, 0.0, 0.0], converged=True, method="ekf")
    bad.matrix = np.full((3, 3), np.nan)
    with pytest.raises(UserError, match="refusing to write"):
        save_calibration(tmp_path / "bad.json", {1: bad})
    assert not (tmp_path / "bad.json").exists()
    # an unconverged NaN estimate is stored as no correction; its NaN diagnostics become null
    est = from_diag([np.nan, 45.0, 45.0], [np.nan, 0.0, 0.0], converged=False, method="ekf-seed",
                    reason="filter state not finite")
    safe = safe_to_apply(est, np.tile([20.0, 0.0, -40.0], (10, 1)))
    save_calibration(tmp_path / "ok.json", {1: safe})
    text = (tmp_path / "ok.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} literal written"))
    assert load_calibration(tmp_path / "ok.json")[1].converged is False


def test_a_converged_but_singular_estimate_is_stored_as_no_correction():
    res = from_diag([45.0, 45.0, 45.0], [0.0, 0.0, 0.0], converged=True, method="ellipsoid")
    res.matrix = np.diag([1 / 45.0, 1 / 45.0, 1e-12])
    safe = safe_to_apply(res, np.tile([20.0, 0.0, -40.0], (10, 1)))
    assert not safe.converged and "singular" in safe.reason and np.all(np.isfinite(safe.matrix))


def test_a_fit_to_noise_free_samples_does_not_report_zero_uncertainty():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(20, 3))
    M = v / np.linalg.norm(v, axis=1, keepdims=True) * 45.0 + [5.0, -3.0, 2.0]  # exactly on a sphere
    for fit in (batch_fit.fit_ellipsoid_aligned, batch_fit.fit_ellipsoid_full):
        r = fit(M)
        assert np.all(r.sigma > 1e-3), (fit.__name__, r.sigma)  # uT: not zero, not 1e-15


def test_calibrate_with_a_zero_gain_prior_is_one_line(tmp_path, capsys):
    log = tmp_path / "w.log"
    write_session_log(build_stream(scenarios.generate("walk", seed=0, fs_hz=100, duration_s=3.0)), log)
    e = _good_entry()
    BAD["zero-gain"](e)
    prior = _file(tmp_path, "prior.json", e)
    assert main(["calibrate", str(log), "--method", "ekf-prior", "--prior", str(prior), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "zero" in err
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("cm", [{"sensor_id": 300}, {"sensor_id": -1}, {"sensor_id": "a"}, {"sensor_id": True},
                                {"acc_sign": "x"}, {"gyro_sign": 0.5}, {"fs_hz": -3}, {"fs_hz": "fast"},
                                {"zero_is_missing": "yes"}, {"acc_x": 3}, {"encoding": 1}])
def test_column_map_with_impossible_values_is_one_line(tmp_path, capsys, cm):
    from test_acquire_importers import ROWS, _vendor_csv

    p = tmp_path / "v.csv"
    _vendor_csv(p, ROWS)
    m = tmp_path / "m.json"
    m.write_text(json.dumps(cm))
    assert main(["export", str(p), "--out", str(tmp_path / "o.csv"), "--column-map", str(m)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and list(cm)[0] in err, err
    assert not (tmp_path / "o.csv").exists()
