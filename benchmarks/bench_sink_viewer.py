"""CPU cost of the live viewer's sink per batch: ``RerunSink.log_output`` with no flush period (what
``live --spawn`` / ``--connect`` run), fed the Processor's outputs of a 2 x 1 kHz walk in batches
of the viewer's cadence (``viz.pipeline.VIEWER_READER_COALESCE_S``, 50 ms; ``--batch-ms``), plus a
health row every 0.2 s as the pipeline logs it.

Prints ms of this thread's CPU per batch (best of ``--repeats`` runs, a fresh sink each; the
Processor's outputs are computed once, before the clock starts) and what that is as % of one core
at that batch rate. The cost is mostly per batch, not per sample: 1.20 ms at 40 ms and 1.23 ms at
50 ms (2026-12-22), so fewer batches cost less. rerun's own threads (encoding, sending) are not
counted: the stream goes to a memory sink. What the sink logs is checked by tests/test_viz_sink.py
and test_viz_replay.py.

Run: .venv/bin/python benchmarks/bench_sink_viewer.py [--repeats 5] [--batch-ms 50] [--profile]
"""
from __future__ import annotations

import cProfile
import pstats
import time

import numpy as np
import rerun as rr
from best_of import figures, timing_parser
from bench_processor_batches import batches, processor
from gyromag.viz import entities as E
from gyromag.viz.health import LatencyStats
from gyromag.viz.pipeline import VIEWER_READER_COALESCE_S
from gyromag.viz.rerun_sink import RerunSink, SinkSettings


def outputs(bs: list[dict]) -> list:
    p = processor()
    return [p.update(b) for b in bs]


def run(outs: list, batch_s: float) -> float:
    """CPU s of this thread in the sink over all batches (as viz.pipeline.LivePipeline._process
    calls it: log_output, the latency of the batch's samples, a health row when due)."""
    rec = rr.RecordingStream("gyromag-bench-sink")
    mem = rec.memory_recording()
    sink = RerunSink(rec, SinkSettings(flush_period_s=0.0), thigh_id=1, clock_s=lambda: now)
    latency = LatencyStats()
    cpu = 0.0
    for k, out in enumerate(outs):
        now = (k + 1) * batch_s + 0.005  # the read came 5 ms before
        c0 = time.thread_time()
        sink.log_output(out)
        latency.add((now - np.concatenate([so.host_time_s for so in out.sensors.values()])) * 1e3)
        if sink.health_due(now):
            lat = latency.take_period()
            sink.log_health(now, {E.RATE: {E.rate(1): 1000.0, E.rate(2): 1000.0},
                                  E.LATENCY: dict(zip(E.LATENCY_SERIES, lat.tolist()))})
        cpu += time.thread_time() - c0
    sink.close()
    rec.flush()
    mem.drain_as_bytes()
    return cpu


def main() -> None:
    ap = timing_parser(__doc__, 5)
    ap.add_argument("--batch-ms", type=float, default=1e3 * VIEWER_READER_COALESCE_S,
                    help=f"batch length (ms); default {1e3 * VIEWER_READER_COALESCE_S:g} (the viewer cadence)")
    ap.add_argument("--profile", action="store_true", help="also print the top cProfile entries of one run")
    a = ap.parse_args()
    batch_s = a.batch_ms / 1e3
    outs = outputs(batches(a.duration, batch_s))
    run(outs[: int(3.0 / batch_s)], batch_s)  # first conversions, caches
    per = [1e3 * run(outs, batch_s) / len(outs) for _ in range(a.repeats)]
    print(f"{len(outs)} batches of {a.batch_ms:g} ms, 2 sensors x 1000 Hz, viewer sink (no flush period)")
    print(f"sink: {figures(per, 'ms/batch')}")
    print(f"= {100 * min(per) * 1e-3 / batch_s:.1f} % of one core at {1 / batch_s:.0f} batches/s")
    if a.profile:
        pr = cProfile.Profile()
        pr.enable()
        run(outs, batch_s)
        pr.disable()
        st = pstats.Stats(pr)
        st.sort_stats("tottime").print_stats(30)


if __name__ == "__main__":
    main()
