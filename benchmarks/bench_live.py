"""Live pipeline under load: 2 sensors at 1 kHz over a pty, into rerun (an .rrd file, or a real viewer server).

Runs ``gyromag live --simulate walk --fs 1000``'s code path (viz.commands.run_live) for N seconds
and prints: frames lost, ring overruns, latency from a chunk's read (host_time_s) to the sink's
log call (p50/p99/max; the bytes may wait up to PipelineSettings.reader_coalesce_s in the OS
buffer before the read, and with --flush F the sink hands rows to rerun every F s), CPU of the
pipeline as % of one core (process CPU minus the synthetic device's own thread, which stands in
for the hardware), and RSS over time (bounded memory; the simulated scenario is generated
before the clock starts, so the first figure includes it).
Targets: 0 frames lost, 0 ring overruns, p99 <= 50 ms, CPU <= 15 %.

    .venv/bin/python benchmarks/bench_live.py [--seconds 60] [--fs 1000] [--flush 0] [--connect]

``--flush`` is the sink's flush period (s). The default is what ``gyromag live --save`` uses (1 s:
rows are buffered and handed to rerun once a second, which keeps files small); 0 sends every
batch, which is what a spawned or connected live viewer gets (lowest latency, about twice the CPU).
``--connect`` is ``gyromag live --connect URL``: the bench starts a real rerun server (rerun's own
binary, ``rerun --port P --save FILE``, tests/rerun_server.py), sends to it, and reports what it
received; the server's CPU is its own process, not counted. It also takes the viewer's cadence
(``PipelineSettings.for_sink("connect")``: 50 ms reader coalesce), as ``live --connect`` does;
``--coalesce`` / ``--batch`` override it.
``--device process`` runs the synthetic device as ``gyromag simulate walk`` in its own process and
this one as ``gyromag live --port PTY --thigh 1 --shank 2``: the path of a user with hardware
(rates learnt from the stream, the knee not held for a calibration phase, no device thread
sharing this process's GIL). The default, ``thread``, is ``live --simulate walk``.
``--idle S`` (default 20) first runs the same session on a silent port for S s and prints the
pipeline's CPU also net of that idle run (what the pipeline's threads, rerun's and the
interpreter cost at rest).

Soak (issue 15: 2 x 1 kHz for 1 h with 0 lost, 0 overruns, RSS flat after the first 2 minutes;
a benchmark, not CI). The default sink is ``live --save``'s file sink; it takes about 62 minutes
(the synthetic device generates the hour's samples first, which takes a minute or two and stays
in memory, flat, for the whole run)::

    nohup .venv/bin/python benchmarks/bench_live.py --seconds 3600 > soak.txt 2>&1 &

RSS is sampled every ``--rss-period`` s (default 5; 30 for runs over 10 minutes). The soak's
figures: ``RSS at 2 min`` and ``RSS at the end``, and ``RSS slope after 2 min``, the least-squares
slope of RSS over time from 120 s on, in MB/h (flat: within a few MB/h of 0, about the noise of
the allocator); frames lost and ring overruns must be 0.
"""
from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

CLK = os.sysconf("SC_CLK_TCK")


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def thread_cpu_s(native_id: int) -> float:
    """CPU time (user + system) of one thread of this process, from /proc."""
    try:
        with open(f"/proc/self/task/{native_id}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / CLK
    except (OSError, IndexError):
        return 0.0


class Monitor(threading.Thread):
    """Samples RSS and CPU every ``period_s``; the device thread's CPU is tracked separately."""

    def __init__(self, period_s: float = 5.0) -> None:
        super().__init__(name="bench-monitor", daemon=True)
        self.period_s = period_s
        self.rows: list[tuple[float, float, float]] = []  # (t_s, rss_MB, process_cpu_s)
        self.device_cpu_s = 0.0
        self._halt = threading.Event()  # not _stop: that name is threading.Thread's own (called after a fork)
        self.t0 = time.monotonic()
        self.cpu0 = time.process_time()
        self.thread_cpu0: dict[int, float] = {}
        self.thread_cpu: dict[int, float] = {}
        self.thread_names: dict[int, str] = {}
        self.baseline = True

    def _device_cpu(self) -> float:
        for t in threading.enumerate():
            if t.name == "gyromag-sim-device" and t.native_id is not None:
                self.device_cpu_s = max(self.device_cpu_s, thread_cpu_s(t.native_id))
        return self.device_cpu_s

    def sample_threads(self) -> None:
        """CPU so far of every thread of the process (Python threads by name; the rest are rerun's
        native threads); the first call is the baseline."""
        names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
        for tid in os.listdir("/proc/self/task"):
            tid = int(tid)
            cpu = thread_cpu_s(tid)
            if tid in names:
                self.thread_names[tid] = names[tid]
            if tid not in self.thread_cpu0:
                self.thread_cpu0[tid] = cpu if self.baseline else 0.0
            self.thread_cpu[tid] = max(self.thread_cpu.get(tid, 0.0), cpu)
        self.baseline = False

    def thread_split(self) -> dict[str, float]:
        """CPU seconds per kind of thread since the baseline (threads seen at the samples)."""
        out: dict[str, float] = {}
        for tid, cpu in self.thread_cpu.items():
            name = self.thread_names.get(tid, "rerun's native threads")
            name = "reader" if "reader" in name else name
            out[name] = out.get(name, 0.0) + cpu - self.thread_cpu0.get(tid, 0.0)
        return out

    def run(self) -> None:
        self.sample_threads()
        next_row = time.monotonic() + self.period_s
        while not self._halt.wait(1.0):  # threads every second (a reader's CPU until it stops), RSS every period
            self._device_cpu()
            self.sample_threads()
            if time.monotonic() >= next_row:
                next_row += self.period_s
                self.rows.append((time.monotonic() - self.t0, rss_mb(), time.process_time() - self.cpu0))

    def stop(self) -> None:
        self._device_cpu()
        self._halt.set()


class DeviceProcess:
    """``gyromag simulate walk`` in its own process: the pty it serves stands in for the hardware."""

    def __init__(self, proc, port: str) -> None:
        self.proc, self.port = proc, port

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def start_device_process(fs_hz: float, duration_s: float) -> DeviceProcess:
    """Start the synthetic device process and wait for the pty path it prints."""
    cmd = [sys.executable, "-c", "from gyromag.viz.cli import run; run()", "simulate", "walk",
           "--rate", f"{fs_hz:g}", "--duration", f"{duration_s:g}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    port = proc.stdout.readline().strip()
    if not port:
        proc.kill()
        raise SystemExit("bench_live: the synthetic device process printed no port")
    # whatever else it prints is read away, so a full pipe never stalls the device
    threading.Thread(target=proc.stdout.read, name="bench-device-stdout", daemon=True).start()
    return DeviceProcess(proc, port)


def idle_cpu_pct(run_live, choice, seconds: float, flush, settings) -> float:
    """CPU (% of one core) of the same live session on a port that sends nothing, for ``seconds``
    after 5 s of start-up: what the pipeline's threads, rerun's and the interpreter cost at rest
    (the reference the target is measured against)."""
    master, slave = os.openpty()  # the master stays open and silent: the reader sees no data, no hang-up
    marks = []

    def mark() -> None:
        for wait_s in (5.0, seconds):
            time.sleep(wait_s)
            marks.append((time.monotonic(), time.process_time()))

    threading.Thread(target=mark, name="bench-idle-marks", daemon=True).start()
    try:
        run_live([os.ttyname(slave)], None, None, choice, seconds + 6.0, out=io.StringIO(), flush_period_s=flush,
                 settings=settings, thigh_id=1, shank_id=2)
    finally:
        os.close(slave)
        os.close(master)
    (t0, c0), (t1, c1) = marks[:2]
    return 100.0 * (c1 - c0) / (t1 - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--fs", type=float, default=1000.0)
    ap.add_argument("--flush", type=float, default=None,
                    help="sink flush period (s); default: live --save's (1 s); 0 = every batch (the live-viewer setting)")
    ap.add_argument("--connect", action="store_true",
                    help="send to a real rerun server that the bench starts (live --connect's settings)")
    ap.add_argument("--device", choices=("thread", "process"), default="thread",
                    help="where the synthetic device runs: 'thread' (live --simulate walk: a thread of this "
                         "process, its own CPU subtracted) or 'process' (gyromag simulate walk in its own process, "
                         "and this process runs live --port PTY: the path of a user with hardware)")
    ap.add_argument("--idle", type=float, default=20.0,
                    help="seconds of an idle run first (the same session on a silent port), whose CPU the "
                         "pipeline's is also given net of; 0 = none")
    ap.add_argument("--keep", default=None, help="directory to keep live.rrd in")
    ap.add_argument("--coalesce", type=float, default=None, help="reader coalesce time (s); default PipelineSettings'")
    ap.add_argument("--batch", type=float, default=None, help="processing batch period (s); default PipelineSettings'")
    ap.add_argument("--rss-period", type=float, default=None,
                    help="RSS sampling period (s); default 5, or 30 for runs over 10 minutes")
    args = ap.parse_args()

    from gyromag.viz.commands import run_live
    from gyromag.viz import recording
    from gyromag.viz.recording import SinkChoice

    d = args.keep or tempfile.mkdtemp(prefix="gyromag-bench-live-")
    os.makedirs(d, exist_ok=True)
    mon = Monitor(args.rss_period or (30.0 if args.seconds > 600 else 5.0))
    started = {}

    def on_batch(now_s, samples):  # first batch: the session is streaming; start the CPU clock here
        if not started:
            started["t"] = time.monotonic()
            started["cpu"] = time.process_time()
            started["dev"] = mon._device_cpu()
            mon.t0, mon.cpu0 = started["t"], started["cpu"]
            mon.start()

    out = io.StringIO()
    import gyromag.viz.pipeline as vp
    steps = []
    orig_init = vp.Step.__init__

    def init(self, *a, **k):  # keep a handle on the session's Step to read its CPU split
        orig_init(self, *a, **k)
        steps.append(self)

    vp.Step.__init__ = init
    from gyromag.viz.pipeline import PipelineSettings

    ps = PipelineSettings.for_sink("connect" if args.connect else "save")  # as live chooses for its sink
    if args.coalesce is not None:
        ps.reader_coalesce_s = args.coalesce
    if args.batch is not None:
        ps.batch_period_s = args.batch

    def sink(file_name: str, received_name: str):
        """(SinkChoice, server or None, .rrd path): a real rerun server that the bench starts, which
        saves what it receives to d/received_name (--connect), or the file d/file_name."""
        if not args.connect:
            path = os.path.join(d, file_name)
            return SinkChoice("save", path), None, path
        from rerun_server import RerunServer

        path = os.path.join(d, received_name)
        server = RerunServer(path).start()
        return SinkChoice("connect", server.url), server, path

    idle = None
    if args.idle > 0:
        idle_choice, idle_server, _ = sink("idle.rrd", "idle-received.rrd")
        try:
            idle = idle_cpu_pct(run_live, idle_choice, args.idle, args.flush, ps)
        finally:
            if idle_server is not None:
                idle_server.stop()
    choice, server, rrd = sink("live.rrd", "received.rrd")
    device = None
    ports, simulate, ids = None, "walk", {}
    if args.device == "process":
        device = start_device_process(args.fs, args.seconds + 15.0)
        ports, simulate, ids = [device.port], None, {"thigh_id": 1, "shank_id": 2}  # walk's thigh and shank
    try:
        s = run_live(ports, simulate, None, choice, args.seconds, fs_hz=args.fs, out=out,
                     on_batch=on_batch, flush_period_s=args.flush, settings=ps, **ids)
    finally:
        if server is not None:
            server.stop()
        if device is not None:
            device.stop()
    mon.stop()
    wall = time.monotonic() - started["t"]
    cpu = time.process_time() - started["cpu"]
    dev = mon.device_cpu_s - started["dev"]
    print(out.getvalue().rstrip())
    flush = steps[-1].sink.settings.flush_period_s
    mode = ("live --connect to a real rerun server" if args.connect else "the live-viewer setting") if flush == 0 else "live --save's setting" if args.flush is None else "set"
    where = "its own process (live --port PTY)" if args.device == "process" else "a thread of this process (live --simulate)"
    print(f"\nbench_live: 2 sensors x {args.fs:g} Hz over a pty for {args.seconds:g} s (sink flush {flush:g} s, {mode}; "
          f"synthetic device in {where})")
    print(f"  samples processed    {s.samples}  ({s.samples / max(s.duration_s, 1e-9):.0f}/s, "
          f"in {s.batches / max(s.duration_s, 1e-9):.1f} batches/s)")
    print(f"  frames lost          {s.frames_lost}   (target 0)")
    print(f"  ring overruns        {s.ring_overruns}   (target 0)")
    co = 1e3 * ps.reader_coalesce_s
    print(f"  latency p50/p99/max  {s.latency_p50_ms:.1f} / {s.latency_p99_ms:.1f} / {s.latency_max_ms:.1f} ms from the read "
          f"(target p99 <= 50 ms); from the bytes' arrival, with their OS-buffer wait before the read "
          f"(<= {co:.0f} ms), p99 <= {s.latency_p99_ms + co:.1f} ms")
    if s.points_latency_p99_ms == s.points_latency_p99_ms:
        tick = 1e3 * getattr(recording, "VIEWER_FLUSH_TICK_S", 0.008) if flush == 0 else 0.0  # rerun's default 8 ms before
        print(f"  points latency p99   {s.points_latency_p99_ms:.1f} ms from the read (point clouds and pose; "
              f"with rerun's batcher tick (<= {tick:.0f} ms) <= {s.points_latency_p99_ms + tick:.1f} ms; target <= 100 ms)")
    print(f"  CPU, pipeline        {100 * (cpu - dev) / wall:.1f} % of one core   (target <= 15 %; "
          f"whole process {100 * cpu / wall:.1f} %, synthetic device thread {100 * dev / wall:.1f} %)")
    if idle is not None:
        print(f"  CPU, idle run        {idle:.1f} % of one core (the same session on a silent port, {args.idle:g} s); "
              f"the pipeline net of it: {100 * (cpu - dev) / wall - idle:.1f} %")
    st = steps[-1]
    split = mon.thread_split()
    if split:
        print("  CPU by thread        " + ", ".join(f"{k} {100 * v / wall:.1f} %" for k, v in sorted(split.items(), key=lambda kv: -kv[1]))
              + " (sampled every second)")
    print(f"  of which processing  {100 * s.processing_cpu_s / wall:.1f} % (thread: Processor {100 * st.processor_cpu_s / wall:.1f} %, "
          f"sink {100 * st.sink_cpu_s / wall:.1f} %); the rest is the reader thread (decoder) and rerun's threads")
    if mon.rows:
        step = max(1, len(mon.rows) // 12)
        print("  RSS over time        " + ", ".join(f"{t:.0f}s {r:.0f}MB" for t, r, _ in mon.rows[::step]))
        first, last = mon.rows[0][1], mon.rows[-1][1]
        print(f"  RSS growth           {last - first:+.1f} MB from {mon.rows[0][0]:.0f} s to {mon.rows[-1][0]:.0f} s")
        warm = [r for r in mon.rows if r[0] >= 120.0]
        if len(warm) > 1:
            print(f"  RSS after warm-up    {warm[-1][1] - warm[0][1]:+.1f} MB from {warm[0][0]:.0f} s to {warm[-1][0]:.0f} s "
                  "(the first 2 minutes hold the first-time allocations: allocator pools, the knee's pair window)")
            t_w = np.array([r[0] for r in warm])
            rss_w = np.array([r[1] for r in warm])
            slope = np.polyfit(t_w / 3600.0, rss_w, 1)[0]
            print(f"  RSS at 2 min         {rss_w[0]:.1f} MB ({t_w[0]:.0f} s); at the end {rss_w[-1]:.1f} MB ({t_w[-1]:.0f} s); "
                  f"max {max(r[1] for r in mon.rows):.1f} MB")
            print(f"  RSS slope after 2 min {slope:+.1f} MB/h (least squares over {len(warm)} samples; flat = about 0)")
    print(f"  .rrd                 {rrd} ({os.path.getsize(rrd) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
