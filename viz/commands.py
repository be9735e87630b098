"""Subcommands owned by viz/: ``live``, ``replay`` and ``demo`` (registered by viz/cli.py)."""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass

from gyromag.acquire.errors import UserError, check_duration
from gyromag.acquire.summary import print_summary


def register(sub) -> None:
    """Called once by viz.cli.build_parser to add this package's subcommands."""
    _register_live(sub)
    _register_replay(sub)
    _register_demo(sub)


def _add_knee_options(p: argparse.ArgumentParser) -> None:
    from gyromag.fusion.commands import add_filter_option, add_knee_id_options

    add_knee_id_options(p)
    add_filter_option(p, offline=False)


def _check_knee_ids(args) -> None:
    """The thigh and shank options, before the input's sensors are known (fusion/legs.py)."""
    from gyromag.fusion.legs import check_knee_ids

    check_knee_ids(args.thigh, args.shank)


def _add_sink_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--save", metavar="OUT.rrd", help="write the rerun recording to this .rrd file, in a folder that exists (open it with .venv/bin/rerun OUT.rrd)")
    g.add_argument("--spawn", action="store_true", help="spawn a rerun viewer (needs a display)")
    g.add_argument("--connect", metavar="URL", help="send to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")


def _check_default_save(choice, command: str, overwrite: bool) -> None:
    """The .rrd saved without --save (no display) is an output too: an existing one is refused,
    named as what it is (the user gave no --save)."""
    if choice.kind == "save" and choice.defaulted and os.path.lexists(choice.target) and not overwrite:
        raise UserError(f"{choice.target} already exists ({command} saves its recording there without --save, as "
                        "there is no display): pass --overwrite to replace it, or give --save FILE")


# --- live ----------------------------------------------------------------------------------
def _register_live(sub) -> None:
    from gyromag.acquire.commands import baud_rate
    from gyromag.acquire.sim.names import SCENARIOS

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
                     help="run the synthetic device on a pty: " + ", ".join(SCENARIOS))
    p.add_argument("--record", metavar="SESSION.log", help="also record the raw bytes to this session log")
    _add_sink_options(p)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--calibration", metavar="FILE", help="start from this calibration file (gyromag calibrate output)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="--simulate only: sample rate per sensor, Hz, as in `simulate --rate` (default: the scenario's)")
    p.add_argument("--fs", type=float, dest="rate", help=argparse.SUPPRESS)  # the old name, kept for scripts
    p.add_argument("--seed", type=int, default=0, help="--simulate only: random seed (default 0)")
    p.add_argument("--sim-speed", type=float, default=1.0, metavar="X",
                   help="--simulate only: the device plays the scenario X times faster than real time (default 1)")
    p.add_argument("--baud", type=baud_rate, default=921600, help="baud rate (default 921600)")
    p.add_argument("--overwrite", action="store_true", help="replace --save / --record if they exist")
    _add_knee_options(p)
    p.set_defaults(func=cmd_live)


def _load_calibration(path: str | None):
    if not path:
        return None
    from gyromag.calib.storage import load_for_use

    if not os.path.exists(path):
        raise UserError(f"{path}: no such calibration file")
    return load_for_use(path, lambda line: print(f"gyromag: {line}", file=sys.stderr))


def _make_processor(calibration, sensor_ids, fs_hz=None, knee_held: bool = False, knee: bool = True,
                    thigh_id: int | None = None, shank_id: int | None = None, device_rate_x: float = 1.0,
                    filter_name: str | None = None):
    """The Processor for ``sensor_ids`` with their rates: thigh and shank as given, else the two
    lowest ids (the lower is the thigh; with ids still unknown, live, the Processor picks them as
    they appear); ``knee_held``: no knee until ``Processor.start_knee`` (a session that
    calibrates first); knee=False: no knee at all (thigh None); ``device_rate_x``: the device
    clocks' rate against the host's (the simulator's --sim-speed; ProcessorSettings.device_rate_x)."""
    from gyromag.fusion.legs import knee_ids
    from gyromag.fusion.processor import Processor, ProcessorSettings

    ids = sorted(int(s) for s in sensor_ids)
    thigh, shank = knee_ids(ids, thigh_id, shank_id) if knee else (None, None)
    from gyromag.fusion.backends import DEFAULT_ONLINE_FILTER

    return Processor(calibration=calibration, thigh_id=thigh, shank_id=shank, fs_hz=fs_hz, knee=knee,
                     settings=ProcessorSettings(device_rate_x=float(device_rate_x),
                                                filter=filter_name or DEFAULT_ONLINE_FILTER),
                     knee_start_device_s=math.inf if knee_held else -math.inf), thigh


def _replay_clocks(loaded, ids, thigh_id=None, shank_id=None, clocks=None):
    """Inputs without host times (or ``clocks``, the user's word): the two sensors' clocks put on
    one axis as process does (fusion.clocks.align_clocks), so the knee is not computed from
    misaligned clocks. Returns (whether a knee can be computed, the alignment Event or None); the
    samples are replaced by the aligned table."""
    from gyromag.fusion.clocks import align_clocks, alignment_event
    from gyromag.fusion.legs import knee_ids

    if len(ids) < 2:
        return True, None
    th, sh = knee_ids(ids, thigh_id, shank_id)
    aligned, a = align_clocks(loaded.samples, th, sh, word=clocks)
    if a is None:
        return True, None
    loaded.samples = aligned
    return a.found, alignment_event(a, th, sh)


def warm_up(calibration, sensor_ids, fs_hz=None) -> None:
    """Run one throwaway second of still samples through a fresh Processor before going live, so
    numba's first-call compilation does not land in the first live batches (a latency spike).
    (The knee's axis fits need no scipy.optimize, whose import at the first fit stalled the
    processing thread mid-session by 0.3-0.6 s: fusion/lm.py.)"""
    import numpy as np
    from gyromag.acquire.samples import empty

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


def _sink_settings(choice):
    from .rerun_sink import SinkSettings

    # A file is not watched while it is written: buffer ~1 s per chunk (much smaller .rrd files).
    return SinkSettings(flush_period_s=1.0 if choice.kind == "save" else 0.0)


@dataclass
class _LiveSource:
    """Where a live session's bytes come from: the synthetic device on a pty, or the user's ports."""

    ports: list
    sensor_ids: list  # known in advance (the simulator's; the named --thigh/--shank); the rest are found in the stream
    text: str  # one line for the user
    rate_hz: float | None = None  # the simulator's rate (ports: from the stream)
    speed_x: float = 1.0  # the simulator's --sim-speed: its clock runs this many times the host's (ports: 1)
    device: object = None  # acquire.sim.device.SyntheticDevice, started by start()
    phases: object = None  # viz.phases.PhaseFollower of a scripted session

    def start(self) -> None:
        if self.device is not None:
            self.device.start()
            self.ports = [self.device.port_path]

    def stop(self) -> None:
        if self.device is not None:
            self.device.stop()


def _simulated_source(simulate: str, duration_s, fs_hz, seed: int, sim_speed: float) -> _LiveSource:
    """The synthetic device on a pty playing ``simulate`` (a little longer than the session)."""
    from gyromag.acquire.sim import scenarios
    from gyromag.acquire.sim.device import DeviceSettings, SyntheticDevice

    from .phases import PhaseFollower

    sim_len = None if duration_s is None else (duration_s + 5.0) * sim_speed
    if sim_len is not None and fs_hz != 0:  # the 5 s of margin never pushes a session that fits (1 h at
        # 1 kHz: the soak) past the generator's limit; without it, the stream may end <1 s early
        cap_s = scenarios.MAX_SAMPLES_PER_SENSOR / (scenarios.DEFAULT_FS_HZ if fs_hz is None else float(fs_hz))
        if duration_s * sim_speed <= cap_s:
            sim_len = min(sim_len, cap_s)
    try:
        sim = scenarios.generate(simulate, seed=seed, fs_hz=fs_hz, duration_s=sim_len)
    except (KeyError, ValueError) as e:
        raise UserError(f"--simulate {simulate}: {e}") from None
    device = SyntheticDevice(sim, settings=DeviceSettings(speed=sim_speed))
    ids = list(sim.sensor_ids)
    text = (f"synthetic device '{sim.name}' ({sim.fs_hz:g} Hz, sensors {', '.join(map(str, ids))}) on pty "
            f"{device.port_path}")
    return _LiveSource([device.port_path], ids, text, float(sim.fs_hz), float(sim_speed), device,
                       PhaseFollower.of_sim(sim))


def _port_source(ports: list[str], baud: int, thigh_id, shank_id) -> _LiveSource:
    """The user's ports, each opened once now so that a missing one is one line before any file exists."""
    from gyromag.acquire.reader import open_port

    if len(ports) > 2:
        raise UserError("at most two --port options (one per receiver)")
    for url in ports:  # PortError is a UserError
        open_port(url, baud).close()
    return _LiveSource(list(ports), [s for s in (thigh_id, shank_id) if s is not None], "port(s) " + ", ".join(ports))


def _open_session_log(record, src: _LiveSource, t0: float, overwrite: bool):
    from gyromag.acquire.sessionlog import SessionLogWriter

    if not record:
        return None
    try:
        return SessionLogWriter(record, src.ports, t0_monotonic_s=t0, extra_header={"source": src.text,
                                                                                    "device_rate_x": src.speed_x},
                                overwrite=overwrite)
    except OSError as e:
        raise UserError(f"cannot create {record}: {e.strerror or e}") from None


def _open_sink(choice, src: _LiveSource, outs, writer):
    """The rerun recording (a saved .rrd under its temporary name from ``outs``); the session log is
    closed if it cannot be opened. Returns (recording, the .rrd being written or None)."""
    from .blueprint import build_blueprint
    from .recording import open_recording

    save_path = outs.add(choice.target) if choice.kind == "save" else None
    try:
        rec = open_recording(choice, build_blueprint(src.sensor_ids, knee=len(src.sensor_ids) >= 2), stream_file=True,
                             save_path=save_path)
    except BaseException:
        if writer is not None:
            writer.close()
        raise
    return rec, save_path


def _say_start(src: _LiveSource, record, choice, duration_s, out) -> None:
    """What the session reads and writes, before it runs (stdout, as the files it wrote at the end)."""
    print(f"reading {src.text}", file=out)
    if record:
        print(f"recording raw bytes to {record}", file=out)
    print(("saving the rerun recording to " + choice.target + (" (no display, so saving a file)" if choice.defaulted
                                                               else "")) if choice.kind == "save" else choice.describe(),
          file=out)
    print("running" + (f" for {duration_s:g} s" if duration_s else " until Ctrl-C"), file=out, flush=True)


def run_live(ports: list[str] | None, simulate: str | None, record: str | None, choice, duration_s: float | None,
             calibration=None, fs_hz: float | None = None, seed: int = 0, baud: int = 921600,
             out=None, settings=None, sim_speed: float = 1.0, on_batch=None, flush_period_s: float | None = None,
             overwrite: bool = False, thigh_id: int | None = None, shank_id: int | None = None, warnings=(),
             err=None, filter_name: str | None = None):
    """The live session behind ``gyromag live`` and ``gyromag demo``; returns the LiveSummary.
    ``warnings``: lines the closing summary adds (the demo's); ``err``: where the summary goes
    (default sys.stderr); ``filter_name``: the orientation backend (fusion/backends.py; default
    its DEFAULT_ONLINE_FILTER).
    Steps: the source (simulator or ports), the session (Processor, session log, sink, pipeline),
    the run, and its end (the closing summary on stderr, the files written on ``out``, default
    sys.stdout). A saved .rrd is written under a temporary name and renamed to ``choice.target``
    at the end (Ctrl-C included); if the session fails, it stays under that name and says so."""
    from .pipeline import PipelineSettings

    out = out or sys.stdout  # looked up now: a default bound at import would outlive a replaced stdout
    settings = settings or PipelineSettings.for_sink(choice.kind, baudrate=baud)
    if record and os.path.exists(record) and not overwrite:
        raise UserError(f"--record {record} already exists: pass --overwrite to replace it, or choose another --record")
    src = (_simulated_source(simulate, duration_s, fs_hz, seed, sim_speed) if simulate
           else _port_source(ports, baud, thigh_id, shank_id))
    try:
        summary, session = _run_session(src, record, choice, duration_s, calibration, settings, on_batch,
                                        flush_period_s, overwrite, thigh_id, shank_id, out, filter_name)
    finally:
        src.stop()
    _end_session(summary, session, choice, settings, (out, err or sys.stderr), thigh_id, shank_id, warnings)
    return summary


@dataclass
class _Session:
    step: object  # pipeline.Step
    sink_settings: object  # rerun_sink.SinkSettings
    rrd_error: str | None = None


def _run_session(src: _LiveSource, record, choice, duration_s, calibration, settings, on_batch, flush_period_s,
                 overwrite: bool, thigh_id, shank_id, out, filter_name=None):
    """Warm-up, the Processor, the session log, the sink and the pipeline; run them until
    ``duration_s`` or Ctrl-C, then close the files. Returns (LiveSummary, _Session)."""
    from gyromag.acquire.outputs import OutputSet
    from gyromag.acquire.status import StatusLine

    from .pipeline import LivePipeline, Step
    from .rerun_sink import RerunSink

    warm_up(calibration, src.sensor_ids or [1, 2], src.rate_hz)
    t0 = time.monotonic()  # session start: host_time 0
    processor, thigh = _make_processor(calibration, src.sensor_ids, fs_hz=src.rate_hz, knee_held=src.phases is not None,
                                       device_rate_x=src.speed_x,
                                       thigh_id=thigh_id, shank_id=shank_id, filter_name=filter_name)
    src.start()
    writer = _open_session_log(record, src, t0, overwrite)
    outs = OutputSet()
    rec, save_path = _open_sink(choice, src, outs, writer)
    ss = _sink_settings(choice)
    if flush_period_s is not None:
        ss.flush_period_s = float(flush_period_s)
    if src.phases is not None:
        src.phases.log_writer = writer
    step = Step(processor, RerunSink(rec, ss, thigh_id=thigh, clock_s=lambda: time.monotonic() - t0), src.phases)
    pipe = LivePipeline(src.ports, step, writer, settings, t0_monotonic_s=t0, on_batch=on_batch,
                        on_sensors=_sensor_views(rec, step, src.sensor_ids, thigh_id, shank_id))
    status = StatusLine(pipe.decoders, pipe.readers, stream=sys.stderr, t0_monotonic_s=t0,
                        extra=src.phases.status if src.phases is not None else None)
    _say_start(src, record, choice, duration_s, out)
    session = _Session(step, ss)
    try:
        summary = pipe.run(duration_s, status)
    except BaseException:
        if save_path:
            print(f"the unfinished recording is kept as {save_path}", file=out, flush=True)
        raise
    finally:  # also when a port cannot be opened or the Processor fails
        session.rrd_error = _close_live_outputs(rec, choice, writer, out, save_path)
    if session.rrd_error is None:
        outs.commit()  # the .rrd appears under its name only now
    return summary, session


def _end_session(summary, session: _Session, choice, settings, streams, thigh_id, shank_id, warnings=()) -> None:
    """A failed session is its one line; otherwise the closing summary (``streams``: (stdout,
    stderr)), and the files written on stdout."""
    out, err = streams
    if summary.fatal:
        raise UserError(summary.fatal)
    if session.rrd_error:
        raise UserError(session.rrd_error)
    note = f"bytes wait up to {1e3 * settings.reader_coalesce_s:.0f} ms in the OS buffer before the read"
    if choice.kind == "save" and session.sink_settings.flush_period_s > 0:
        note += f"; the file sink hands rows to rerun every {session.sink_settings.flush_period_s:g} s"
    seen = set(session.step.processor.sensors)
    never = [f"--{n} {v}: sensor {v} never appeared in the stream (sensors seen: "
             f"{', '.join(map(str, sorted(seen))) or 'none'}), so there is no knee"
             for n, v in (("thigh", thigh_id), ("shank", shank_id)) if v is not None and v not in seen]
    print_summary(closing_summary(session.step, thigh_id, shank_id, session=_live_session_lines(summary, note),
                                  warnings=never + list(warnings)), err)
    _print_live_outputs(summary, choice, out)
    if summary.interrupted:
        raise KeyboardInterrupt  # the one rule: an interrupted command exits 130 (viz/boundary.py)


def _sensor_views(rec, step, sensor_ids, thigh_id, shank_id):
    """The pipeline's on_sensors: when sensor ids appear in the stream that the layout does not
    have, a new blueprint with their views (and the knee's, once there are two) is sent, the sink
    learns the thigh, and an event names them."""
    from gyromag.acquire.events import Event
    from gyromag.fusion.legs import knee_ids

    from .blueprint import build_blueprint

    shown = set(sensor_ids)

    def on_sensors(ids):
        new = [i for i in ids if i not in shown]
        if not new:
            return
        shown.update(new)
        every = sorted(shown)
        th, sh = knee_ids(every, thigh_id, shank_id)
        knee = th is not None and sh is not None and th in shown and sh in shown
        rec.send_blueprint(build_blueprint(every, knee=knee), make_active=True, make_default=True)
        if knee and step.sink.thigh_id is None:
            step.sink.thigh_id = th
        names = ", ".join(map(str, new))
        step.sink.log_event(Event("sensors-found", f"sensor(s) {names} found in the stream: their views added"
                                  + (f"; knee from thigh {th} and shank {sh}" if knee else ""), sensor_id=new[0]))

    return on_sensors


def _close_live_outputs(rec, choice, writer, out, save_path=None) -> str | None:
    """The .rrd (or viewer) and the session log, closed with Ctrl-C ignored; the .rrd's problem, if
    any. ``save_path``: the file being written (a temporary name until the caller commits it)."""
    from .boundary import signals_ignored
    from .recording import close_recording, finalize_rrd

    with signals_ignored():
        rrd_error = close_recording(rec, choice, save_path)
        if writer is not None and not writer.closed:
            writer.close()
        if choice.kind == "save" and rrd_error is None:
            finalize_rrd(save_path or choice.target, out, choice.target)  # written without the footer, so memory stayed flat
    return rrd_error


def _live_session_lines(s, latency_note: str = "") -> list[str]:
    """The closing summary's lines about the stream as a whole."""
    lines = [f"live: {s.samples} samples in {s.duration_s:.1f} s, {s.batches} batches; frames lost {s.frames_lost}, "
             f"CRC errors {s.crc_errors}, ring overruns {s.ring_overruns}, reconnects {s.reconnects}"]
    if s.latency_p99_ms == s.latency_p99_ms:
        lines.append(f"live: latency chunk read -> sink: p50 {s.latency_p50_ms:.1f} ms, p99 {s.latency_p99_ms:.1f} ms, "
                     f"max {s.latency_max_ms:.1f} ms" + (f" ({latency_note})" if latency_note else ""))
    if s.points_latency_p99_ms == s.points_latency_p99_ms:
        lines.append(f"live: point clouds and pose: p99 {s.points_latency_p99_ms:.1f} ms from the read")
    return lines


def _print_live_outputs(s, choice, out) -> None:
    """What the session wrote (stdout: the command's output)."""
    from .recording import tool_command

    if s.record_path:
        print(f"wrote {s.record_path} (replay it with: {tool_command('gyromag')} replay {s.record_path})", file=out)
    print(saved_line(choice), file=out, flush=True)


def saved_line(choice) -> str:
    """The line that ends live and replay on stdout: where the recording went."""
    from .recording import tool_command

    if choice.kind == "save":
        return f"wrote {choice.target} (open it with: {tool_command('rerun')} {choice.target})"
    return choice.describe()


def cmd_live(args: argparse.Namespace) -> int:
    from gyromag.acquire.outputs import check_outputs

    from .recording import choose_sink

    check_duration(args.duration)
    if args.port:
        from gyromag.acquire.reader import check_distinct_ports

        check_distinct_ports(args.port)
    if args.rate is not None and not args.simulate:
        raise UserError("--rate only applies to --simulate")
    if args.rate is not None and not 1 <= args.rate <= 4000:
        raise UserError("--rate must be between 1 and 4000 Hz")
    if args.sim_speed != 1.0 and not args.simulate:
        raise UserError("--sim-speed only applies to --simulate")
    if not 0.1 <= args.sim_speed <= 50:
        raise UserError("--sim-speed must be between 0.1 and 50")
    choice = choose_sink(args.save, args.spawn, args.connect, "gyromag-live.rrd")
    _check_default_save(choice, "live", args.overwrite)
    check_outputs({"--save": choice.target if choice.kind == "save" else None, "--record": args.record},
                  [("--calibration", args.calibration)] + [("--port", p) for p in args.port or []], args.overwrite)
    calibration = _load_calibration(args.calibration)
    _check_knee_ids(args)
    run_live(args.port, args.simulate, args.record, choice, args.duration, calibration, args.rate, args.seed, args.baud,
             sim_speed=args.sim_speed, overwrite=args.overwrite, thigh_id=args.thigh, shank_id=args.shank,
             filter_name=args.filter)
    return 0


# --- replay --------------------------------------------------------------------------------
def _register_replay(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a session log, .bin, vendor CSV or samples CSV through the live pipeline into rerun",
        description="Replay any importable input through exactly the live pipeline (decoder, online calibration, "
        "orientation, knee angle, rerun logging). --speed max is deterministic: the same input gives the same "
        "logged data. Without --save/--spawn/--connect: a viewer when there is a display, else LOG-stem.rrd.",
    )
    p.add_argument("input", metavar="LOG", nargs="+",
                   help="session log, .bin frame dump, vendor CSV or gyromag samples CSV; several: one recording (vendor CSVs become sensors 1, 2, ...)")
    p.add_argument("--speed", default="1", help="1 = real time, N = N x real time, max = as fast as possible (default 1)")
    _add_sink_options(p)
    p.add_argument("--calibration", metavar="FILE", help="start from this calibration file")
    p.add_argument("--overwrite", action="store_true", help="replace the --save file if it exists")
    _add_knee_options(p)
    from gyromag.acquire.clock_word import add_clock_options

    add_clock_options(p)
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


def run_replay(path, choice, speed: float | None, calibration=None, out=None, settings=None,
               progress: bool = True, recording_id: str | None = None, thigh_id: int | None = None,
               shank_id: int | None = None, clocks=None, filter_name: str | None = None):
    """The replay behind ``gyromag replay``; returns the ReplaySummary (its lines go to ``out``,
    default the current sys.stdout); ``clocks``: fusion.clocks.ClockWord (the user's word on the
    clocks; None: nothing said). Session logs stream (acquire/source.py: one pass to learn
    the sensors, the span and the events, then the replay itself), memory bounded by the chunk
    (and by acquire.source.REREAD_BYTES of the first pass's samples, kept for the second)."""
    out = out or sys.stdout

    from gyromag.acquire.outputs import OutputSet
    from gyromag.acquire.progress import Progress
    from gyromag.acquire.source import notes_line

    from .blueprint import build_blueprint
    from .boundary import signals_ignored
    from .phases import knee_held
    from .pipeline import PipelineSettings, Step, replay
    from .recording import close_recording, open_recording
    from .rerun_sink import RerunSink, SinkSettings

    settings = settings or PipelineSettings()
    source, scan, prepare, knee, clock_event, ids = _replay_input(path, thigh_id, shank_id, clocks)
    notes = [n for n in [notes_line(source.notes() if callable(source.notes) else source.notes, path)] if n]
    processor, thigh = _make_processor(calibration, ids, scan.rates_hz(source.meta.device_info),
                                       knee_held=knee_held(source.meta.events), knee=knee,
                                       thigh_id=thigh_id, shank_id=shank_id, filter_name=filter_name,
                                       device_rate_x=float((source.meta.header or {}).get("device_rate_x", 1.0)))
    with OutputSet() as outs:  # a saved .rrd appears under its name only when complete
        save_path = outs.add(choice.target) if choice.kind == "save" else None
        rec = open_recording(choice, build_blueprint(ids, knee=thigh is not None), recording_id=recording_id,
                             save_path=save_path)
        # rows handed to rerun every this many s of data: at max speed into a file, 60 s, so an hour
        # is 60 chunks an entity (the .rrd footer rerun holds until the end indexes each chunk:
        # 10 s made the peak grow by ~20 MB an hour; 60 s is flat, the buffer a minute of rows)
        flush = (60.0 if choice.kind == "save" else 10.0) if speed is None else (1.0 if choice.kind == "save" else 0.0)
        sink = RerunSink(rec, SinkSettings(flush_period_s=flush), thigh_id=thigh)
        if clock_event is not None:
            sink.log_event(clock_event)
        prog = Progress(scan.duration_s, label="replay") if progress else None
        step = Step(processor, sink)
        try:
            summary = replay(source, step, speed, settings, prog, prepare=prepare, scan=scan)
        finally:  # Ctrl-C / SIGTERM too: the recording is closed (and, interrupted, no file is left)
            with signals_ignored():
                sink.close()
                rrd_error = close_recording(rec, choice, save_path)
        if rrd_error:
            raise UserError(rrd_error)
    session = [f"replay: {summary.samples} samples ({summary.kind}, sensors {', '.join(map(str, ids))}), "
               f"{summary.data_duration_s:.1f} s of data in {summary.wall_s:.2f} s ({summary.speed_factor:.1f}x real time)"]
    events = [clock_event] if clock_event is not None else []  # said once the replay has succeeded
    print_summary(closing_summary(step, thigh_id, shank_id, notes, session, events))
    print(saved_line(choice), file=out, flush=True)
    return summary


def _replay_input(path, thigh_id, shank_id, clocks=None):
    """The input, checked (fusion/legs.py) and its clocks put on one axis where it has no host
    times or the user gave ``clocks`` (fusion.clocks.ClockWord).
    Returns (source, scan, prepare or None, whether a knee can be computed, the clock Event or
    None, the sensor ids)."""
    from gyromag.acquire.source import open_input
    from gyromag.fusion.scan import scan as scan_input

    src = open_input(path)  # one-line UserError for a missing / unimportable file before any sink opens
    if len(src.paths) == 1:  # the chunks are replayed as they are read
        scan, prepare, knee, clock_event = _streamed_clocks(src, thigh_id, shank_id, clocks)
        return src, scan, prepare, knee, clock_event, scan.ids or [1]
    source, knee, clock_event, ids = _whole_table_with_clocks(path, thigh_id, shank_id, clocks)
    return source, scan_input([source.samples]), None, knee, clock_event, ids


def closing_summary(step, thigh_id, shank_id, notes=(), session=(), events=(), warnings=()):
    """The closing summary (acquire/summary.py) of a live or replayed session: what ``step``
    (pipeline.Step) saw from its Processor."""
    from gyromag.fusion.legs import knee_ids
    from gyromag.fusion.report import build_summary, knee_reason

    cals = step.processor.calibrations()
    evs = list(events) + step.events
    th, sh = knee_ids(cals, thigh_id, shank_id)
    knee = None
    if th is not None and sh is not None and th in cals and sh in cals:
        knee = step.knee_span.summary(knee_reason(evs) if not step.knee_span.valued else "", th, sh)
    out = build_summary(cals, evs, knee, notes)
    out.session = list(session)
    out.warnings += list(warnings)
    return out


def _streamed_clocks(src, thigh_id, shank_id, clocks=None):
    """One input, read twice: a scan (fusion/scan.py) and, where the thigh or the shank has no
    host times (or the user gave ``clocks``), their clocks put on one axis as process does
    (fusion.clocks.clock_stand_ins), the stand-ins given to every chunk by ``prepare``.
    Returns (scan, prepare or None, whether a knee can be computed, the alignment Event or None)."""
    from gyromag.fusion.clocks import alignment_event, clock_stand_ins
    from gyromag.fusion.motion_align import MotionAlignmentSettings
    from gyromag.fusion.offline import may_lack_host_times
    from gyromag.fusion.scan import scan

    rs = scan(src.samples(), grid_hz=MotionAlignmentSettings().grid_hz, keep_alignment=may_lack_host_times(src))
    th, sh = rs.check_knee(thigh_id, shank_id)  # the one check (fusion/legs.py)
    if clocks is not None:
        clocks.check_ids(rs.ids)
    if len(rs.ids) < 2:
        return rs, None, True, None
    prepare, a = clock_stand_ins(rs, th, sh, word=clocks)
    if a is None:
        return rs, None, True, None
    if prepare is not None:  # the timeline's span on the stand-ins (the thigh's clock since its first sample)
        rs.t_first_s, rs.t_last_s = 0.0, rs.t_last_s - rs.t_first_s
    return rs, prepare, a.found, alignment_event(a, th, sh)


def _whole_table_with_clocks(path, thigh_id, shank_id, clocks=None):
    """Several inputs (their batches interleave by time, so they are read into one table): the
    whole table, its clocks aligned from the motion (``_replay_clocks``). Returns (the
    Recording, knee, clock event, ids). The one replay path that holds the recording."""
    import numpy as np
    from gyromag.acquire.importers import load

    from gyromag.fusion.scan import scan

    loaded = load(path)
    scan([loaded.samples], keep_alignment=False).check_knee(thigh_id, shank_id)  # the one check (fusion/legs.py)
    ids = sorted(int(s) for s in np.unique(loaded.samples["sensor_id"])) if loaded.samples.shape[0] else [1]
    if clocks is not None:
        clocks.check_ids(ids)
    knee, clock_event = _replay_clocks(loaded, ids, thigh_id, shank_id, clocks)
    return loaded, knee, clock_event, ids


def cmd_replay(args: argparse.Namespace) -> int:
    from gyromag.acquire.outputs import check_outputs

    from .recording import choose_sink

    speed = parse_speed(args.speed)
    stem = os.path.splitext(os.path.basename(args.input[0]))[0] or "replay"
    choice = choose_sink(args.save, args.spawn, args.connect, f"{stem}.rrd")
    _check_default_save(choice, "replay", args.overwrite)
    check_outputs({"--save": choice.target if choice.kind == "save" else None},
                  [("LOG", p) for p in args.input] + [("--calibration", args.calibration)], args.overwrite)
    _check_knee_ids(args)
    from gyromag.acquire.clock_word import clock_word_of

    run_replay(args.input, choice, speed, _load_calibration(args.calibration), thigh_id=args.thigh, shank_id=args.shank,
               clocks=clock_word_of(args), filter_name=args.filter)
    return 0


# --- demo ----------------------------------------------------------------------------------
DEMO_SCENARIO = "session"  # acquire/sim/session.py: the seed's session, planes then walking

def _register_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="the main job on the synthetic device: calibration in the sensors' planes, then a walk; live view, session log, samples CSV",
        description="Run the live pipeline on the synthetic device for --duration seconds (scenario 'session': "
        "both sensors are first turned in their XY, YZ and ZX planes, about 21 s, so the online calibration "
        "converges; then strapped on, standing, walking, and the knee angle appears from about 30 s on) while recording a session "
        "log; show the rerun viewer if there is a display, else write an .rrd and say how to open it; then "
        "export the samples to CSV. Needs no hardware and no display.",
    )
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds of live data (default 60)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output directory (default out/demo)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from gyromag.acquire.outputs import OutputFolder

    check_duration(args.duration)
    with OutputFolder(args.out) as folder:  # the output folder (acquire/outputs.py): made, removed again on failure
        folder.make()
        return _demo(args)


def _demo(args: argparse.Namespace) -> int:
    from gyromag.acquire.commands import write_samples_csv
    from gyromag.acquire.outputs import atomic_open
    from gyromag.acquire.source import open_input

    from .recording import SinkChoice, has_display

    out_dir = args.out
    log_path = os.path.join(out_dir, "session.log")
    rrd_path = os.path.join(out_dir, "demo.rrd")
    csv_path = os.path.join(out_dir, "samples.csv")
    for f in (log_path, csv_path):  # the demo's own outputs: a rerun replaces them
        if os.path.exists(f):
            os.remove(f)
    choice = SinkChoice("spawn", defaulted=True) if has_display() else SinkChoice("save", rrd_path, defaulted=True)
    short = [] if args.duration >= demo_knee_from_s() else [
        f"--duration {args.duration:g}: the demo's knee angle starts at about {demo_knee_from_s():.0f} s (the walk "
        "begins after the calibration in the planes), so this session has none"]
    run_live(None, DEMO_SCENARIO, log_path, choice, args.duration, warnings=short)
    src = open_input(log_path)
    try:
        with atomic_open(csv_path, "w", newline="") as f:
            rows = write_samples_csv(f, src.samples())  # a chunk at a time
    except OSError as e:
        raise UserError(f"cannot write {csv_path}: {e.strerror}") from None
    print(f"wrote {csv_path} ({rows} samples)")  # run_live said the session log and the .rrd
    return 0


def demo_knee_from_s() -> float:
    """When the demo's knee angle starts (s of the session): the walk's first step, then the
    causal knee's axis_min_motion_s of gait before the first axis fit."""
    from gyromag.acquire.sim.session import SessionSettings
    from gyromag.fusion.knee_schedule import CausalKneeSettings

    st = SessionSettings()
    return st.walk_start_s + st.walk.standing_s + CausalKneeSettings().axis_min_motion_s
