"""CPU cost of ``Processor.update`` per live batch: 2 sensors x 1 kHz, online calibration, knee on
(thigh 1, shank 2), fed 30 ms batches as {sensor id: table} like the live rings give them.

Prints ms of this thread's CPU per batch (best of ``--repeats`` runs, a fresh Processor each),
what that is as % of one core at 33 batches/s, and a sha256 digest of every output (sensor
arrays, knee, events), so a change can be checked to leave the numbers bit-identical.

Run: .venv/bin/python benchmarks/bench_processor_batches.py [--repeats 3] [--profile]
"""
from __future__ import annotations

import cProfile
import hashlib
import pstats
import time

import numpy as np
from best_of import best_of, figures, timing_parser
from gyromag.acquire.sim import scenarios
from gyromag.fusion.processor import Processor

FS_HZ = 1000.0
CHUNK_S = 0.004  # host times: each sample is received with the end of its 4 ms USB chunk


def batches(duration_s: float, batch_s: float = 0.03) -> list[dict]:
    """The walk split into ``batch_s`` batches of {sensor id: contiguous table}, by host time."""
    sim = scenarios.generate("walk", seed=0, fs_hz=FS_HZ, duration_s=duration_s)
    s = sim.samples.copy()
    if np.isnan(s["host_time_s"]).all():  # the synthetic device has no host clock
        s["host_time_s"] = (np.floor(s["device_time_s"] / CHUNK_S) + 1) * CHUNK_S + 0.0015
    k = np.floor(s["host_time_s"] / batch_s).astype(np.int64)
    out = []
    for b in np.unique(k):
        rows = s[k == b]
        out.append({int(sid): np.ascontiguousarray(rows[rows["sensor_id"] == sid])
                    for sid in np.unique(rows["sensor_id"])})
    return out


def processor() -> Processor:
    """As viz.commands._make_processor builds the live one (online calibration, knee on)."""
    return Processor(calibration=None, thigh_id=1, shank_id=2, fs_hz=FS_HZ, knee=True)


def run(bs: list[dict]) -> tuple[float, list]:
    """(CPU s in Processor.update over all batches, the outputs incl. finish's)."""
    p = processor()
    outs, cpu = [], 0.0
    for b in bs:
        c0 = time.thread_time()
        o = p.update(b)
        cpu += time.thread_time() - c0
        outs.append(o)
    outs.append(p.finish())
    return cpu, outs


def digest(outs: list) -> str:
    h = hashlib.sha256()
    for o in outs:
        for sid in sorted(o.sensors):
            so = o.sensors[sid]
            for name in ("device_time_s", "host_time_s", "mag_raw_uT", "mag_unit", "q_world_sensor",
                         "gyro_bias_dps", "flags", "common_time_s", "timeline_s", "gyro_dps"):
                h.update(np.ascontiguousarray(getattr(so, name)).tobytes())
            h.update(repr(so.heading_reopened_s).encode())
            if so.calib is not None:
                h.update(np.ascontiguousarray(so.calib.matrix).tobytes() + np.asarray(so.calib.offset).tobytes())
                h.update(repr((so.calib.converged, so.calib.n_samples)).encode())
        if o.knee is not None:
            for name in ("time_s", "knee_deg", "axis_known", "timeline_s"):
                h.update(np.ascontiguousarray(getattr(o.knee, name)).tobytes())
        for ev in o.events:
            h.update(repr((ev.kind, ev.text, ev.time_s, ev.device_time_s)).encode())
    return h.hexdigest()


def main() -> None:
    ap = timing_parser(__doc__, 3)
    ap.add_argument("--batch-ms", type=float, default=30.0, help="batch length (ms); default 30 (live)")
    ap.add_argument("--profile", action="store_true", help="also print the top cProfile entries of one run")
    a = ap.parse_args()
    bs = batches(a.duration, a.batch_ms / 1e3)
    run(bs[: int(3e3 / a.batch_ms)])  # numba: compile or load the caches

    def once():
        cpu, outs = run(bs)
        return cpu, digest(outs)

    times, dig = best_of(once, a.repeats)
    per = [1e3 * t / len(bs) for t in times]
    best = min(per)
    print(f"{len(bs)} batches of {a.batch_ms:g} ms, 2 sensors x {FS_HZ:.0f} Hz, "
          f"{sum(len(v) for b in bs for v in b.values())} samples")
    print(f"Processor.update: {figures(per, 'ms/batch')}")
    print(f"= {100 * best * 1e-3 * 33:.1f} % of one core at 33 batches/s "
          f"({100 * min(times) / a.duration:.1f} % of the {a.duration:g} s walk's real time)")
    print("digest " + dig)
    if a.profile:
        pr = cProfile.Profile()
        pr.enable()
        run(bs)
        pr.disable()
        st = pstats.Stats(pr)
        st.sort_stats("cumulative").print_stats(35)
        st.sort_stats("tottime").print_stats(30)


if __name__ == "__main__":
    main()
