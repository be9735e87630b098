"""SyntheticDevice: a pty that behaves like the IMU's USB serial port, streaming a scenario.

The port path is a symlink, ``<dir>/gyromag-sim-ttyIMU0 -> /dev/pts/N``, and stays the path to
open across a simulated disconnect: on disconnect the device closes master and slave, removes
the symlink, waits the disconnect duration, opens a new pty and repoints the symlink (like USB
re-enumeration). Readers see a read error, then the path vanishes, then it comes back.

Pacing: every ``tick_s`` (wall clock, monotonic; the thread sleeps in between) it writes all bytes
whose emission time has come, scenario time = speed x wall time since start(). Writes are
non-blocking: when nobody reads and the kernel buffer is full, at most ``backlog_bytes`` wait in
the device; older bytes are discarded and counted in ``counters.bytes_dropped`` (a real device's
FIFO overflows the same way). pyserial flushes a port's input when it opens it, so a late reader
starts with fresh data.
"""
from __future__ import annotations

import os
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, fields

import numpy as np

from .faults import FaultSpec
from .stream import Stream, build_stream


@dataclass
class DeviceSettings:
    """How the synthetic device streams."""

    speed: float = 1.0  #: scenario seconds per wall-clock second
    tick_s: float = 0.005  #: write period, wall s (5 ms chunks)
    backlog_bytes: int = 8192  #: bytes the device holds while the pty is full; older ones are dropped
    link_dir: str | None = None  #: directory of the stable symlink (None: a new temp dir)
    link_name: str = "gyromag-sim-ttyIMU0"  #: name of the symlink
    linger_s: float = 0.5  #: after the last byte, wait up to this long for a reader to drain the backlog, wall s


@dataclass
class DeviceCounters:
    """Inspect while running (plain ints, updated by the device thread)."""

    bytes_written: int = 0  #: bytes accepted by the pty
    bytes_dropped: int = 0  #: bytes discarded because nobody read (buffer full)
    writes: int = 0  #: successful write calls
    disconnects: int = 0  #: simulated unplug/replug cycles done
    stream_bytes: int = 0  #: total bytes of the stream (incl. faults)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class SyntheticDevice:
    """Streams a scenario (SimResult) or a prepared Stream on a pty, in a background thread.

    ``start()`` opens the pty and begins streaming; ``port_path`` is the path to open;
    ``done`` is set when every byte was written or dropped, or after ``stop()``; the pty stays open
    (readers can drain the kernel buffer) until ``stop()``.
    Usable as a context manager (stop on exit).
    """

    def __init__(self, source, faults: FaultSpec | None = None, settings: DeviceSettings | None = None,
                 *, speed: float | None = None):
        self.settings = settings or DeviceSettings()
        if speed is not None:  # shorthand for DeviceSettings(speed=...)
            self.settings = DeviceSettings(**{**self.settings.__dict__, "speed": float(speed)})
        if self.settings.speed <= 0:
            raise ValueError("speed must be > 0")
        self.stream: Stream = source if isinstance(source, Stream) else build_stream(source, faults)
        self.counters = DeviceCounters(stream_bytes=len(self.stream.data))
        self.done = threading.Event()
        self.connected = threading.Event()  #: set while the pty exists (cleared during a disconnect)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._own_dir = self.settings.link_dir is None
        self._dir = self.settings.link_dir or tempfile.mkdtemp(prefix="gyromag-sim-")
        self.port_path = os.path.join(self._dir, self.settings.link_name)
        self._master = self._slave = -1
        self.pts_path = ""  #: the current /dev/pts/N

    # -- pty handling ---------------------------------------------------------------------------
    def _open_pty(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.pts_path = os.ttyname(self._slave)
        tmp = self.port_path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self.pts_path, tmp)
        os.replace(tmp, self.port_path)  # atomic repoint
        self.connected.set()

    def _close_pty(self) -> None:
        self.connected.clear()
        if os.path.lexists(self.port_path):
            os.unlink(self.port_path)
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> "SyntheticDevice":
        """Open the pty (port_path exists when this returns) and start streaming. Once only (a
        second call raises RuntimeError, as threading.Thread's: it would stream everything twice)."""
        if self._thread is not None:
            raise RuntimeError("SyntheticDevice.start() called twice (a `with` block starts it)")
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="gyromag-sim-device", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop streaming and remove the pty and symlink (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._close_pty()
        if self._own_dir:
            try:
                os.rmdir(self._dir)
            except OSError:
                pass
        self.done.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until done; returns done.is_set()."""
        return self.done.wait(timeout)

    def __enter__(self) -> "SyntheticDevice":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the streaming thread -------------------------------------------------------------------
    def _write(self, chunk: bytes, backlog: bytearray) -> None:
        backlog += chunk
        if not backlog:
            return
        try:
            n = os.write(self._master, backlog)
            self.counters.writes += 1
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:  # EIO etc.: treat like a full buffer
            n = 0
        self.counters.bytes_written += n
        del backlog[:n]
        excess = len(backlog) - self.settings.backlog_bytes
        if excess > 0:
            del backlog[:excess]
            self.counters.bytes_dropped += excess

    def _run(self) -> None:
        st, cfg = self.stream, self.settings
        data = memoryview(st.data)
        ends, times = st.item_end, st.item_t_s
        pending = list(st.disconnects)
        t0 = time.monotonic()
        sent = 0  # bytes of the stream handed to _write
        backlog = bytearray()
        try:
            while not self._stop.is_set():
                tau = (time.monotonic() - t0) * cfg.speed  # scenario time now
                if pending and tau >= pending[0][0]:
                    at_s, dur_s, offset = pending.pop(0)
                    if offset > sent:
                        self._write(bytes(data[sent:offset]), backlog)
                    self.counters.bytes_dropped += len(backlog)  # bytes still in the device die with the link
                    backlog.clear()
                    self._close_pty()
                    self.counters.disconnects += 1
                    resume = t0 + (at_s + dur_s) / cfg.speed
                    if self._stop.wait(max(0.0, resume - time.monotonic())):
                        break
                    self._open_pty()
                    sent = max(sent, offset)
                    continue
                k = int(np.searchsorted(times, tau, side="right"))
                upto = int(ends[k - 1]) if k > 0 else 0
                if upto > sent:
                    self._write(bytes(data[sent:upto]), backlog)
                    sent = upto
                elif backlog:
                    self._write(b"", backlog)
                if sent >= len(data):
                    break
                self._stop.wait(cfg.tick_s)  # pacing comes from the clock, so sleep jitter never accumulates
            # everything handed over: let a reader drain the device backlog for up to linger_s
            t_end = time.monotonic() + cfg.linger_s
            while backlog and not self._stop.is_set() and time.monotonic() < t_end:
                self._stop.wait(cfg.tick_s)
                self._write(b"", backlog)
            self.counters.bytes_dropped += len(backlog)
            backlog.clear()
        finally:
            self.done.set()
