"""Subcommands owned by calib/ (registered into the gyromag CLI by viz/cli.py): ``calibrate``."""
from __future__ import annotations

import argparse
import sys

import numpy as np
from gyromag.acquire.errors import UserError, naming
from gyromag.acquire.samples import estimate_fs_hz

METHODS = ("ekf", "ekf-prior", "ekf-seed", "ellipsoid", "circle")


def register(sub) -> None:
    """Called once by viz.cli.build_parser to add this package's subcommands."""
    p = sub.add_parser("calibrate", help="estimate magnetometer calibration from a recording",
                       description="Estimate hard/soft-iron calibration of every sensor in INPUT "
                                   "(session log, .bin frame dump, vendor CSV or gyromag samples CSV).")
    p.add_argument("input", metavar="INPUT", nargs="+", help="recording(s) to calibrate from (several: one recording)")
    p.add_argument("--method", choices=METHODS, default="ekf",
                   help="ekf: production filter (default); ekf-prior: paper EKF from --prior; "
                        "ekf-seed: paper EKF from arbitrary init; ellipsoid / circle: batch fits")
    p.add_argument("--prior", metavar="calibration.json", help="prior calibration (needed by ekf-prior; optional for ekf)")
    p.add_argument("--model", choices=("diag", "full"), default="diag", help="soft-iron model of --method ekf (default diag)")
    p.add_argument("--json", action="store_true", help="print only the calibration file on stdout (the document --out writes; --calibration and --prior take it)")
    p.add_argument("--out", metavar="calibration.json", help="write the calibration file here")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=run_calibrate)


def _load_samples(path: str) -> np.ndarray:
    from gyromag.acquire.importers import load

    return load(path).samples


def calibrate_sensor(method: str, t_s, gyro_dps, mag_uT, prior=None, model: str = "diag"):
    """Run one method over one sensor's whole recording -> CalibrationResult (values at the end)."""
    from . import batch_fit, make_calibrator
    from .settings import CalibratorSettings

    if method == "ellipsoid":
        return batch_fit.fit_ellipsoid_full(mag_uT, t_s) if model == "full" else batch_fit.fit_ellipsoid_aligned(mag_uT, t_s)
    if method == "circle":
        return batch_fit.fit_circles(mag_uT, gyro_dps, t_s)
    settings = CalibratorSettings(model=model) if method == "ekf" else None
    cal = make_calibrator(method, estimate_fs_hz(t_s), prior=prior, settings=settings)
    cal.update(t_s, gyro_dps, mag_uT)
    return cal.result()


def run_calibrate(args: argparse.Namespace) -> int:
    """Handler of ``gyromag calibrate``."""
    from gyromag.acquire.outputs import check_outputs
    from gyromag.acquire.samples import by_sensor

    from .result import safe_to_apply
    from .storage import json_output, load_calibration, save_calibration

    check_outputs({"--out": args.out}, [("INPUT", p) for p in args.input] + [("--prior", args.prior)], args.overwrite)
    if args.method == "ekf-prior" and not args.prior:
        raise UserError("--method ekf-prior needs --prior calibration.json (e.g. from `gyromag calibrate INPUT --method ellipsoid --out calibration.json`)")
    priors = load_calibration(args.prior) if args.prior else {}
    samples = _load_samples(args.input)
    if len(samples) == 0:
        raise UserError(f"{' + '.join(args.input)}: no samples decoded; is it a gyromag recording?")
    results = {}
    for sid, rows in by_sensor(samples).items():
        prior = None
        if args.prior:
            if sid not in priors:
                raise UserError(f"{args.prior} has no calibration for sensor {sid} (it has {sorted(priors)})")
            prior = priors[sid]
        res = calibrate_sensor(args.method, rows["device_time_s"], rows["gyro_dps"], rows["mag_uT"],
                               prior=prior, model=args.model)
        results[sid] = safe_to_apply(res, rows["mag_uT"], prior)
    if args.out:
        with naming(args.out):  # a full disk names the file
            save_calibration(args.out, results)
    if args.json:
        sys.stdout.write(json_output(results) + "\n")
        return 0
    for sid, r in sorted(results.items()):
        state = f"converged at {r.converged_at_s:.1f} s" if r.converged and r.converged_at_s is not None else (
            "fitted" if r.converged else f"NOT converged: {r.reason}")
        print(f"sensor {sid} [{r.method}]: {state}")
        if not r.converged:
            est = r.extra.get("unconverged_estimate", {})
            if est:
                print(f"  (unconverged estimate, not written as the calibration: gain uT "
                      f"{np.array2string(np.asarray(est['gain']), precision=2)}, offset uT "
                      f"{np.array2string(np.asarray(est['offset']), precision=2)})")
        print(f"  gain uT   {np.array2string(r.gain, precision=2)}")
        print(f"  offset uT {np.array2string(r.offset, precision=2)}")
        print(f"  |m| residual RMS {r.residual_norm_rms:.4f}, coverage {100 * r.coverage:.0f}%, rejected {r.n_rejected}")
        if r.converged and r.extra.get("warning"):
            print(f"  warning: {r.extra['warning']}")
    if args.out:
        print(f"wrote {args.out}")
    return 0
