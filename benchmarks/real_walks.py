"""The knee on real walks: ``gyromag process`` (default settings, through the Python API) on every
recording in the folders given, and what it gives: a knee or why not, its coverage, its peak
flexion, its warnings, and, where a ``<name>_truth.npz`` beside the recording holds a reference
flexion (``device_time_s``, ``knee_flexion_deg``), its RMSE against it after removing the mean
offset. Run on demand; the recordings are not part of the repository (public datasets converted
to the wire format: HuGaDB, Marpino's walking dataset, ...; docs/fusion.md names them).

    .venv/bin/python benchmarks/real_walks.py DIR [DIR ...] [--thigh ID --shank ID] [--csv out.csv]

Prints one row per recording, then per folder: knees / recordings, peaks outside 20-110 deg,
recordings with a warning, and the RMSE figures where there is a reference.

``--causal`` adds the causal knee (live and replay's: fusion.commands.process_recording, the
Processor in live-sized batches) with host times given (each sample's device time: the
recordings' clocks are synchronised): the strides walked before its first value (the shank's
swing peaks, segment.count_strides, from the recording's start), and its RMSE after the mean
offset against the reference and against ``process``'s knee.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import glob
import io
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


def rmse_after_offset(f: np.ndarray, ref: np.ndarray) -> float:
    """RMSE of ``f`` against ``ref`` after removing the mean offset, where both are finite (NaN
    with 10 such samples or fewer)."""
    e = f - ref
    e = e[np.isfinite(e)]
    return float(np.std(e)) if len(e) > 10 else float("nan")


def causal(rec, th: int, sh: int, k, row: dict, ref_of) -> None:
    """The causal knee's figures into ``row`` (see the module docstring)."""
    from gyromag.acquire.samples import by_sensor
    from gyromag.fusion import segment
    from gyromag.fusion.commands import process_recording

    s = rec.samples.copy()
    s["host_time_s"] = s["device_time_s"]
    s = s[np.argsort(s["host_time_s"], kind="stable")]
    with contextlib.redirect_stderr(io.StringIO()):
        _, knee, _, events = process_recording(s, thigh_id=th, shank_id=sh)
    t, f = knee if knee is not None else (np.zeros(0), np.zeros(0))
    ok = np.isfinite(f)
    row["c_warn"] = ",".join(sorted({e.kind for e in events if e.kind.startswith("knee") and e.level == "WARN"}))
    if not ok.any():
        row["c_first_strides"] = -1
        return
    shank = by_sensor(rec.samples)[sh]
    fs = 1.0 / float(np.median(np.diff(shank["device_time_s"])))
    before = shank["device_time_s"] <= t[ok][0]
    row["c_first_strides"] = segment.count_strides(shank["gyro_dps"][before], fs)
    row["c_cover"] = float(ok[t >= t[ok][0]].mean())
    for key, ref in (("c_rmse_ref", ref_of(t[ok])), ("c_rmse_offline", np.interp(
            t[ok], k.time_s, k.knee_flexion_deg, left=np.nan, right=np.nan) if k is not None and not k.reason else None)):
        if ref is not None:
            row[key] = rmse_after_offset(f[ok], ref)


def one(path: str, thigh: int | None, shank: int | None, with_causal: bool = False) -> dict:
    import gyromag
    from gyromag.acquire.errors import UserError

    row = {"file": os.path.basename(path), "knee": False, "why": "", "cover": np.nan, "peak": np.nan,
           "low": np.nan, "rmse_offset": np.nan, "warnings": 0, "clock": "", "c_first_strides": np.nan,
           "c_cover": np.nan, "c_rmse_ref": np.nan, "c_rmse_offline": np.nan, "c_warn": ""}
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            rec = gyromag.load(path)
            ids = sorted(set(rec.samples["sensor_id"].tolist()))
            th = thigh if thigh in ids else None
            sh = shank if shank in ids else None
            res = gyromag.process(rec, thigh=th, shank=sh)
    except UserError as e:
        row["why"] = str(e)
        return row
    if res.alignment is not None:
        row["clock"] = res.alignment.method or "none"
    k = res.knee
    truth = os.path.splitext(path)[0] + "_truth.npz"
    z = np.load(truth) if os.path.exists(truth) else None

    def ref_of(t):
        if z is None or "knee_flexion_deg" not in z.files:
            return None
        return np.interp(t, z["device_time_s"], z["knee_flexion_deg"], left=np.nan, right=np.nan)

    if with_causal and th is not None and sh is not None:
        causal(rec, th, sh, k, row, ref_of)
    if k is None or k.reason:
        row["why"] = k.reason if k is not None else "fewer than two sensors"
        return row
    f = k.knee_flexion_deg
    row.update(knee=True, cover=float(np.isfinite(f).mean()), peak=float(np.nanpercentile(f, 99)),
               low=float(np.nanpercentile(f, 1)), warnings=len(k.warnings), why="; ".join(k.warnings))
    ref = ref_of(k.time_s)
    if ref is not None:
        row["rmse_offset"] = rmse_after_offset(f, ref)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--thigh", type=int, default=3)
    ap.add_argument("--shank", type=int, default=8)
    ap.add_argument("--csv", default=None)
    ap.add_argument("--causal", action="store_true", help="also the causal knee (live, replay), host times given")
    args = ap.parse_args(argv)
    rows = []
    for d in args.dirs:
        files = sorted(glob.glob(os.path.join(d, "*.bin")) + glob.glob(os.path.join(d, "*.log")))
        t0 = time.perf_counter()
        part = []
        for i, f in enumerate(files):
            r = one(f, args.thigh, args.shank, args.causal)
            r["dir"] = os.path.basename(os.path.normpath(d))
            part.append(r)
            print(f"{i + 1:4d}/{len(files)} {r['file'][:44]:44s} {'knee' if r['knee'] else 'NONE'} "
                  f"cover {r['cover'] * 100:5.1f}% peak {r['peak']:5.0f} low {r['low']:5.0f} "
                  f"rmse-offset {r['rmse_offset']:5.2f} clock {r['clock'] or 'host':6s} {r['why'][:90]}", flush=True)
            if args.causal:
                print(f"     causal: first value {r['c_first_strides']:3.0f} strides in, cover after it "
                      f"{r['c_cover'] * 100:5.1f}%, rmse-offset vs reference {r['c_rmse_ref']:5.2f}, vs process "
                      f"{r['c_rmse_offline']:5.2f}; {r['c_warn']}", flush=True)
        rows += part
        knees = [r for r in part if r["knee"]]
        out = [r for r in knees if not 20 <= r["peak"] <= 110]
        warned = [r for r in knees if r["warnings"]]
        ref = [r["rmse_offset"] for r in knees if np.isfinite(r["rmse_offset"])]
        print(f"== {d}: knee on {len(knees)}/{len(part)}; peaks outside 20-110 deg: {len(out)}; with a warning: "
              f"{len(warned)}; peak flexion {np.nanmin([r['peak'] for r in knees]) if knees else np.nan:.0f}-"
              f"{np.nanmax([r['peak'] for r in knees]) if knees else np.nan:.0f} deg"
              + (f"; RMSE after the mean offset: median {np.median(ref):.2f}, max {np.max(ref):.2f} deg "
                 f"over {len(ref)}" if ref else "") + f" ({time.perf_counter() - t0:.0f} s)")
        if args.causal:
            st = [int(r["c_first_strides"]) for r in part if np.isfinite(r["c_first_strides"])]
            vs = [r["c_rmse_offline"] for r in part if np.isfinite(r["c_rmse_offline"])]
            vr = [r["c_rmse_ref"] for r in part if np.isfinite(r["c_rmse_ref"])]
            print(f"   causal: a value on {sum(x >= 0 for x in st)}/{len(part)}; strides before the first value "
                  f"{dict(sorted(collections.Counter(st).items()))}" +
                  (f"; RMSE after the mean offset vs process median {np.median(vs):.2f}, over 5 deg on {sum(x > 5 for x in vs)}"
                   if vs else "") + (f"; vs the reference median {np.median(vr):.2f}, max {np.max(vr):.2f}" if vr else ""))
    if args.csv:
        import csv

        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
