"""Best of N timed runs, with a check that every run gave the same outputs: what the kernel and
Processor benchmarks (bench_orientation_kernel.py, bench_calib_kernel.py,
bench_processor_batches.py) share."""
from __future__ import annotations

import argparse


def timing_parser(doc: str, repeats: int, chunk: bool = False) -> argparse.ArgumentParser:
    """The options these benchmarks share: --duration (s of walk), --repeats (timed runs, best
    taken; default ``repeats``) and, with ``chunk``, --chunk (samples per kernel call)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0, help="walk length (s); default 40")
    ap.add_argument("--repeats", type=int, default=repeats, help=f"timed runs, best taken; default {repeats}")
    if chunk:
        ap.add_argument("--chunk", type=int, default=30, help="samples per call; default 30 (a live batch)")
    return ap


def best_of(run_once, repeats: int) -> tuple[list[float], str]:
    """``run_once()`` -> (CPU s, digest of its outputs), called ``repeats`` times; returns the CPU
    times and the digest (or a line saying that the runs differ)."""
    times, digests = [], set()
    for _ in range(repeats):
        cpu, d = run_once()
        times.append(cpu)
        digests.add(d)
    return times, digests.pop() if len(digests) == 1 else f"DIFFERS between runs: {sorted(digests)}"


def figures(per: list[float], unit: str) -> str:
    """'<best> <unit> (best of N; all: ...)' for per-run figures ``per``."""
    return f"{min(per):.3f} {unit} (best of {len(per)}; all: {', '.join(f'{x:.3f}' for x in per)})"
