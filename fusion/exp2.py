"""Experiment 2 of the paper on synthetic data: knee angle while walking at three sites.

For walk-park, walk-basement and walk-floor28 (acquire.sim.scenarios), the knee is computed by
the same Processor as ``gyromag process`` with the magnetometer corrected by:
- (I) a batch ellipsoid fit made once on the first ``FIT_S`` seconds, then fixed;
- (II) calib's EKF started from that fit (make_calibrator("ekf-prior"));
- (III) calib's production EKF from arbitrary constants (make_calibrator("ekf"));
plus two baselines: 6-axis (no magnetometer) and the raw magnetometer (no correction).
Reports knee RMSE against the truth, heading RMSE and drift per sensor, a markdown table
(OUT/exp2.md and stdout), and a 5-second plot of knee vs truth per site (OUT/exp2_<site>.rrd).

The simulated samples carry no host times; a live recording has them, so host receive times
are synthesised as true time + latency (1 ms + exponential 4 ms), which lets the clock
alignment put the two sensors (whose clocks differ by an offset and drift) on one time axis.
Quaternions are scalar-first (w, x, y, z), sensor-to-ENU.
"""
from __future__ import annotations

import os
import time

import numpy as np

from acquire.errors import UserError, naming

from . import quat
from .processor import Processor, ProcessorSettings

SITES = ("walk-park", "walk-basement", "walk-floor28")
FIT_S = 20.0
METHODS = ("I batch fit at start", "II EKF with prior", "III EKF arbitrary", "6-axis", "raw mag",
           "true calibration (reference)")


def _with_host_times(sim, seed=1):
    s = sim.samples.copy()
    rng = np.random.default_rng(seed)
    for sid in sim.sensor_ids:
        m = s["sensor_id"] == sid
        s["host_time_s"][m] = sim.truth[sid].t_s + 0.001 + rng.exponential(0.004, m.sum())
    return s


def _batch_fits(s, sids, fs):
    from calib.batch_fit import fit_ellipsoid_aligned

    fits = {}
    for sid in sids:
        x = s[s["sensor_id"] == sid]
        x = x[x["device_time_s"] - x["device_time_s"][0] <= FIT_S]
        try:
            fits[sid] = fit_ellipsoid_aligned(x["mag_uT"], x["device_time_s"])
        except UserError:
            fits[sid] = None
    return fits


def _identity(sid, norm):
    from calib.result import from_diag

    return from_diag(np.full(3, norm), np.zeros(3))


def _run(s, fs, **kw):
    proc = Processor(fs_hz=fs, **kw)
    outs = [proc.update(s[i:i + 1000]) for i in range(0, len(s), 1000)] + [proc.finish()]
    kt = np.concatenate([o.knee.time_s for o in outs if o.knee is not None])
    kd = np.concatenate([o.knee.knee_deg for o in outs if o.knee is not None])
    kk = np.concatenate([o.knee.axis_known for o in outs if o.knee is not None])
    qs = {}
    for o in outs:
        for sid, so in o.sensors.items():
            qs.setdefault(sid, []).append(so.q_world_sensor)
    return kt, kd, kk, {k: np.concatenate(v) for k, v in qs.items()}


def _heading_err(q, qt):
    e = quat.mul(q, quat.conj(qt))
    e = e * np.where(e[:, :1] < 0, -1.0, 1.0)
    return np.degrees(2 * np.arctan2(e[:, 3], e[:, 0]))


def run_site(site: str, quick: bool):
    from acquire.sim import scenarios
    from calib import make_calibrator
    from calib.result import from_matrix

    sim = scenarios.generate(site, seed=0, duration_s=40.0 if quick else 180.0)
    fs = sim.fs_hz
    s = _with_host_times(sim)
    fits = _batch_fits(s, sim.sensor_ids, fs)
    rows = {}
    cfg = {
        METHODS[0]: dict(calibration={k: (v or _identity(k, 50.0)) for k, v in fits.items()}),
        METHODS[1]: dict(calibrator_factory=lambda sid, f: make_calibrator("ekf-prior", fs_hz=f, prior=fits[sid])
                         if fits[sid] is not None else make_calibrator("ekf", fs_hz=f)),
        METHODS[2]: dict(),
        METHODS[3]: dict(settings=ProcessorSettings(use_magnetometer=False)),
        METHODS[4]: dict(calibration={k: _identity(k, 50.0) for k in sim.sensor_ids}),
        METHODS[5]: dict(calibration={k: from_matrix(sim.truth[k].soft_iron / sim.truth[k].field_norm_uT,
                                                     sim.truth[k].offset_uT[0]) for k in sim.sensor_ids}),
    }
    curves = {}
    for name, kw in cfg.items():
        t0 = time.perf_counter()
        kt, kd, kk, qs = _run(s, fs, **kw)
        truth = np.interp(kt, sim.knee["t_s"], sim.knee["knee_deg"])
        late = kt >= kt[0] + FIT_S  # after the batch fit's window
        # the paper's setting: both filters' headings trusted as they are
        ps = kw.get("settings") or ProcessorSettings()
        kw2 = dict(kw, settings=ProcessorSettings(use_magnetometer=ps.use_magnetometer, align_relative_heading=False))
        kt2, kd2, kk2, _ = _run(s, fs, **kw2)
        rmse = (float(np.sqrt(np.mean((kd - truth)[kk] ** 2))), float(np.sqrt(np.mean((kd - truth)[kk & late] ** 2))),
                float(np.mean(kk)), float(np.sqrt(np.mean((kd2 - truth)[kk2] ** 2))))
        head = {}
        for sid in sim.sensor_ids:
            h = _heading_err(qs[sid], sim.truth[sid].q_world_sensor)
            n5 = int(5 * fs)
            head[sid] = (float(np.sqrt(np.mean(h ** 2))), float(np.mean(h[-n5:]) - np.mean(h[:n5])))
        rows[name] = (rmse, head, time.perf_counter() - t0)
        curves[name] = (kt, kd)
    curves["truth"] = (sim.knee["t_s"], sim.knee["knee_deg"])
    return rows, curves, fits


def _plot(path, site, curves):
    """5 s of knee angle vs truth (from 60% of the walk) as a rerun recording."""
    import rerun as rr

    from calib.exp1 import close_rrd, open_rrd

    rec = rr.RecordingStream("gyromag_exp2")
    open_rrd(rec, path)  # before logging (see open_rrd)
    kt = curves["truth"][0]
    t0 = kt[0] + 0.6 * (kt[-1] - kt[0])
    for name, (t, v) in curves.items():
        m = (t >= t0) & (t < t0 + 5.0)
        ent = "knee/" + name.split(" ")[0].replace("-", "_")
        m &= np.isfinite(v)
        rec.send_columns(ent, indexes=[rr.TimeColumn("time", duration=t[m] - t0)],
                         columns=rr.Scalars.columns(scalars=v[m]))
    close_rrd(rec, path)


def main(args) -> int:
    out = getattr(args, "out", "out/reproduce")
    quick = bool(getattr(args, "quick", False))
    os.makedirs(out, exist_ok=True)
    lines = ["# Experiment 2: knee RMSE while walking (synthetic, 8-deg mounting errors)", "",
             f"duration {'40' if quick else '180'} s per site; (I) batch fit on the first {FIT_S:.0f} s.", "",
             "knee RMSE over the samples with an estimate (the knee has none until the flexion axis is "
             f"estimated, see fusion/processor.py; coverage = that fraction), and over those after {FIT_S:.0f} s.", "",
             "Last knee column: the same without the relative-heading alignment (both filters' headings "
             "trusted, as in the paper), which is where the magnetometer calibration shows.", "",
             "| site | method | knee RMSE (deg) | knee RMSE after 20 s (deg) | coverage | heading RMSE thigh / shank (deg) | heading drift thigh / shank (deg) | knee RMSE, no heading alignment (deg) |",
             "|---|---|---|---|---|---|---|---|"]
    for site in SITES:
        rows, curves, fits = run_site(site, quick)
        for name, (rmse, head, _) in rows.items():
            h = " / ".join(f"{head[s][0]:.1f}" for s in sorted(head))
            d = " / ".join(f"{head[s][1]:+.1f}" for s in sorted(head))
            note = " (batch fit failed: identity)" if name.startswith("I ") and any(v is None for v in fits.values()) else ""
            lines.append(f"| {site} | {name}{note} | {rmse[0]:.2f} | {rmse[1]:.2f} | {100 * rmse[2]:.0f}% | {h} | {d} | {rmse[3]:.2f} |")
        _plot(os.path.join(out, f"exp2_{site}.rrd"), site, curves)
    text = "\n".join(lines) + "\n"
    with naming(os.path.join(out, "exp2.md")), open(os.path.join(out, "exp2.md"), "w") as f:
        f.write(text)
    print(text)
    return 0
