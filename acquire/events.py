"""One event type for everything a session reports: the reader's port events, the Processor's
calibration, latency, disturbance and knee events, and the input's integrity report.

Clocks. ``time_s`` is on the host-time timeline: the host receive time of the sample or chunk
that caused the event, or, for inputs without host times, its stand-in (that sensor's device time
since its first sample, ``fusion.clock.host_timeline_s``). That is the viewer's default
``host_time`` timeline. ``device_time_s`` is the same instant on ``sensor_id``'s own device clock,
where one is known (NaN otherwise). Event texts that quote a time say which clock it is on.

The session log stores port events as ``{"event": kind, "port_index": ..., "host_time_s": ...,
**fields}`` (docs/session-log.md); ``from_log`` turns such a record back into an Event, with the
same text the live session showed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

INFO, WARN, ERROR = "INFO", "WARN", "ERROR"
"""Levels, as rerun's TextLog names them."""


@dataclass(frozen=True)
class Event:
    """Something that happened, for the log, the viewer's event pane and stderr."""

    kind: str
    """what happened, a short stable name ("connected", "calibration-converged", ...)."""
    text: str
    """one line for a person, without a trailing newline."""
    level: str = INFO
    """INFO, WARN or ERROR."""
    sensor_id: int | None = None
    """the sensor it concerns (None: a port or the whole input)."""
    time_s: float = math.nan
    """when, on the host-time timeline (s; NaN: not known, the latest time seen is used)."""
    device_time_s: float = math.nan
    """when, on ``sensor_id``'s device clock (s; NaN: not known)."""
    port_index: int | None = None
    """the port it concerns (the reader's events)."""
    fields: dict = field(default_factory=dict, compare=False)
    """the event's details as recorded in the session log (reader events)."""

    def __str__(self) -> str:
        return self.text


def _port_name(port_index: int | None, port: str | None, ports: list[str]) -> str:
    if port:
        return str(port)
    if port_index is not None and 0 <= port_index < len(ports):
        return ports[port_index]
    return "?"


def port_event(kind: str, port_index: int | None, host_time_s: float, ports: list[str] | None = None,
               **fields) -> Event:
    """The Event for one of the reader's status records (connected, disconnected, reconnected,
    closed, device-info, decoder-error); ``ports`` names the ports by index when ``fields`` has no
    ``port``."""
    p = _port_name(port_index, fields.get("port"), ports or [])
    sid = fields.get("sensor_id")
    level = INFO
    if kind == "device-info":
        text = f"sensor {sid}: device info {fields.get('sample_rate_hz')} Hz, firmware {fields.get('firmware')}"
    elif kind == "disconnected":
        text, level = f"port {p}: disconnected ({fields.get('error')})", WARN
    elif kind == "reconnected":
        text = f"port {p}: reconnected (down {fields.get('down_s')} s)"
    elif kind == "phase":
        text = f"phase: {fields.get('text', fields.get('phase'))}"
    elif kind == "decoder-error":
        text, level = f"port {p}: decoder error ({fields.get('error')}); the bytes are in the log", ERROR
    else:
        text = f"port {p}: {kind}"
    t = math.nan if host_time_s is None else float(host_time_s)
    t_dev = float(fields.get("device_time_s", math.nan))
    return Event(kind, text, level, None if sid is None else int(sid), t, t_dev, port_index, dict(fields))


def from_log(record: dict, ports: list[str] | None = None) -> Event:
    """A session log's event record (``{"event": kind, "port_index", "host_time_s", ...}``)."""
    rest = {k: v for k, v in record.items() if k not in ("event", "port_index", "host_time_s")}
    return port_event(str(record.get("event", "event")), record.get("port_index"),
                      record.get("host_time_s"), ports, **rest)
