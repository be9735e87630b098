"""Every input file becomes the same sample table: session log, raw .bin frame dump, vendor CSV,
or gyromag's own samples CSV (``export``'s output, ``process``'s samples.csv).

Detection is by content first (session-log magic, the samples CSV's header line, vendor CSV
header, frame sync) and then by the file extension. ``load`` is what export, replay and process call.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

import numpy as np

from .decoder import decode_bytes
from .errors import UserError, read_input
from .samples import SAMPLE_DTYPE
from .samples_csv import is_samples_csv, read_samples_csv
from .sessionlog import MAGIC, is_session_log, read_session_log
from .vendor_csv import looks_like_vendor_csv, read_vendor_csv

KINDS = ("session-log", "bin", "vendor-csv", "samples-csv")


@dataclass
class RecordingMeta:
    """What an import knows besides the samples; a field a kind of input has not stays at its default."""

    file: str = ""
    ports: list = field(default_factory=list)  # the port names (session log) or the file
    device_info: dict = field(default_factory=dict)  # sensor id (int) -> wire.DeviceInfo.to_json()
    sensor_counters: dict = field(default_factory=dict)  # sensor id (int) -> decoder counters
    notes: list = field(default_factory=list)  # what the import recovered from, one str each
    # session logs
    port_counters: list = field(default_factory=list)  # per port: decoder counters
    events: list = field(default_factory=list)  # the reader's events (acquire.events.Event, at host times)
    start_time_utc: str | None = None
    header: dict = field(default_factory=dict)
    complete: bool = False  # the log ends with its end record (closed cleanly)
    end: dict | None = None
    # vendor CSVs
    metadata: dict = field(default_factory=dict)  # the metadata lines before the header
    start_time_local: str | None = None
    fs_hz: float | None = None
    column_map: dict | None = None


@dataclass
class Recording:
    """An imported input.

    samples: SAMPLE_DTYPE table in arrival order (ports merged by host receive time).
    kind: "session-log", "bin", "vendor-csv" or "samples-csv".
    counters: decoder counters summed over ports (dict), or CSV row counts.
    meta: RecordingMeta.
    chunks: session logs only: the (port, host_time_s, bytes) chunks as received, for replay.
    """

    samples: np.ndarray
    kind: str
    counters: dict
    meta: RecordingMeta = field(default_factory=RecordingMeta)
    chunks: list[tuple[int, float, bytes]] | None = None

    @property
    def notes(self) -> list[str]:
        return list(self.meta.notes)

    def print_notes(self, path) -> None:
        """What the import recovered from (a cut-off tail, CRC failures), as one line on stderr;
        export, process and replay all say it. ``path``: the input, or the list of them."""
        if isinstance(path, (list, tuple)):
            path = " + ".join(map(str, path))
        if self.notes:
            sys.stderr.write(f"gyromag: note: {path}: {'; '.join(self.notes)}\n")


def detect_kind(path: str) -> str:
    """"session-log", "bin", "vendor-csv" or "samples-csv" from the content, then the extension; UserError if neither."""
    head = read_input(path, 1 << 16)
    if not head:
        raise UserError(f"{path} is empty: nothing to import")
    if is_session_log(head[: len(MAGIC)]):
        return "session-log"
    if is_samples_csv(head):
        return "samples-csv"
    if looks_like_vendor_csv(head):
        return "vendor-csv"
    if head[:2] == b"\xaa\x55":
        return "bin"
    ext = os.path.splitext(path)[1].lower()
    if ext in (".bin", ".raw", ".dat"):
        return "bin"
    if ext == ".csv":
        return "vendor-csv"
    if ext == ".log":
        raise UserError(f"{path} is not a gyromag session log (wrong magic bytes); record one with `gyromag record`")
    if b"\xaa\x55" in head:  # a frame dump that starts mid-frame
        return "bin"
    raise UserError(f"{path}: not a session log, frame dump (.bin) or vendor CSV; cannot import it")


def _counters_dict(c) -> dict:
    return c.as_dict()


def _stream_notes(sensor_counters: dict) -> list[str]:
    """One note per sensor whose frames had gaps, duplicates or came out of order (the decoder's
    counters, which live shows in its status line)."""
    out = []
    for sid in sorted(sensor_counters):
        c = sensor_counters[sid]
        parts = [f"{c[k]} {label}" for k, label in (("gaps", "frame(s) lost"), ("duplicates", "duplicate(s) dropped"),
                                                   ("out_of_order", "out of order")) if c.get(k)]
        if c.get("seq_conflicts") or c.get("out_of_order", 0) > 0.05 * max(1, c.get("samples", 0)):
            parts.append("its frames' seq and device times interleave as two devices' would: two devices report "
                         f"sensor id {sid}? (give each its own id; its samples mix both)")
        if parts:
            out.append(f"sensor {sid}: " + ", ".join(parts))
    return out


def _sum_counters(dicts: list[dict]) -> dict:
    out: dict = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def load_session_log(path: str) -> Recording:
    """Decode each port's bytes of a session log with the receive time of each chunk."""
    sess = read_session_log(path)
    ports = sess.ports
    n_ports = max([len(ports)] + [p + 1 for p, _, _ in sess.chunks])
    tables, port_counters, sensor_counters, info = [], [], {}, {}
    for p in range(n_ports):
        chunks = [(t, b) for q, t, b in sess.chunks if q == p]
        data = b"".join(b for _, b in chunks)
        ends = np.cumsum([len(b) for _, b in chunks], dtype=np.int64) if chunks else np.zeros(0, np.int64)
        times = np.array([t for t, _ in chunks], dtype=np.float64)
        if chunks:
            s, dec = decode_bytes(data, ends, times)
        else:
            s, dec = decode_bytes(b"")
        tables.append(s)
        port_counters.append(_counters_dict(dec.counters))
        for sid, sc in dec.sensor_counters.items():
            sensor_counters.setdefault(sid, []).append(sc.as_dict())
        for sid, inf in dec.info.items():
            info[sid] = inf.to_json()
    samples = np.concatenate(tables) if tables else np.zeros(0, SAMPLE_DTYPE)
    if len(tables) > 1:
        # host times are non-decreasing within a port, so a stable sort keeps each port's order
        samples = samples[np.argsort(samples["host_time_s"], kind="stable")]
    notes = [sess.note] if sess.note else []
    notes += _stream_notes({int(sid): _sum_counters(v) for sid, v in sensor_counters.items()})
    meta = RecordingMeta(
        file=path, ports=ports, start_time_utc=sess.header.get("start_time_utc"), header=sess.header,
        device_info={int(k): v for k, v in info.items()}, port_counters=port_counters,
        sensor_counters={int(sid): _sum_counters(v) for sid, v in sensor_counters.items()},
        events=sess.events, complete=sess.complete, end=sess.end, notes=notes)
    return Recording(samples, "session-log", _sum_counters(port_counters), meta, sess.chunks)


def load_bin(path: str) -> Recording:
    """Decode a raw frame dump (no host times: host_time_s is NaN)."""
    data = open(path, "rb").read()
    samples, dec = decode_bytes(data)
    counters = _counters_dict(dec.counters)
    if samples.shape[0] == 0 and counters["ok"] == 0:
        raise UserError(f"{path}: no valid frames found; it is not a gyromag frame dump")
    notes = []
    if counters["crc_fail"] or counters["bytes_skipped"]:
        notes.append(f"{counters['crc_fail']} CRC failure(s), {counters['bytes_skipped']} byte(s) skipped")
    notes += _stream_notes({int(sid): sc.as_dict() for sid, sc in dec.sensor_counters.items()})
    meta = RecordingMeta(file=path, ports=[path],
                         device_info={int(sid): inf.to_json() for sid, inf in dec.info.items()},
                         sensor_counters={int(sid): sc.as_dict() for sid, sc in dec.sensor_counters.items()},
                         notes=notes)
    return Recording(samples, "bin", counters, meta, None)


def load_samples_csv(path: str) -> Recording:
    """gyromag's own samples CSV: the table as written (host times where it has them)."""
    samples = read_samples_csv(path)
    if samples.shape[0] == 0:
        raise UserError(f"{path}: the samples CSV has a header but no data rows")
    return Recording(samples, "samples-csv", {"rows": int(samples.shape[0])}, RecordingMeta(file=path, ports=[path]), None)


def load(path, column_map: dict | str | None = None) -> Recording:
    """Import any supported input file, or several (a list: ``load_many``); UserError (one line)
    if one is not importable."""
    if isinstance(path, (list, tuple)):
        return load_many(path, column_map) if len(path) != 1 else load(path[0], column_map)
    path = os.fspath(path)
    kind = detect_kind(path)
    if kind == "session-log":
        return load_session_log(path)
    if kind == "bin":
        return load_bin(path)
    if kind == "samples-csv":
        return load_samples_csv(path)
    samples, counters, meta = read_vendor_csv(path, column_map)
    if samples.shape[0] == 0:
        raise UserError(f"{path}: the vendor CSV has a header but no data rows")
    return Recording(samples, "vendor-csv", counters, RecordingMeta(**meta), None)


def load_many(paths, column_map: dict | str | None = None) -> Recording:
    """Several inputs as one recording, e.g. one vendor CSV per sensor. Vendor CSVs carry no
    sensor id, so with several of them the i-th vendor CSV in ``paths`` becomes sensor i
    (1, 2, ...); session logs and .bin dumps keep their ids. Two inputs with one sensor id are a
    UserError (never merged). The samples are each input's, one input after the other (every
    consumer works per sensor); no host times are invented."""
    recs = [load(os.fspath(p), column_map) for p in paths]
    n_csv = 0
    owner: dict[int, str] = {}
    for p, r in zip(paths, recs):
        if r.kind == "vendor-csv":
            n_csv += 1
            r.samples["sensor_id"] = n_csv
        for sid in np.unique(r.samples["sensor_id"]).tolist():
            if sid in owner:
                raise UserError(f"sensor {sid} is in both {owner[sid]} and {os.fspath(p)}; two inputs must hold "
                                f"different sensors (give a vendor CSV's column map its own sensor_id)")
            owner[sid] = os.fspath(p)
    meta = RecordingMeta(file=" + ".join(os.fspath(p) for p in paths))
    for p, r in zip(paths, recs):
        m = r.meta
        meta.ports += list(m.ports) or [os.fspath(p)]
        meta.device_info.update(m.device_info)
        meta.sensor_counters.update(m.sensor_counters)
        meta.notes += [f"{os.fspath(p)}: {n}" for n in m.notes]
        meta.port_counters += list(m.port_counters)
        meta.events += list(m.events)
    if n_csv > 1:
        meta.notes.append("vendor CSVs as sensors " + ", ".join(
            f"{i + 1} ({os.path.basename(os.fspath(p))})"
            for i, p in enumerate(p for p, r in zip(paths, recs) if r.kind == "vendor-csv")))
    kinds = sorted({r.kind for r in recs})
    return Recording(np.concatenate([r.samples for r in recs]), kinds[0] if len(kinds) == 1 else "+".join(kinds),
                     _sum_counters([r.counters for r in recs]), meta, None)
