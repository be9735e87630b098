"""Subcommands owned by fusion/ (registered into the gyromag CLI by viz/cli.py): ``process``.

Output files (quaternions scalar-first w, x, y, z, sensor-to-ENU; see fusion/orientation.py):
- DIR/samples.csv: the input's sample table, the columns of ``gyromag export``;
- DIR/calibration.json: the calibration used per sensor (given, or the online one at the end);
- DIR/orientation_<id>.csv: device_time_s,qw,qx,qy,qz, one row per sample of that sensor
  (components rounded to QUAT_DECIMALS), then mag_calibrated,mag_used,heading_settled (0/1,
  fusion/quality.py);
- DIR/knee.csv: time_s,knee_deg on the thigh's device_time_s (only with two sensors; knee_deg
  rounded to KNEE_DECIMALS); knee_deg is
  empty until the flexion axis has been estimated (fusion/processor.py);
- with --opensim, DIR/orientations.sto and DIR/knee.mot (fusion/opensim.py: OpenSim's Y-up ground).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from gyromag.acquire.errors import UserError
from gyromag.acquire.events import INFO
from gyromag.acquire.progress import Progress

QUAT_DECIMALS = 9  # orientation_<id>.csv: quaternion components rounded to 1e-9 (exact text, short lines)
KNEE_DECIMALS = 6  # knee.csv: knee_deg rounded to 1e-6 deg, far below the estimate's accuracy
OPENSIM_FILES = ("orientations.sto", "knee.mot")  # --opensim (fusion/opensim.py)


def add_knee_id_options(p: argparse.ArgumentParser) -> None:
    """--thigh ID --shank ID, as process, live and replay take them."""
    p.add_argument("--thigh", type=int, default=None, metavar="ID", help="thigh sensor id (default: the lowest id)")
    p.add_argument("--shank", type=int, default=None, metavar="ID", help="shank sensor id (default: the second-lowest id)")


def register(sub) -> None:
    """Called once by viz.cli.build_parser to add this package's subcommands."""
    p = sub.add_parser(
        "process",
        help="calibrate, orient and compute the knee angle of a recording",
        description="Run the pipeline over the whole of INPUT (session log, .bin frame dump, vendor CSV or gyromag samples CSV) as an "
        "offline job: clocks aligned (from the motion when there are no host times), the calibration learnt over "
        "the whole recording and then applied from the first sample, the knee's zero, axes and relative heading "
        "found from all of it. Writes samples.csv, calibration.json, orientation_<id>.csv and knee.csv (flexion, "
        "ab/adduction, rotation) to --out.",
    )
    p.add_argument("input", metavar="INPUT", nargs="+",
                   help="session log, .bin, vendor CSV or gyromag samples CSV; several: one recording, e.g. thigh.csv "
                        "shank.csv (vendor CSVs become sensors 1, 2, ... in that order)")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--calibration", default=None, help="calibration.json to apply (default: calibrate online)")
    add_knee_id_options(p)
    p.add_argument("--side", choices=("right", "left"), default="right",
                   help="the leg the sensors are on: sets the signs of knee_adduction_deg and knee_rotation_deg "
                        "(docs/fusion.md; default right)")
    p.add_argument("--overwrite", action="store_true", help="replace the output files in --out if they exist")
    p.add_argument("--opensim", action="store_true",
                   help="also write orientations.sto (OpenSense orientations, Y-up ground) and knee.mot (OpenSim "
                        "motion) on the thigh's time, the shank paired as for the knee (fusion/opensim.py)")
    p.add_argument("--sensor-profile", default="default", metavar="NAME",
                   help="settings for a known device (fusion/profiles.py): default, myon-aktos-t; the magnetometer latency is learnt from the data either way, a profile only supplies it until then (default: default)")
    p.set_defaults(func=cmd_process)


def _fs_estimate(t_s: np.ndarray) -> float:
    """Sample rate from the median device-time step (the calibrator needs it before the data)."""
    d = np.diff(t_s)
    d = d[d > 0]
    return float(1.0 / np.median(d)) if len(d) else 100.0


def _write_rows(path: str, header: str, cols: list[np.ndarray]) -> None:
    """CSV through acquire/csvfile.py (shortest exact floats, NaN as empty); time columns match samples.csv."""
    from gyromag.acquire.csvfile import write_csv

    with open(path, "wb") as f:
        write_csv(f, header.split(","), cols)


def _write_orientation(path: str, t, q, flags, calibrated: bool, ps) -> None:
    """orientation_<id>.csv: device_time_s,qw,qx,qy,qz (components rounded to QUAT_DECIMALS), then
    the quality columns of fusion/quality.py."""
    from .quality import COLUMNS, orientation_quality

    qr = np.round(q, QUAT_DECIMALS)
    qual = orientation_quality(t, flags, calibrated, ps.heading_settle_s, ps.orientation.mag_recovery_s)
    _write_rows(path, ",".join(("device_time_s", "qw", "qx", "qy", "qz") + COLUMNS),
                [t, qr[:, 0], qr[:, 1], qr[:, 2], qr[:, 3]] + [qual[c] for c in COLUMNS])


def process_recording(samples: np.ndarray, calibration=None, thigh_id=None, shank_id=None, progress=None,
                      settings=None, threads: int | None = None, knee: bool = True):
    """Run the Processor over a whole sample table in arrival order (batches of ~10 s), as live
    does (causal). threads: sensors processed in parallel (default: up to 2, one per core); the
    output is the same. knee: False skips the online knee (the offline job has its own).

    Returns (per-sensor dict of (device_time_s, q, flags), knee (time_s, knee_deg) or None,
    calibrations, events); flags: the orientation filter's per-sample orientation.FLAG_* bits.
    """
    from gyromag.acquire.samples import by_sensor

    from .processor import Processor

    per = by_sensor(samples)
    if threads is None:
        threads = min(2, len(per), os.cpu_count() or 1)
    fs = {sid: _fs_estimate(s["device_time_s"]) for sid, s in per.items()}
    for sid in (thigh_id, shank_id):
        if sid is not None and sid not in per:
            raise UserError(f"sensor {sid} is not in the input (sensors: {', '.join(map(str, sorted(per)))})")
    proc = Processor(calibration=calibration, thigh_id=thigh_id, shank_id=shank_id, fs_hz=fs, settings=settings,
                     threads=threads, knee=knee)
    batch = max(256, int(30 * sum(fs.values())))  # ~30 s per batch (fewer per-batch costs); the output does not depend on it
    qs = {sid: [] for sid in per}
    fl = {sid: [] for sid in per}
    kt, kd, events = [], [], []
    n = len(samples)
    try:
        for i in range(0, n, batch):
            o = proc.update(samples[i:i + batch])
            for sid, so in o.sensors.items():
                qs[sid].append(so.q_world_sensor)
                fl[sid].append(so.flags)
            if o.knee is not None:
                kt.append(o.knee.time_s)
                kd.append(o.knee.knee_deg)
            events += o.events
            if progress:
                progress.update(min(n, i + batch))
        fin = proc.finish()
    finally:
        proc.close()
    if fin.knee is not None:
        kt.append(fin.knee.time_s)
        kd.append(fin.knee.knee_deg)
    events += fin.events
    orient = {sid: (per[sid]["device_time_s"], np.concatenate(qs[sid]), np.concatenate(fl[sid]).astype(np.uint8))
              for sid in per}
    kn = (np.concatenate(kt), np.concatenate(kd)) if len(per) >= 2 and kt else None
    return orient, kn, proc.calibrations(), events


def _write_samples(path: str, samples: np.ndarray) -> None:
    from gyromag.acquire.commands import write_samples_csv

    with open(path, "w", newline="") as f:
        write_samples_csv(f, samples)


class _Background:
    """Run fn(*args) in a thread; ``result`` re-raises its exception in the caller."""

    def __init__(self, fn, *args):
        import threading

        self.exc = None

        def target():
            try:
                fn(*args)
            except BaseException as e:  # handed to the caller by result()
                self.exc = e

        self.thread = threading.Thread(target=target, name="gyromag-write", daemon=True)
        self.thread.start()

    def join(self) -> None:
        self.thread.join()

    def result(self) -> None:
        self.join()
        if self.exc is not None:
            raise self.exc


def _check_process_outputs(args: argparse.Namespace, sensor_ids=()) -> None:
    """The output rule (acquire/outputs.py) for every file process writes into --out."""
    import glob

    from gyromag.acquire.outputs import check_outputs

    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UserError(f"--out {args.out} is a file; process writes a directory of files")
    names = ["samples.csv", "calibration.json", "knee.csv"] + [f"orientation_{sid}.csv" for sid in sensor_ids]
    names += list(OPENSIM_FILES) if args.opensim else []
    outs = [("--out", os.path.join(args.out, n)) for n in names]
    outs += [("--out", f) for f in sorted(glob.glob(os.path.join(glob.escape(args.out), "orientation_*.csv")))]
    check_outputs(outs, [("INPUT", p) for p in args.input] + [("--calibration", args.calibration)], args.overwrite)


def cmd_process(args: argparse.Namespace) -> int:
    """gyromag process INPUT --out DIR."""
    from gyromag.acquire.importers import load
    from gyromag.acquire.outputs import OutputSet
    from gyromag.calib.storage import load_for_use

    t0 = time.perf_counter()
    _check_process_outputs(args)
    cal = load_for_use(args.calibration, lambda line: sys.stderr.write(f"gyromag: {line}\n")) if args.calibration else None
    rec = load(args.input)
    s = rec.samples
    if len(s) == 0:
        raise UserError(f"{' + '.join(args.input)}: no samples to process")
    _check_process_outputs(args, np.unique(s["sensor_id"]).tolist())
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {args.out}: {e.strerror}") from None
    if cal is not None:
        missing = sorted(set(np.unique(s["sensor_id"]).tolist()) - set(cal))
        if missing:
            raise UserError(f"{args.calibration} has no calibration for sensor(s) {missing}; "
                            "process without --calibration to calibrate online")
    with OutputSet() as outs:  # every file under a temporary name until all are complete
        orient, kn, events, extra = _process_into(args, rec, cal, outs)
    rec.print_notes(args.input)
    for e in events[:20]:
        sys.stderr.write(f"gyromag: {'warning: ' if e.level != INFO else ''}{e.text}\n")
    if len(events) > 20:
        sys.stderr.write(f"gyromag: ... and {len(events) - 20} more event(s)\n")
    files = ["samples.csv", "calibration.json"] + [f"orientation_{sid}.csv" for sid in orient]
    if kn is not None:
        files.append("knee.csv")
    files += extra
    print(f"processed {len(s)} samples of sensor(s) {', '.join(map(str, sorted(orient)))} "
          f"in {time.perf_counter() - t0:.1f} s; wrote {', '.join(files)} to {args.out}")
    return 0


def _process_into(args: argparse.Namespace, rec, cal, outs):
    """Run the pipeline over rec and write its files under ``outs``' temporary names."""

    from .offline import process_offline
    from .profiles import settings_for

    s = rec.samples
    out = lambda name: outs.add(os.path.join(args.out, name))  # noqa: E731
    bar = Progress(len(s), label="processing", unit="samples", passes=1 if cal is not None else 2)
    # samples.csv depends on the input only: written by a thread while the pipeline runs (most of
    # both is numpy or compiled code, which releases the GIL)
    csv_job = _Background(_write_samples, out("samples.csv"), s)
    try:
        ps = settings_for(args.sensor_profile)
        res = process_offline(s, cal, args.thigh, args.shank, bar, settings=ps, side=args.side)
    finally:
        csv_job.join()
    bar.done()
    try:
        csv_job.result()
        kn, extra = write_results(out, args.out, s, res, ps, args.opensim, args.side)
    except OSError as e:
        raise UserError(f"cannot write to {args.out}: {e.strerror}") from None
    return res.orient, kn, res.events, extra


def write_results(out, out_dir: str, samples, res, ps, opensim: bool = False, side: str = "right"):
    """The files of ``gyromag process`` for an offline result (fusion.offline.OfflineResult) but
    samples.csv: calibration.json, orientation_<id>.csv, knee.csv and, with ``opensim``, the
    OpenSim files; ``out(name)`` gives the path to write each (a temporary name until an
    acquire.outputs.OutputSet commits them). A knee.csv left in ``out_dir`` from before is removed
    when there is no knee now. Returns (the knee written or None, the OpenSim files written)."""
    from gyromag.calib import save_calibration
    from gyromag.calib.result import problem, safe_to_apply

    kn = res.knee if res.knee is not None and not res.knee.reason else None
    save_calibration(out("calibration.json"),  # the raw field's norm only where needed
                     {sid: r if r.converged and problem(r) is None else safe_to_apply(r, samples["mag_uT"][samples["sensor_id"] == sid])
                      for sid, r in res.calibrations.items()})
    for sid, (t, q, flags) in res.orient.items():
        _write_orientation(out(f"orientation_{sid}.csv"), t, q, flags, res.heading_calibrated.get(sid, False), ps)
    stale = os.path.join(out_dir, "knee.csv")
    if kn is None and os.path.exists(stale):  # --overwrite (checked): no knee now, so none from before
        os.remove(stale)
    if kn is not None:
        _write_rows(out("knee.csv"), "time_s,knee_deg,knee_adduction_deg,knee_rotation_deg",
                    [kn.time_s] + [np.round(a, KNEE_DECIMALS) for a in (kn.flexion_deg, kn.adduction_deg, kn.rotation_deg)])
    extra = _write_opensim(out_dir, side, out, res.pairing, kn) if opensim else []
    return kn, extra


def _write_opensim(out_dir: str, side: str, out, pairing, kn) -> list[str]:
    """--opensim: orientations.sto (and knee.mot with a knee); one line on stderr for what is not written."""
    from .opensim import export

    names = export(out, pairing, kn, side) if pairing is not None else []
    for name in OPENSIM_FILES:
        stale = os.path.join(out_dir, name)
        if name not in names and os.path.exists(stale):  # --overwrite (checked): none now, so none from before
            os.remove(stale)
    if pairing is None:
        sys.stderr.write("gyromag: --opensim: no orientations.sto or knee.mot: it needs two sensors on one time base "
                         "(a thigh and a shank whose clocks are aligned)\n")
    elif "knee.mot" not in names:
        sys.stderr.write("gyromag: --opensim: no knee.mot: there is no knee (its reason is among the lines below)\n")
    return names
