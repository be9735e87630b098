"""Peak memory and wall time of the commands that read or write whole recordings (issue 15):
``export``, ``replay --speed max --save``, ``process`` and ``simulate --speed max --out``, each
run as a subprocess on a 20 min and a 60 min session log of the synthetic walk at 2 x 1 kHz.

Targets: each peaks at most 500 MB RSS, and the peak is the same for 20 and 60 min (memory
bounded by the window, not the recording); 1 h wall times no worse than before streaming
(export 15 s, replay 58 s, process 57 s on a shared 2-core machine).

The inputs are built if absent (benchmarks/bench_replay.py's build_log: the device's exact
bytes in 5 ms chunks): 20 min is 79 MB (2.4 M samples), 60 min 236 MB (7.2 M samples); about
15 s and 45 s to build. Outputs go to --dir too (a 60 min export is a 1.0 GB CSV; the .rrd
files a few hundred MB); they are deleted after each run unless --keep.

    .venv/bin/python benchmarks/bench_memory.py [--dir DIR] [--minutes 20 60] [--only export replay]
        [--gyromag PATH/TO/gyromag]   # another install's command, e.g. the code before streaming

Peak RSS is the child's own (os.wait4's ru_maxrss), wall time from start to exit.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))

TARGET_MB = 500.0
WALL_1H_S = {"export": 15.0, "replay": 58.0, "process": 57.0}
COMMANDS = ("export", "replay", "process", "simulate")


def run(argv: list[str]) -> tuple[float, float, int, str]:
    """(peak RSS MB, wall s, exit code, last stderr line) of one subprocess."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    lines = [ln for ln in err.strip().splitlines() if ln]
    return usage.ru_maxrss / 1024.0, wall, p.returncode, lines[-1] if lines else ""


def argv_of(cmd: str, exe: str, log: str, out: str, minutes: float) -> list[str]:
    if cmd == "export":
        return [exe, "export", log, "--out", out + ".csv", "--overwrite"]
    if cmd == "replay":
        return [exe, "replay", log, "--speed", "max", "--save", out + ".rrd", "--overwrite"]
    if cmd == "process":
        return [exe, "process", log, "--out", out + ".process", "--overwrite"]
    return [exe, "simulate", "walk", "--speed", "max", "--out", out + ".bin", "--duration", f"{minutes * 60:g}",
            "--rate", "1000", "--overwrite"]


def ensure_log(path: str, minutes: float) -> None:
    if os.path.exists(path):
        return
    from bench_replay import build_log

    t = time.perf_counter()
    build_log(path, minutes, 1000.0)
    print(f"built {path}: {minutes:g} min of 2 sensors at 1 kHz, {os.path.getsize(path) / 1e6:.0f} MB, "
          f"in {time.perf_counter() - t:.0f} s", flush=True)


def _remove(out: str) -> None:
    import shutil

    for ext in (".csv", ".rrd", ".bin"):
        if os.path.exists(out + ext):
            os.remove(out + ext)
    shutil.rmtree(out + ".process", ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=None, help="inputs and outputs (default: a new temporary directory)")
    ap.add_argument("--minutes", type=float, nargs="+", default=[20.0, 60.0])
    ap.add_argument("--only", nargs="+", choices=COMMANDS, default=list(COMMANDS))
    ap.add_argument("--gyromag", default=os.path.join(os.path.dirname(sys.executable), "gyromag"),
                    help="the gyromag command to measure (default: this environment's)")
    ap.add_argument("--keep", action="store_true", help="keep the outputs")
    args = ap.parse_args()
    d = args.dir or tempfile.mkdtemp(prefix="gyromag-bench-memory-")
    os.makedirs(d, exist_ok=True)
    peaks: dict[str, dict[float, float]] = {}
    print(f"{args.gyromag}; target: peak <= {TARGET_MB:.0f} MB, the same for every length", flush=True)
    for minutes in args.minutes:
        log = os.path.join(d, f"walk-{minutes:g}min.log")
        if any(c != "simulate" for c in args.only):
            ensure_log(log, minutes)
        for cmd in args.only:
            out = os.path.join(d, f"out-{cmd}-{minutes:g}min")
            rss, wall, code, last = run(argv_of(cmd, args.gyromag, log, out, minutes))
            if not args.keep:
                _remove(out)
            peaks.setdefault(cmd, {})[minutes] = rss
            wall_target = WALL_1H_S.get(cmd)
            wt = f" (1 h target {wall_target * minutes / 60:.0f} s pro rata)" if wall_target else ""
            ok = "ok" if rss <= TARGET_MB else "OVER"
            print(f"{cmd:8s} {minutes:4g} min: peak {rss:7.0f} MB ({ok}: target {TARGET_MB:.0f}), wall {wall:6.1f} s{wt}"
                  + ("" if code == 0 else f"  exit {code}: {last}"), flush=True)
    for cmd, by_len in peaks.items():
        if len(by_len) > 1:
            lo, hi = min(by_len), max(by_len)
            print(f"{cmd:8s} peak {hi:g} min / {lo:g} min: {by_len[hi] / by_len[lo]:.2f} (target: 1.00, flat)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
