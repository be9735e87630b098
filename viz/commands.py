"""Subcommands owned by viz/: ``live``, ``replay`` and ``demo`` (registered by viz/cli.py)."""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

from acquire.errors import UserError


def register(sub) -> None:
    """Called once by viz.cli.build_parser to add this package's subcommands."""
    _register_live(sub)
    _register_replay(sub)
    _register_demo(sub)


def _add_sink_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--save", metavar="OUT.rrd", help="write the rerun recording to this .rrd file (open it with: rerun OUT.rrd)")
    g.add_argument("--spawn", action="store_true", help="spawn a rerun viewer (needs a display)")
    g.add_argument("--connect", metavar="URL", help="send to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")


# --- live ----------------------------------------------------------------------------------
def _register_live(sub) -> None:
    from acquire.commands import baud_rate

    p = sub.add_parser(
        "live",
        help="live view: serial port(s) or the synthetic device -> online calibration and knee angle -> rerun",
        description="Read one or two serial ports (or the synthetic device on a pty, through the same serial "
        "reader), calibrate the magnetometers online, estimate orientation and the knee angle, and log "
        "everything to rerun. Without --save/--spawn/--connect: a viewer is spawned when there is a display, "
        "else the recording is saved to gyromag-live.rrd. Ctrl-C or the end of --duration stops cleanly.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--port", action="append", metavar="P", help="serial port (repeat for a second receiver)")
    src.add_argument("--simulate", metavar="SCENARIO",
                     help="run the synthetic device on a pty: jig-park, jig-basement, jig-floor28, walk-park, walk-basement, walk-floor28, walk, static")
    p.add_argument("--record", metavar="SESSION.log", help="also record the raw bytes to this session log")
    _add_sink_options(p)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--calibration", metavar="FILE", help="start from this calibration file (gyromag calibrate output)")
    p.add_argument("--fs", type=float, default=None, metavar="HZ", help="--simulate only: sample rate (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="--simulate only: random seed (default 0)")
    p.add_argument("--sim-speed", type=float, default=1.0, metavar="X",
                   help="--simulate only: the device plays the scenario X times faster than real time (default 1)")
    p.add_argument("--baud", type=baud_rate, default=921600, help="baud rate (default 921600)")
    p.set_defaults(func=cmd_live)


def _load_calibration(path: str | None):
    if not path:
        return None
    from calib.storage import load_for_use

    if not os.path.exists(path):
        raise UserError(f"{path}: no such calibration file")
    return load_for_use(path, lambda line: print(f"gyromag: {line}", file=sys.stderr))


def _make_processor(calibration, sensor_ids, fs_hz=None):
    """The Processor for ``sensor_ids`` (two sensors: the lower id is the thigh), with their rates."""
    from fusion.processor import Processor

    ids = sorted(int(s) for s in sensor_ids)
    thigh, shank = (ids[0], ids[1]) if len(ids) >= 2 else (None, None)
    return Processor(calibration=calibration, thigh_id=thigh, shank_id=shank, fs_hz=fs_hz), thigh


def warm_up(calibration, sensor_ids, fs_hz=None) -> None:
    """Run one throwaway second of still samples through a fresh Processor before going live, so
    numba's first-call compilation does not land in the first live batches (a latency spike)."""
    import numpy as np

    from acquire.samples import empty

    ids = sorted(int(s) for s in sensor_ids)
    p, _ = _make_processor(calibration, ids, fs_hz)
    n = 100
    s = empty(n * len(ids))
    for k, sid in enumerate(ids):
        r = slice(k * n, (k + 1) * n)
        s["sensor_id"][r] = sid
        s["seq"][r] = np.arange(n)
        s["device_time_us"][r] = np.arange(n) * 10_000
        s["device_time_s"][r] = np.arange(n) * 0.01
        s["host_time_s"][r] = np.arange(n) * 0.01
        s["acc_g"][r] = (0.0, 0.0, 1.0)
        s["mag_uT"][r] = (20.0, 0.0, -40.0)
    p.update(s)
    p.finish()


def sample_rates_hz(samples, device_info: dict | None = None) -> dict:
    """Per-sensor sample rate: from the device-info frames when present, else the median device-time step."""
    import numpy as np

    out = {}
    info = device_info or {}
    for sid in np.unique(samples["sensor_id"]).tolist():
        inf = info.get(sid)
        if inf and inf.get("sample_rate_hz"):
            out[int(sid)] = float(inf["sample_rate_hz"])
            continue
        t = samples["device_time_s"][samples["sensor_id"] == sid]
        d = np.diff(t)
        d = d[d > 0]
        if d.size:
            out[int(sid)] = float(round(1.0 / np.median(d), 3))
    return out


def _sink_settings(choice):
    from .rerun_sink import SinkSettings

    # A file is not watched while it is written: buffer ~1 s per chunk (much smaller .rrd files).
    return SinkSettings(flush_period_s=1.0 if choice.kind == "save" else 0.0)


def run_live(ports: list[str] | None, simulate: str | None, record: str | None, choice, duration_s: float | None,
             calibration=None, fs_hz: float | None = None, seed: int = 0, baud: int = 921600,
             out=sys.stdout, settings=None, sim_speed: float = 1.0, on_batch=None, flush_period_s: float | None = None):
    """The live session behind ``gyromag live`` and ``gyromag demo``; returns the LiveSummary."""
    from acquire.sessionlog import SessionLogWriter

    from .blueprint import build_blueprint
    from .pipeline import LivePipeline, PipelineSettings, Step
    from .recording import open_recording
    from .rerun_sink import RerunSink

    settings = settings or PipelineSettings(baudrate=baud)
    device = None
    if simulate:
        from acquire.sim import scenarios
        from acquire.sim.device import DeviceSettings, SyntheticDevice

        sim_len = None if duration_s is None else (duration_s + 5.0) * sim_speed
        try:
            sim = scenarios.generate(simulate, seed=seed, fs_hz=fs_hz, duration_s=sim_len)
        except (KeyError, ValueError) as e:
            raise UserError(f"--simulate {simulate}: {e}") from None
        device = SyntheticDevice(sim, settings=DeviceSettings(speed=sim_speed))
        ports = [device.port_path]
        sensor_ids = list(sim.sensor_ids)
        source = f"synthetic device '{sim.name}' ({sim.fs_hz:g} Hz, sensors {', '.join(map(str, sensor_ids))}) on pty {device.port_path}"
    else:
        if len(ports) > 2:
            raise UserError("at most two --port options (one per receiver)")
        from acquire.reader import open_port

        for url in ports:  # fail with one line before creating any file (PortError is a UserError)
            open_port(url, baud).close()
        sensor_ids = [1, 2]
        source = "port(s) " + ", ".join(ports)
    try:
        if record and os.path.exists(record):
            raise UserError(f"{record} already exists: choose another --record path")
        rate = float(sim.fs_hz) if simulate else None
        warm_up(calibration, sensor_ids, rate)
        t0 = time.monotonic()  # session start: host_time 0
        processor, thigh = _make_processor(calibration, sensor_ids, fs_hz=rate)
        writer = None
        rec = open_recording(choice, build_blueprint(sensor_ids, knee=thigh is not None), stream_file=True)
        ss = _sink_settings(choice)
        if flush_period_s is not None:
            ss.flush_period_s = float(flush_period_s)
        sink = RerunSink(rec, ss, thigh_id=thigh)
        step = Step(processor, sink)
        if device is not None:
            device.start()
            ports = [device.port_path]
        if record:
            try:
                writer = SessionLogWriter(record, ports, t0_monotonic_s=t0, extra_header={"source": source})
            except OSError as e:
                raise UserError(f"cannot create {record}: {e.strerror or e}") from None
        pipe = LivePipeline(ports, step, writer, settings, t0_monotonic_s=t0, on_batch=on_batch)
        print(f"live: {source}", file=out)
        if record:
            print(f"live: recording raw bytes to {record}", file=out)
        print(f"live: {choice.describe()}" + (" (no display, so saving a file)" if choice.defaulted and choice.kind == "save" else ""), file=out)
        print("live: running" + (f" for {duration_s:g} s" if duration_s else " until Ctrl-C"), file=out, flush=True)
        try:
            summary = pipe.run(duration_s)
        finally:  # also when a port cannot be opened or the Processor fails
            rrd_error = _close_live_outputs(rec, choice, writer, out)
    finally:
        if device is not None:
            device.stop()
    note = f"bytes wait up to {1e3 * settings.reader_coalesce_s:.0f} ms in the OS buffer before the read"
    if choice.kind == "save" and ss.flush_period_s > 0:
        note += f"; the file sink hands rows to rerun every {ss.flush_period_s:g} s"
    _print_live_summary(summary, choice, out, note)
    if summary.fatal:
        raise UserError(summary.fatal)
    if rrd_error:
        raise UserError(rrd_error)
    if summary.interrupted:
        raise KeyboardInterrupt  # the one rule: an interrupted command exits 130 (viz/boundary.py)
    return summary


def _close_live_outputs(rec, choice, writer, out) -> str | None:
    """The .rrd (or viewer) and the session log, closed with Ctrl-C ignored; the .rrd's problem, if any."""
    from .boundary import signals_ignored
    from .recording import close_recording, finalize_rrd

    with signals_ignored():
        rrd_error = close_recording(rec, choice)
        if writer is not None and not writer.closed:
            writer.close()
        if choice.kind == "save" and rrd_error is None:
            finalize_rrd(choice.target, out)  # written without the footer, so memory stayed flat
    return rrd_error


def _print_live_summary(s, choice, out, latency_note: str = "") -> None:
    print(f"live: {s.samples} samples in {s.duration_s:.1f} s, {s.batches} batches; frames lost {s.frames_lost}, "
          f"CRC errors {s.crc_errors}, ring overruns {s.ring_overruns}, reconnects {s.reconnects}", file=out)
    if s.latency_p99_ms == s.latency_p99_ms:
        print(f"live: latency chunk read -> sink: p50 {s.latency_p50_ms:.1f} ms, p99 {s.latency_p99_ms:.1f} ms, "
              f"max {s.latency_max_ms:.1f} ms" + (f" ({latency_note})" if latency_note else ""), file=out)
    for sid, t in sorted(s.converged.items()):
        print(f"live: sensor {sid}: calibration converged" + (f" at {t:.1f} s" if t == t else ""), file=out)
    if s.record_path:
        print(f"live: session log: {s.record_path} (replay it with: gyromag replay {s.record_path})", file=out)
    print(f"live: {choice.describe()}", file=out, flush=True)


def cmd_live(args: argparse.Namespace) -> int:
    from .recording import choose_sink

    if args.duration is not None and not args.duration > 0:
        raise UserError("--duration must be > 0 seconds")
    if args.port:
        from acquire.reader import check_distinct_ports

        check_distinct_ports(args.port)
    if args.fs is not None and not args.simulate:
        raise UserError("--fs only applies to --simulate")
    if args.fs is not None and not 1 <= args.fs <= 4000:
        raise UserError("--fs must be between 1 and 4000 Hz")
    if args.sim_speed != 1.0 and not args.simulate:
        raise UserError("--sim-speed only applies to --simulate")
    if not 0.1 <= args.sim_speed <= 50:
        raise UserError("--sim-speed must be between 0.1 and 50")
    calibration = _load_calibration(args.calibration)
    choice = choose_sink(args.save, args.spawn, args.connect, "gyromag-live.rrd")
    run_live(args.port, args.simulate, args.record, choice, args.duration, calibration, args.fs, args.seed, args.baud,
             sim_speed=args.sim_speed)
    return 0


# --- replay --------------------------------------------------------------------------------
def _register_replay(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a session log, .bin or vendor CSV through the live pipeline into rerun",
        description="Replay any importable input through exactly the live pipeline (decoder, online calibration, "
        "orientation, knee angle, rerun logging). --speed max is deterministic: the same input gives the same "
        "logged data. Without --save/--spawn/--connect: a viewer when there is a display, else LOG-stem.rrd.",
    )
    p.add_argument("input", metavar="LOG", help="session log, .bin frame dump or vendor CSV")
    p.add_argument("--speed", default="1", help="1 = real time, N = N x real time, max = as fast as possible (default 1)")
    _add_sink_options(p)
    p.add_argument("--calibration", metavar="FILE", help="start from this calibration file")
    p.set_defaults(func=cmd_replay)


def parse_speed(text: str) -> float | None:
    """--speed value -> factor (None = max)."""
    if str(text).lower() in ("max", "inf"):
        return None
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"--speed {text}: give a number > 0 or 'max'") from None
    if not v > 0 or math.isinf(v):
        raise UserError(f"--speed {text}: give a number > 0 or 'max'")
    return v


def run_replay(path: str, choice, speed: float | None, calibration=None, out=sys.stdout, settings=None,
               progress: bool = True, recording_id: str | None = None):
    """The replay behind ``gyromag replay``; returns the ReplaySummary."""
    import numpy as np

    from acquire.importers import detect_kind

    from .blueprint import build_blueprint
    from .boundary import signals_ignored
    from .pipeline import PipelineSettings, Step, data_time_s, replay
    from .progress import Progress
    from .recording import close_recording, open_recording
    from .rerun_sink import RerunSink, SinkSettings

    detect_kind(path)  # one-line UserError for a missing / unimportable file before any sink opens
    from acquire.importers import load

    settings = settings or PipelineSettings()
    loaded = load(path)
    loaded.print_notes(path)
    ids = sorted(int(s) for s in np.unique(loaded.samples["sensor_id"])) if loaded.samples.shape[0] else [1]
    t = data_time_s(loaded.samples)
    total = float(t.max() - t.min()) if t.shape[0] else 0.0
    processor, thigh = _make_processor(calibration, ids, sample_rates_hz(loaded.samples, loaded.meta.device_info))
    rec = open_recording(choice, build_blueprint(ids, knee=thigh is not None), recording_id=recording_id)
    flush = 10.0 if speed is None else (1.0 if choice.kind == "save" else 0.0)
    sink = RerunSink(rec, SinkSettings(flush_period_s=flush), thigh_id=thigh)
    prog = Progress(total, label="replay") if progress else None
    try:
        summary = replay(loaded, Step(processor, sink), speed, settings, prog)
    finally:  # Ctrl-C / SIGTERM too: the .rrd gets what was logged, and its footer
        with signals_ignored():
            sink.close()
            rrd_error = close_recording(rec, choice)
    if rrd_error:
        raise UserError(rrd_error)
    print(f"replay: {summary.samples} samples ({summary.kind}, sensors {', '.join(map(str, ids))}), "
          f"{summary.data_duration_s:.1f} s of data in {summary.wall_s:.2f} s ({summary.speed_factor:.1f}x real time)", file=out)
    for sid, tc in sorted(summary.converged.items()):
        print(f"replay: sensor {sid}: calibration converged" + (f" at {tc:.1f} s" if tc == tc else ""), file=out)
    print(f"replay: {choice.describe()}", file=out, flush=True)
    return summary


def cmd_replay(args: argparse.Namespace) -> int:
    from .recording import choose_sink

    speed = parse_speed(args.speed)
    stem = os.path.splitext(os.path.basename(args.input))[0] or "replay"
    choice = choose_sink(args.save, args.spawn, args.connect, f"{stem}.rrd")
    if choice.kind == "save" and os.path.abspath(choice.target) == os.path.abspath(args.input):
        raise UserError("the .rrd output would overwrite the input; choose another --save path")
    run_replay(args.input, choice, speed, _load_calibration(args.calibration))
    return 0


# --- demo ----------------------------------------------------------------------------------
def _register_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="the main job on the synthetic device: live view of a simulated walk, session log, samples CSV",
        description="Run the live pipeline on the synthetic device (a simulated walk, two sensors) for --duration "
        "seconds while recording a session log; show the rerun viewer if there is a display, else write an .rrd "
        "and say how to open it; then export the samples to CSV. Needs no hardware and no display.",
    )
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="seconds of live data (default 20)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output directory (default out/demo)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from acquire.commands import write_samples_csv
    from acquire.importers import load

    from .recording import SinkChoice, has_display

    if not args.duration > 0:
        raise UserError("--duration must be > 0 seconds")
    out_dir = args.out
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {out_dir}: {e.strerror or e}") from None
    log_path = os.path.join(out_dir, "session.log")
    rrd_path = os.path.join(out_dir, "demo.rrd")
    csv_path = os.path.join(out_dir, "samples.csv")
    for f in (log_path, csv_path):  # the demo's own outputs: a rerun replaces them
        if os.path.exists(f):
            os.remove(f)
    choice = SinkChoice("spawn", defaulted=True) if has_display() else SinkChoice("save", rrd_path, defaulted=True)
    run_live(None, "walk", log_path, choice, args.duration)
    rec = load(log_path)
    try:
        with open(csv_path, "w", newline="") as f:
            write_samples_csv(f, rec.samples)
    except OSError as e:
        raise UserError(f"cannot write {csv_path}: {e.strerror}") from None
    print("demo: done. Outputs:")
    print(f"  session log (raw bytes): {log_path}   replay: gyromag replay {log_path}")
    print(f"  samples CSV ({rec.samples.shape[0]} rows): {csv_path}")
    if choice.kind == "save":
        print(f"  rerun recording: {rrd_path}   open it with: rerun {rrd_path}")
    else:
        print("  rerun: shown in the spawned viewer")
    return 0
