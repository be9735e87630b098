"""Reproduction of the seed's experiment 1: calibration on the rotation jig at three sites.

``gyromag reproduce exp1 [--out DIR] [--quick]`` runs method 1 (circle fit, axis-aligned
ellipsoid), method 2 (seed EKF, prior = method 1 ellipsoid), method 3 (seed EKF, arbitrary
init) and the production filter on acquire.sim's jig-park / jig-basement / jig-floor28, scores
the final estimate of each over the whole run against the truth (calib.evaluate), and writes
DIR/exp1.md (the table, also printed) and DIR/exp1.rrd (raw vs corrected circles).
"""
from __future__ import annotations

import errno
import time
from pathlib import Path

import numpy as np
from gyromag.acquire.errors import check_room, naming

from . import batch_fit
from .evaluate import scores
from .production import ProductionCalibrator
from .seed_ekf import SeedCalibrator

SITES = ("jig-park", "jig-basement", "jig-floor28")
MAG_LSB_UT = 0.15
GYRO_LSB_DPS = 1.0 / 16.4


def jig_data(name: str, seed: int = 0, **overrides) -> dict:
    """Sensor 1 of a jig scenario, quantised to the wire LSBs, with its truth (row-aligned)."""
    from gyromag.acquire.samples import by_sensor
    from gyromag.acquire.sim import scenarios

    sim = scenarios.generate(name, seed=seed, **overrides)
    rows = by_sensor(sim.samples)[1]
    tr = sim.truth[1]
    return dict(
        name=name, fs_hz=float(sim.fs_hz), t_s=rows["device_time_s"].astype(np.float64),
        gyro_dps=np.rint(rows["gyro_dps"] / GYRO_LSB_DPS) * GYRO_LSB_DPS,
        mag_uT=np.rint(rows["mag_uT"] / MAG_LSB_UT) * MAG_LSB_UT,
        m_true=np.asarray(tr.m_unit), q=np.asarray(tr.q_world_sensor), truth=tr,
    )


def rotation_s_before(d: dict, t_end_s) -> float | None:
    """Seconds of rotation data (|gyro| > 10 deg/s) up to ``t_end_s`` (None if not converged)."""
    if t_end_s is None:
        return None
    t, w = d["t_s"], np.linalg.norm(d["gyro_dps"], axis=1)
    dt = np.diff(t, prepend=t[0])
    return float(np.sum(dt[(w > 10.0) & (t <= t_end_s)]))


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def run_site(d: dict) -> list[dict]:
    """All methods on one site -> rows of the table (plus the results, for the figures)."""
    t, g, M = d["t_s"], d["gyro_dps"], d["mag_uT"]
    n = len(t)
    rows = []

    def add(label, res, secs):
        s = scores(res, M, d["m_true"], d["q"])
        rows.append(dict(site=d["name"], method=label, res=res, ups=n / secs if secs > 0 else float("inf"),
                         conv=res.converged_at_s, rot=rotation_s_before(d, res.converged_at_s), **s))

    res, secs = _timed(lambda: batch_fit.fit_circles(M, g, t))
    add("1 circle fit", res, secs)
    ell, secs = _timed(lambda: batch_fit.fit_ellipsoid_aligned(M, t))
    add("1 ellipsoid (axis-aligned)", ell, secs)
    res, secs = _timed(lambda: batch_fit.fit_ellipsoid_full(M, t))
    add("1 ellipsoid (full)", res, secs)

    def online(cal):
        cal.update(t, g, M)
        return cal.result()

    res, secs = _timed(lambda: online(SeedCalibrator(d["fs_hz"], prior=ell)))
    add("2 seed EKF, prior = ellipsoid", res, secs)
    res, secs = _timed(lambda: online(SeedCalibrator(d["fs_hz"])))
    add("3 seed EKF, arbitrary init", res, secs)
    ProductionCalibrator(d["fs_hz"]).update(t[:10], g[:10], M[:10])  # JIT warm-up outside the timing
    res, secs = _timed(lambda: online(ProductionCalibrator(d["fs_hz"])))
    add("production EKF, arbitrary init", res, secs)
    return rows


#: Robustness cases (acquire.sim overrides): gyro bias, gains, offsets, sample rates.
ROBUST_CASES = (
    ("gyro bias 2 deg/s", dict(gyro_bias_dps=(2.0, -2.0, 2.0))),
    ("gains 0.7 / 1.3 / 1.0", dict(gain=(0.7, 1.3, 1.0))),
    ("gains 1.3 / 0.7 / 0.85", dict(gain=(1.3, 0.7, 0.85))),
    ("offsets (70, -60, 50) uT, ~2x field", dict(offset_uT=(70.0, -60.0, 50.0))),
    ("100 Hz", dict(fs_hz=100.0)),
    ("1 kHz", dict(fs_hz=1000.0)),
    ("noise x 2", dict(noise=2.0)),
)


def robustness(sites) -> str:
    """Production filter (arbitrary init) under the issue's robustness cases, vs the batch ellipsoid."""
    out = ["| site | case | converged_at_s (rotation s) | heading err RMS (deg) | ellipsoid heading (deg) | ratio | finite |",
           "|---|---|---:|---:|---:|---:|---|"]
    for site in sites:
        for label, ov in ROBUST_CASES:
            d = jig_data(site, **ov)
            cal = ProductionCalibrator(d["fs_hz"])
            m = cal.update(d["t_s"], d["gyro_dps"], d["mag_uT"])
            res = cal.result()
            h = scores(res, d["mag_uT"], d["m_true"], d["q"])["heading_rms_deg"]
            e = scores(batch_fit.fit_ellipsoid_aligned(d["mag_uT"]), d["mag_uT"], d["m_true"], d["q"])["heading_rms_deg"]
            conv = ("not converged: " + str(res.reason) if res.converged_at_s is None else
                    f"{res.converged_at_s:.1f} ({rotation_s_before(d, res.converged_at_s):.1f})")
            fin = bool(np.all(np.isfinite(m)) and np.all(np.isfinite(res.cov)))
            out.append(f"| {site} | {label} | {conv} | {h:.2f} | {e:.2f} | {h / e:.2f} | {fin} |")
    return "\n".join(out)


def table(rows: list[dict]) -> str:
    """The markdown table of exp1."""
    out = ["| site | method | heading err RMS (deg) | field-dir err RMS (deg) | \\|m\\| RMS | converged_at_s (rotation s) | updates/s |",
           "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        conv = "-" if r["conv"] is None else f"{r['conv']:.1f} ({r['rot']:.1f})"
        out.append(f"| {r['site']} | {r['method']} | {r['heading_rms_deg']:.2f} | {r['direction_rms_deg']:.2f} | "
                   f"{r['norm_rms']:.4f} | {conv} | {r['ups']:,.0f} |")
    return "\n".join(out)


def write_rrd(path: Path, data: list[dict], rows: list[dict]) -> None:
    """Raw (scaled by 1/|F| estimate) vs production-corrected field per jig plane, and the unit circle."""
    import rerun as rr
    import rerun.blueprint as rrb

    from .result import apply_calibration

    rec = rr.RecordingStream("gyromag_exp1")
    views = [rrb.Spatial2DView(origin=f"/{d['name']}/{plane}", name=f"{d['name']} {plane.upper()}")
             for d in data for plane in batch_fit.PLANES]
    open_rrd(rec, path, rrb.Blueprint(rrb.Grid(*views)))  # before logging: see open_rrd
    th = np.linspace(0, 2 * np.pi, 181)
    circle = np.column_stack([np.cos(th), np.sin(th)])
    for d in data:
        prod = next(r["res"] for r in rows if r["site"] == d["name"] and r["method"].startswith("production"))
        mc = apply_calibration(prod, d["mag_uT"], normalize=False)
        raw = d["mag_uT"] / prod.field_norm_uT
        segs = batch_fit.plane_segments(d["gyro_dps"])
        for plane, ((i, j), _k) in batch_fit.PLANES.items():
            sel = segs[plane]
            base = f"/{d['name']}/{plane}"
            rec.log(f"{base}/unit_circle", rr.LineStrips2D([circle], colors=[[128, 128, 128]]), static=True)
            rec.log(f"{base}/raw", rr.Points2D(raw[sel][:, [i, j]], colors=[[230, 80, 60]], radii=0.01), static=True)
            rec.log(f"{base}/corrected", rr.Points2D(mc[sel][:, [i, j]], colors=[[40, 140, 230]], radii=0.01), static=True)
    close_rrd(rec, path)


def open_rrd(rec, path, blueprint=None) -> None:
    """Send ``rec`` to the .rrd ``path`` (reproduce's figures). Call it before logging: rows logged
    before the file sink is set are handed to it inside rerun's save, which never returns if the
    file cannot be written (a full disk)."""
    check_room(path)
    try:
        rec.save(str(path), default_blueprint=blueprint)
    except RuntimeError as e:  # rerun's own write error
        raise OSError(errno.EIO, f"rerun could not write it ({str(e).split(': ')[-1]})", str(path)) from None


def close_rrd(rec, path) -> None:
    """Flush and close a recording opened with ``open_rrd``: an OSError naming ``path`` if rerun
    could not write it, where rerun's own flush and its exit-time shutdown would wait for ever."""
    import rerun as rr

    try:
        rec.flush(timeout_sec=10.0)
    except RuntimeError:  # "Flush timed out": the file sink is stuck
        rr.unregister_shutdown()
        raise OSError(errno.ENOSPC, "rerun could not finish writing it (is the disk full?)", str(path)) from None
    rec.disconnect()


OUTPUTS = ("exp1.md", "exp1.rrd")  # the files main writes into args.out


def main(args) -> int:
    """Entry of ``gyromag reproduce exp1``: args.out (dir), args.quick (one site)."""
    from gyromag.acquire.outputs import OutputSet

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sites = SITES[:1] if getattr(args, "quick", False) else SITES
    data = [jig_data(s) for s in sites]
    rows = [r for d in data for r in run_site(d)]
    md = ["# Experiment 1: magnetometer calibration on the rotation jig", "",
          "Final estimate of each method applied over the whole run; truth from acquire.sim. "
          "Heading error: heading of the corrected field in the world frame (TRUE orientation) minus that of "
          "the true Earth field; field-direction error: angle between corrected m and the true m.", "",
          table(rows), ""]
    if not getattr(args, "quick", False):
        rob = robustness(sites)
        md += ["## Robustness (production filter, arbitrary init)", "", rob, ""]
    text = "\n".join(md)
    with OutputSet() as outs:  # both files appear only when both are complete
        with naming(out / "exp1.md"):
            Path(outs.add(out / "exp1.md")).write_text(text)
        write_rrd(Path(outs.add(out / "exp1.rrd")), data, rows)
    print(text)
    print(f"wrote {out / 'exp1.md'} and {out / 'exp1.rrd'}")
    return 0
