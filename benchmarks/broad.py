"""BROAD validation on the six dev trials in ../shared/data/broad (or $BROAD_DIR), with the defaults.

Run: .venv/bin/python benchmarks/broad.py [--loo]   (VQF columns need `pip install -e '.[bench]'`)

Tables (BROAD's metric, README there: q_err = q_est * conj(q_true), both sensor-to-ENU, w x y z;
total = 2 acos(|w_err|), heading = 2 atan(|z_err / w_err|); RMS over the `movement` samples, deg):
1. orientation: `gyromag process` with the default settings (no profile), next to online and
   offline VQF run here on the same quantised samples; per trial and per category;
2. calibration: the world-frame spread of the calibrated field (RMS angle around its mean after
   rotation by the optical truth, deg): the raw field, what `gyromag calibrate` writes (a file is
   always safe to apply), and the affine limit (an affine map fitted with the optical truth, here
   and as published in the data's README); with the magnetometer latency the calibrator learnt;
3. with --loo: a grid over the heading settings; for each trial, the setting that does best across
   the categories of the other five (the largest category excess over VQF, then the mean), scored
   on the sixth. This is how the defaults were chosen: by categories, not by the mean.
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys

import numpy as np
from gyromag.acquire.importers import load
from gyromag.calib import apply_calibration
from gyromag.calib.commands import calibrate_sensor
from gyromag.calib.result import safe_to_apply
from gyromag.fusion import quat
from gyromag.fusion.commands import process_recording
from gyromag.fusion.orientation import Settings
from gyromag.fusion.processor import ProcessorSettings

DIR = os.environ.get("BROAD_DIR", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "broad"))
#: trial -> (category, affine limit, online VQF total RMSE; both deg, as published in the data's README)
TRIALS = {
    "02_undisturbed_slow_rotation_B": ("rotation", 1.87, 1.37),
    "07_undisturbed_fast_rotation_B": ("rotation", 6.35, 1.77),
    "14_undisturbed_slow_translation_with_breaks_B": ("translation", 1.41, 0.73),
    "25_disturbed_tapping_B": ("disturbed", 1.47, 1.61),
    "30_disturbed_stationary_magnet_C": ("disturbed", 4.43, 2.56),
    "34_disturbed_attached_magnet_3cm": ("attached magnet", 6.98, 3.34),
}
LOO_GRID = {"mag_noise_sqrt_s": [0.003, 0.006, 0.01, 0.02], "mag_rate_gain_s_sqrt_s": [0.01, 0.03, 0.1, 1.0],
            "mag_bias_coupling": [False, True]}


def score(q_est: np.ndarray, q_true: np.ndarray, movement: np.ndarray) -> tuple[float, float]:
    ok = movement & np.isfinite(q_true).all(1)
    e = quat.mul(q_est[ok], quat.conj(q_true[ok]))
    total = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    heading = np.degrees(2 * np.arctan(np.abs(e[:, 3] / e[:, 0])))
    return float(np.sqrt(np.mean(total**2))), float(np.sqrt(np.mean(heading**2)))


def field_spread_deg(m: np.ndarray, q_true: np.ndarray, movement: np.ndarray) -> float:
    """The README's calibration score: RMS angle of the world-frame field direction around its mean."""
    ok = movement & np.isfinite(q_true).all(1) & np.isfinite(m).all(1)
    w = quat.rotate(q_true[ok], m[ok] / np.linalg.norm(m[ok], axis=1, keepdims=True))
    mean = w.mean(0) / np.linalg.norm(w.mean(0))
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(w @ mean, -1, 1))) ** 2)))


def affine_limit_deg(M: np.ndarray, q_true: np.ndarray, movement: np.ndarray, iters: int = 10) -> float:
    """Best affine map m = W M + c given the truth (alternating least squares on R_k^T f = W M_k + c)."""
    ok = movement & np.isfinite(q_true).all(1)
    R = quat.to_matrix(q_true[ok])
    X = np.hstack([M[ok], np.ones((ok.sum(), 1))])
    f = np.einsum("nij,nj->ni", R, M[ok] / np.linalg.norm(M[ok], axis=1, keepdims=True)).mean(0)
    for _ in range(iters):
        f /= np.linalg.norm(f)
        sol = np.linalg.lstsq(X, np.einsum("nji,j->ni", R, f), rcond=None)[0]
        m = X @ sol
        f = np.einsum("nij,nj->ni", R, m / np.linalg.norm(m, axis=1, keepdims=True)).mean(0)
    return field_spread_deg(np.hstack([M, np.ones((len(M), 1))]) @ sol, q_true, movement)


def _vqf(s) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        from vqf import VQF, offlineVQF
    except ImportError:
        return None
    dt = float(np.median(np.diff(s["device_time_s"])))
    g = np.ascontiguousarray(np.radians(s["gyro_dps"].astype(np.float64)))
    a = np.ascontiguousarray(s["acc_g"].astype(np.float64) * 9.81)
    m = np.ascontiguousarray(s["mag_uT"].astype(np.float64))
    return VQF(dt).updateBatch(g, a, m)["quat9D"], offlineVQF(g, a, m, dt)["quat9D"]


def _load(name):
    return load(os.path.join(DIR, name + ".bin")).samples, np.load(os.path.join(DIR, name + "_truth.npz"))


def _category_means(values: dict) -> dict:
    out = {}
    for name, v in values.items():
        out.setdefault(TRIALS[name][0], []).append(v)
    return {c: float(np.mean(v)) for c, v in out.items()}


def tables() -> None:
    rows, ours, vqf_on = [], {}, {}
    print("## Orientation, `gyromag process` with the defaults (no profile)\n")
    print("| trial | category | total RMSE (deg) | heading RMSE (deg) | VQF online | VQF offline | magnetometer lag learnt (samples) |")
    print("|---|---|---|---|---|---|---|")
    for name, (cat, aff_pub, _vqf_pub) in TRIALS.items():
        s, tr = _load(name)
        orient, _, cals, events = process_recording(s, settings=ProcessorSettings())
        t, h = score(orient[1][1], tr["opt_quat_enu"], tr["movement"])
        v = _vqf(s)
        von, voff = (score(q, tr["opt_quat_enu"], tr["movement"])[0] for q in v) if v else (float("nan"),) * 2
        ours[name], vqf_on[name] = t, von
        res = calibrate_sensor("ekf", s["device_time_s"], s["gyro_dps"], s["mag_uT"])
        lag = res.extra.get("mag_latency_samples")
        print(f"| {name} | {cat} | {t:.2f} | {h:.2f} | {von:.2f} | {voff:.2f} | {'not seen' if lag is None else f'{lag:.2f}'} |",
              flush=True)
        M = s["mag_uT"].astype(np.float64)
        written = safe_to_apply(res, M)
        rows.append((name, cat, field_spread_deg(M, tr["opt_quat_enu"], tr["movement"]),
                     field_spread_deg(apply_calibration(written, M), tr["opt_quat_enu"], tr["movement"]),
                     written.converged, affine_limit_deg(M, tr["opt_quat_enu"], tr["movement"]), aff_pub, written.reason))
    print(f"| mean | | {np.mean(list(ours.values())):.2f} | | {np.mean(list(vqf_on.values())):.2f} | | |")
    co, cv = _category_means(ours), _category_means(vqf_on)
    print("\n| category | ours (deg) | VQF online (deg) | ours - VQF (deg) |\n|---|---|---|---|")
    for c in co:
        print(f"| {c} | {co[c]:.2f} | {cv[c]:.2f} | {co[c] - cv[c]:+.2f} |")
    print("\n## Calibration: world-frame field spread (deg; lower is better)\n")
    print("| trial | category | raw | `calibrate` writes | converged | affine limit (fitted here) | affine limit (README) | reason |")
    print("|---|---|---|---|---|---|---|---|")
    for name, cat, raw, cal, conv, aff, aff_pub, why in rows:
        print(f"| {name} | {cat} | {raw:.2f} | {cal:.2f} | {conv} | {aff:.2f} | {aff_pub:.2f} | {why or ''} |")


def loo() -> None:
    names = list(TRIALS)
    data = [_load(n) for n in names]
    vq = []
    for s, tr in data:
        v = _vqf(s)
        vq.append(score(v[0], tr["opt_quat_enu"], tr["movement"])[0] if v else float("nan"))
    vq = np.array(vq)
    keys = list(LOO_GRID)
    results = []
    combos = list(itertools.product(*LOO_GRID.values()))
    for n, vals in enumerate(combos):
        kw = dict(zip(keys, vals))
        ps = ProcessorSettings(orientation=Settings(**kw))
        r = np.array([score(process_recording(s, settings=ps, threads=1)[0][1][1], tr["opt_quat_enu"], tr["movement"])[0]
                      for s, tr in data])
        results.append((kw, r))
        sys.stderr.write(f"\rgrid {n + 1}/{len(combos)}")
    sys.stderr.write("\n")

    def criterion(r, idx):
        excess = {}
        for i in idx:
            excess.setdefault(TRIALS[names[i]][0], []).append(r[i] - vq[i])
        return max(np.mean(v) for v in excess.values()), float(np.mean(r[idx] - vq[idx]))

    print("\n## Leave one out: settings chosen on five trials (by worst category vs VQF), scored on the sixth\n")
    print("| held out | chosen settings | total RMSE (deg) | VQF online (deg) |\n|---|---|---|---|")
    for h in range(len(names)):
        idx = [i for i in range(len(names)) if i != h]
        kw, r = min(results, key=lambda kr: criterion(kr[1], idx))
        print(f"| {names[h]} | {kw} | {r[h]:.2f} | {vq[h]:.2f} |")
    kw, r = min(results, key=lambda kr: criterion(kr[1], list(range(len(names)))))
    print(f"\nOn all six: {kw} (the defaults are {dict((k, getattr(Settings(), k)) for k in keys)})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loo", action="store_true", help="also run the settings grid and the leave-one-out table (a few minutes)")
    args = ap.parse_args()
    if not os.path.isdir(DIR):
        print(f"broad.py: no BROAD trials at {DIR}; set BROAD_DIR", file=sys.stderr)
        return 2
    tables()
    if args.loo:
        loo()
    return 0


if __name__ == "__main__":
    sys.exit(main())
