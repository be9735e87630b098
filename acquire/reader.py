"""Serial reader thread, in the shape of pyserial's ``serial.threaded``.

``ReaderThread`` owns one port and the read loop; a ``Protocol`` receives the raw chunks and never
knows where they came from. ``DecodingProtocol`` is gyromag's: raw bytes to the session log first,
then decoded samples into the rings. Replay feeds the same decoder from the log, so live and
replay share all the code after the bytes.

Unplugging: when the port vanishes or a read raises, the thread reports ``connection_lost(exc)``
and reopens the port until it is back or ``stop()`` is called: every 50 ms for the first 5 s (a
short unplug costs little more than itself), then backing off, doubling to 2 s (``next_backoff``).
"""
from __future__ import annotations

import errno
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable

import serial

from .errors import UserError
from .events import Event, port_event


TTY_READ_MAX_BYTES = 4095
"""The most one read of a tty returns on Linux (its line discipline's 4096-byte read buffer, one
slot kept free), for a pty and a USB serial adapter alike; the rest waits in the driver's buffer.
A read that returns this many (or ``ReaderSettings.max_chunk_bytes``, if smaller) is followed by
another after ``TTY_REFILL_S`` instead of the coalesce sleep (``ReaderSettings.coalesce_s``)."""
TTY_REFILL_S = 0.001
"""After a full tty read, the pause before the next (s): the kernel moves the waiting bytes into the
tty's read buffer from a worker thread, so right after a read ``in_waiting`` is often 0."""


class PortError(UserError):
    """A port could not be opened (missing, permission denied, not a serial port)."""


def describe_open_error(url: str, exc: BaseException) -> str:
    """One line saying why ``url`` could not be opened and what to do."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code is None and exc.args and isinstance(exc.args[0], int):
        code = exc.args[0]
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO) or "No such file" in text or "[Errno 2]" in text:
        return f"serial port {url} not found (is the sensor plugged in? list ports with `gyromag ports`)"
    if code in (errno.EACCES, errno.EPERM) or "Permission denied" in text or "[Errno 13]" in text:
        return f"permission denied opening {url} (add your user to the 'dialout' group, then log in again)"
    if code == errno.ENOTTY or "Inappropriate ioctl" in text:
        return f"{url} is not a serial port"
    if code in (errno.EBUSY, errno.EAGAIN) or "[Errno 16]" in text or "exclusively lock" in text:
        return f"serial port {url} is busy (another program has it open)"
    if isinstance(exc, (ValueError, OverflowError)):
        return f"cannot open {url}: {text}"
    return f"cannot open serial port {url}: {text}"


def open_port(url: str, baudrate: int = 921600, read_timeout_s: float = 0.05) -> serial.SerialBase:
    """Open any URL pyserial accepts (device path, pty path, loop://, socket://); PortError on failure.

    Exclusively: on POSIX pyserial takes an flock on the device (a pty too), so a second reader of
    the same port (another ``gyromag record``) is refused instead of getting half the bytes."""
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=read_timeout_s, exclusive=True)
    except (serial.SerialException, OSError, ValueError, OverflowError) as e:  # Overflow: a baud rate the kernel cannot take
        raise PortError(describe_open_error(url, e)) from None


def same_port(a: str, b: str) -> bool:
    """True if two --port arguments name one device: a symlink and its target are one port."""
    if "://" in a or "://" in b:
        return a == b
    return os.path.realpath(a) == os.path.realpath(b)


def check_distinct_ports(ports: list[str]) -> None:
    """One-line UserError if two of ``ports`` are the same device (each would get half the bytes)."""
    for i, a in enumerate(ports):
        for b in ports[i + 1:]:
            if same_port(a, b):
                same = "twice" if a == b else f"twice ({a} and {b} are the same device)"
                raise UserError(f"the same --port was given {same}")


class Protocol:
    """Receives what a ``ReaderThread`` reads. All methods run in the reader thread."""

    def connection_made(self, transport: "ReaderThread") -> None:
        """Called each time the port is (re)opened, before any data of that connection."""

    def data_received(self, data: bytes, host_time_s: float) -> None:
        """Called with each chunk read, stamped with the host monotonic time (s since session t0)."""

    def tick(self, host_time_s: float) -> None:
        """Called on every loop iteration, data or not (at least every read timeout): periodic work."""

    def connection_lost(self, exc: BaseException | None) -> None:
        """Called when the connection ends: ``exc`` is the error, or None on ``stop()``."""


@dataclass
class ReaderSettings:
    """How a ReaderThread reads its port (unit, default)."""

    baudrate: int = 921600
    """serial speed (baud); default 921600."""
    read_timeout_s: float = 0.05
    """longest a read waits for the first byte (s): bounds stop() latency and the tick rate; default 0.05."""
    reconnect: bool = True
    """reopen after a disconnect (True) or end the thread (False); default True."""
    backoff_initial_s: float = 0.05
    """delay between reopen attempts for the first ``fast_retry_for_s`` of an outage (s); default 0.05."""
    fast_retry_for_s: float = 5.0
    """how long the port is retried every ``backoff_initial_s`` before backing off (s); default 5."""
    backoff_max_s: float = 2.0
    """after the fast phase the delay doubles up to this (s); default 2."""
    wait_for_port: bool = False
    """if the port is missing at start, keep retrying instead of raising PortError; default False."""
    max_chunk_bytes: int = 1 << 16
    """largest single read (bytes); default 65536."""
    coalesce_s: float = 0.02
    """after a read that returned data, wait until the next multiple of this on the monotonic clock,
    so the next read gets a bigger chunk (s). Each decoder call has a fixed cost, so this bounds
    the reader to <= 50 chunks/s (benchmarks/bench_live_reader.py measures it). It is also the
    resolution of host_time_s. Multiples of one clock, not this long after each read, so that two
    ports' readers read at the same moments and one processing batch takes both. The OS buffers
    the waiting bytes (at most this long: 20 ms at 921600 baud = 1.8 kB). One read of a tty
    returns at most ``TTY_READ_MAX_BYTES``; when a coalesce time holds more (50 ms at 921600 baud
    is 4.6 kB), the reader reads again after ``TTY_REFILL_S`` instead of the coalesce sleep, so it
    never falls behind the port; default 0.02."""


def next_backoff(delay_s: float, down_s: float, settings: ReaderSettings) -> float:
    """The wait before the next reopen attempt, after waiting ``delay_s``, ``down_s`` into an outage:
    a failed open costs a stat, so retry fast while the outage may be a short unplug, then back off."""
    if down_s < settings.fast_retry_for_s:
        return settings.backoff_initial_s
    return min(max(delay_s, settings.backoff_initial_s) * 2, settings.backoff_max_s)


class ReaderThread(threading.Thread):
    """One port, one thread. ``start()`` opens the port in the caller's thread (PortError if it cannot)
    unless ``settings.wait_for_port``; then the thread reads until ``stop()``. As a context manager
    (as pyserial's ReaderThread), ``with ReaderThread(...) as r:`` starts it and stops it on exit.

    Counters (read from any thread): ``reconnects``, ``open_failures``, ``bytes_read``, ``chunks``,
    ``connected`` (bool).
    """

    def __init__(self, url: str, protocol: Protocol, settings: ReaderSettings | None = None,
                 t0_monotonic_s: float | None = None, port: serial.SerialBase | None = None) -> None:
        """url: anything ``serial.serial_for_url`` accepts. t0_monotonic_s: session start on the
        time.monotonic() clock; chunk times are relative to it. port: ``url`` already opened
        (``open_port``), as pyserial's ReaderThread takes an open serial instance; None: opened
        by ``open()`` / ``start()``."""
        super().__init__(name=f"gyromag-reader[{url}]", daemon=True)
        self.url = url
        self.protocol = protocol
        self.settings = st = settings or ReaderSettings()
        self.baudrate = int(st.baudrate)
        self.read_timeout_s = float(st.read_timeout_s)
        self.reconnect = st.reconnect
        self.backoff_initial_s = float(st.backoff_initial_s)
        self.backoff_max_s = float(st.backoff_max_s)
        self.t0_monotonic_s = time.monotonic() if t0_monotonic_s is None else float(t0_monotonic_s)
        self.wait_for_port = st.wait_for_port
        self.max_chunk_bytes = int(st.max_chunk_bytes)
        self.coalesce_s = float(st.coalesce_s)
        self.serial: serial.SerialBase | None = port
        self._stop_event = threading.Event()
        self.reconnects = 0
        self.open_failures = 0
        self.bytes_read = 0
        self.chunks = 0
        self.connections = 0
        self.connected = False
        self.last_error: str | None = None
        self.thread_cpu_s = 0.0  #: CPU time used by this thread (s), updated each loop iteration
        self.fatal_error: BaseException | None = None  #: set if the protocol raised and the thread ended

    def now_s(self) -> float:
        return time.monotonic() - self.t0_monotonic_s

    def open(self) -> None:
        """Open the port now, in the caller's thread (PortError if it cannot). Optional before start()."""
        if self.serial is None:
            self.serial = open_port(self.url, self.baudrate, self.read_timeout_s)

    def start(self) -> None:
        if not self.wait_for_port:
            self.open()
        super().start()

    def stop(self, timeout_s: float | None = 2.0) -> None:
        """Ask the thread to end (it closes the port) and wait for it."""
        self._stop_event.set()
        s = self.serial
        if s is not None and hasattr(s, "cancel_read"):
            try:
                s.cancel_read()
            except Exception:  # the port may be half-closed already
                pass
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout_s)

    def __enter__(self) -> "ReaderThread":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _close(self) -> None:
        s, self.serial = self.serial, None
        self.connected = False
        if s is not None:
            try:
                s.close()
            except Exception:  # closing a vanished port may raise; it is gone either way
                pass

    def _try_open(self) -> bool:
        try:
            self.open()
            return True
        except PortError as e:
            self.open_failures += 1
            self.last_error = str(e)
            return False

    def run(self) -> None:
        """The read loop. An exception raised by the protocol (e.g. the disk is full) ends the thread:
        it is kept in ``fatal_error`` and passed to ``connection_lost``."""
        try:
            self._loop()
        except Exception as e:  # a protocol failure: the owner decides (record stops with one line)
            self.fatal_error = e
            self._close()
            try:
                self.protocol.connection_lost(e)
            except Exception:  # the protocol is already broken; fatal_error says why
                pass
            return
        was_connected = self.connected
        self._close()
        if was_connected:
            self.protocol.connection_lost(None)

    def _loop(self) -> None:
        backoff = self.backoff_initial_s
        ever_connected = False
        down_since = time.monotonic()
        while not self._stop_event.is_set():
            if self.serial is None:
                if not self._try_open():
                    if ever_connected and not self.reconnect:
                        break
                    self._stop_event.wait(backoff)
                    backoff = next_backoff(backoff, time.monotonic() - down_since, self.settings)
                    self.protocol.tick(self.now_s())
                    continue
            if not self.connected:
                backoff = self.backoff_initial_s
                if ever_connected:
                    self.reconnects += 1
                ever_connected = True
                self.connected = True
                self.connections += 1
                self.protocol.connection_made(self)
            try:
                n = self.serial.in_waiting
                data = self.serial.read(min(max(1, n), self.max_chunk_bytes))
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                # TypeError/AttributeError: pyserial internals after the fd vanished under us
                self.last_error = str(e)
                self._close()
                down_since = time.monotonic()
                self.protocol.connection_lost(e)
                if not self.reconnect:
                    break
                continue
            t = self.now_s()
            if data:
                self.protocol.data_received(data, t)
                self.bytes_read += len(data)  # counted once the protocol has handled the chunk
                self.chunks += 1
            self.protocol.tick(t)
            self.thread_cpu_s = time.thread_time()
            if self.coalesce_s > 0 and data and not self._stop_event.is_set():
                # not a timed Event wait (twice the CPU); stop() waits <= coalesce_s more. A full
                # tty read means more is waiting: read it now, or the port falls behind and overflows
                # (after a pause for the kernel to refill the tty's buffer: at once, in_waiting is
                # often 0 and the read would take one byte)
                time.sleep(TTY_REFILL_S if len(data) >= min(TTY_READ_MAX_BYTES, self.max_chunk_bytes)
                           else self.coalesce_s - time.monotonic() % self.coalesce_s)


class DecodingProtocol(Protocol):
    """gyromag's protocol: each chunk goes to the session log first, then to the decoder and rings.

    Writing the raw chunk before decoding means neither a slow consumer (the rings overwrite, they
    never block) nor a decoder problem can make the log miss data. Status events (connected,
    disconnected, reconnected, device-info) go to the log and to ``on_event(Event)``
    (acquire.events).
    """

    def __init__(self, decoder, rings=None, log_writer=None, port_index: int = 0,
                 on_event: Callable[[Event], None] | None = None,
                 on_samples: Callable[[], None] | None = None) -> None:
        self.decoder = decoder
        self.rings = rings
        self.log_writer = log_writer
        self.port_index = port_index
        self.on_event = on_event
        self.on_samples = on_samples  #: called (no arguments) after new samples went into the rings
        self.transport: ReaderThread | None = None
        self._t = math.nan
        self._lost_at: float | None = None
        self.events: list[Event] = []
        self._last_info: dict = {}
        self.decode_errors = 0  #: chunks the decoder raised on (logged anyway; first one reported)
        decoder.on_info = self._info

    def _event(self, name: str, host_time_s: float, **fields) -> None:
        ev = port_event(name, self.port_index, host_time_s, **fields)
        self.events.append(ev)
        if self.log_writer is not None:
            self.log_writer.write_event(self.port_index, host_time_s, name, **fields)
        if self.on_event is not None:
            self.on_event(ev)

    def connection_made(self, transport: ReaderThread) -> None:
        self.transport = transport
        t = transport.now_s()
        if transport.connections <= 1:
            self._event("connected", t, port=transport.url)
        else:
            down = None if self._lost_at is None else round(t - self._lost_at, 6)
            self._event("reconnected", t, port=transport.url, reconnects=transport.reconnects,
                        open_failures=transport.open_failures, down_s=down)

    def data_received(self, data: bytes, host_time_s: float) -> None:
        if self.log_writer is not None:
            self.log_writer.write_chunk(self.port_index, host_time_s, data)
        self._t = host_time_s
        try:
            samples = self.decoder.feed(data, host_time_s)
        except Exception as e:  # a decoder bug must not stop the recording: the bytes are logged
            self.decode_errors += 1
            if self.decode_errors == 1:
                self._event("decoder-error", host_time_s, error=f"{type(e).__name__}: {e}")
            return
        if self.rings is not None and samples.shape[0]:
            self.rings.push(samples)
            if self.on_samples is not None:
                self.on_samples()

    def tick(self, host_time_s: float) -> None:
        if self.log_writer is not None:
            self.log_writer.maybe_flush()

    def connection_lost(self, exc: BaseException | None) -> None:
        t = self.transport.now_s() if self.transport is not None else math.nan
        if exc is None:
            self._event("closed", t, port=getattr(self.transport, "url", None))
        else:
            self._lost_at = t
            self._event("disconnected", t, port=getattr(self.transport, "url", None), error=str(exc))

    def _info(self, sensor_id: int, info) -> None:
        # The device repeats its info every 5 s; the log keeps the first and any change.
        if self._last_info.get(sensor_id) != info:
            self._last_info[sensor_id] = info
            self._event("device-info", self._t, sensor_id=int(sensor_id), **info.to_json())
