"""Import of the vendor PC software's CSV export (spec: docs/vendor-csv.md, shared).

The format is known only from files seen in public tools, and column names differ between
software versions, so everything version-specific is in a column map (``DEFAULT_COLUMN_MAP``),
overridable by a dict or a JSON/TOML file:

- ``seq``, ``acc_x`` .. ``mag_z``: header names of the columns (``mag_*`` may be null: no
  magnetometer in this export, filled with NaN);
- ``acc_sign`` (default -1: the vendor reads -1 g on the axis pointing up, gyromag +1 g),
  ``gyro_sign``, ``mag_sign`` (default +1);
- ``sensor_id`` (default 1), ``fs_hz`` (default null: taken from the サンプリング周波数 line),
  ``encoding`` (default cp932), ``zero_is_missing`` (default false: a 0 cell is a value; true
  treats it like an empty cell, as one public converter does).

Empty cells mean "no new value": the previous row's value is carried forward (NaN before the
first value). Time of a row = start + seq / fs; ``device_time_s`` is seq / fs (the start time, local
and to the minute, goes to ``meta["start_time_local"]``).
"""
from __future__ import annotations

import csv
import io
import json
import os

import numpy as np

from .errors import UserError
from .samples import SAMPLE_DTYPE

HEADER_START = "シーケンス番号"
START_KEY = "計測開始時刻"
FS_KEY = "サンプリング周波数"

DEFAULT_COLUMN_MAP: dict = {
    "seq": "シーケンス番号",
    "acc_x": "加速度X", "acc_y": "加速度Y", "acc_z": "加速度Z",
    "gyro_x": "角速度X", "gyro_y": "角速度Y", "gyro_z": "角速度Z",
    "mag_x": "地磁気X", "mag_y": "地磁気Y", "mag_z": "地磁気Z",
    "acc_sign": -1.0,
    "gyro_sign": 1.0,
    "mag_sign": 1.0,
    "sensor_id": 1,
    "fs_hz": None,
    "encoding": "cp932",
    "zero_is_missing": False,
}
_VALUE_KEYS = [f"{k}_{a}" for k in ("acc", "gyro", "mag") for a in "xyz"]


def load_column_map(spec: dict | str | os.PathLike | None) -> dict:
    """The default column map updated with ``spec`` (a dict, or a path to a .json / .toml file)."""
    cm = dict(DEFAULT_COLUMN_MAP)
    if spec is None:
        return cm
    if not isinstance(spec, dict):
        path = os.fspath(spec)
        try:
            raw = open(path, "rb").read()
        except OSError as e:
            raise UserError(f"cannot read column map {path}: {e.strerror}") from None
        try:
            if path.lower().endswith(".toml"):
                import tomllib

                spec = tomllib.loads(raw.decode("utf-8"))
            else:
                spec = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise UserError(f"column map {path} is not valid {'TOML' if path.endswith('.toml') else 'JSON'}: {e}") from None
        if not isinstance(spec, dict):
            raise UserError(f"column map {path} must be an object of key: column name")
    unknown = sorted(set(spec) - set(DEFAULT_COLUMN_MAP))
    if unknown:
        raise UserError(f"unknown column map key(s) {', '.join(unknown)}; known: {', '.join(DEFAULT_COLUMN_MAP)}")
    cm.update(spec)
    problem = _column_map_problem(cm)
    if problem:
        where = f"column map {os.fspath(spec)}" if not isinstance(spec, dict) else "column map"
        raise UserError(f"{where}: {problem}")
    return cm


_NAME_KEYS = ["seq"] + _VALUE_KEYS


def _column_map_problem(cm: dict) -> str | None:
    """What is wrong with a column map's values (None if nothing): one short phrase."""
    def number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    sid = cm["sensor_id"]
    if not (isinstance(sid, int) and not isinstance(sid, bool) and 0 <= sid <= 255):
        return f"sensor_id must be an integer 0..255 (got {sid!r})"
    for k in ("acc_sign", "gyro_sign", "mag_sign"):
        if not (number(cm[k]) and cm[k] in (-1, 1)):
            return f"{k} must be 1 or -1 (got {cm[k]!r})"
    fs = cm["fs_hz"]
    if fs is not None and not (number(fs) and 0 < fs < float("inf")):
        return f"fs_hz must be a number > 0 or null (got {fs!r})"
    if not isinstance(cm["encoding"], str):
        return f"encoding must be a text codec name (got {cm['encoding']!r})"
    if not isinstance(cm["zero_is_missing"], bool):
        return f"zero_is_missing must be true or false (got {cm['zero_is_missing']!r})"
    for k in _NAME_KEYS:
        if not (isinstance(cm[k], str) or cm[k] is None and k.startswith("mag_")):
            return f"{k} must be a column name (got {cm[k]!r})"
    return None


def looks_like_vendor_csv(head: bytes, encoding: str = "cp932") -> bool:
    """True if the first bytes of a file contain the vendor header line (content detection)."""
    try:
        text = head.decode(encoding, errors="ignore")
    except LookupError:
        return False
    return any(line.lstrip("\ufeff \t").startswith(HEADER_START) for line in text.splitlines())


def _num(cell: str) -> float:
    cell = cell.strip()
    if not cell:
        return np.nan
    return float(cell)


def read_vendor_csv(path: str | os.PathLike, column_map: dict | str | None = None):
    """Parse a vendor CSV into (samples: SAMPLE_DTYPE, counters: dict, meta: dict)."""
    cm = load_column_map(column_map)
    path = os.fspath(path)
    rows = _rows(path, cm)
    meta: dict = {"file": path, "metadata": {}}
    hdr_i = _header_line(rows, cm, meta, path)
    index = _column_index([c.strip() for c in rows[hdr_i]], cm, path)
    fs_hz = _sample_rate(cm, meta, path)
    body = [r for r in rows[hdr_i + 1:] if any(c.strip() for c in r)]
    n = len(body)
    cols, bad_rows = _columns(body, index)
    keep = ~np.isnan(cols["seq"])
    skipped = int(n - keep.sum())
    vals, filled = _values(cols, index, keep, cm)
    out = _samples(cols["seq"][keep].astype(np.int64), vals, cm, fs_hz)
    counters = {"rows": n, "rows_skipped": skipped, "rows_unparsable": bad_rows, "cells_forward_filled": filled,
                "samples": int(out.shape[0])}
    notes = []
    if skipped:
        notes.append(f"{skipped} row(s) without a sequence number skipped")
    if bad_rows:
        notes.append(f"{bad_rows} row(s) with a non-numeric cell skipped")
    meta["notes"] = notes
    meta["column_map"] = cm
    return out, counters, meta


def _rows(path: str, cm: dict) -> list[list[str]]:
    """The file's CSV rows, decoded with the column map's encoding."""
    try:
        raw = open(path, "rb").read()
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror}") from None
    try:
        text = raw.decode(cm["encoding"])
    except UnicodeDecodeError as e:
        raise UserError(f"{path}: not {cm['encoding']} text at byte {e.start} (set \"encoding\" in the column map)") from None
    except LookupError:
        raise UserError(f"unknown encoding {cm['encoding']!r} in the column map") from None
    return list(csv.reader(io.StringIO(text.lstrip("\ufeff"))))


def _header_line(rows, cm, meta, path) -> int:
    """Index of the header line; the metadata lines before it go into meta["metadata"]."""
    for i, row in enumerate(rows):
        if row and row[0].strip() == cm["seq"]:
            return i
        if row and row[0].strip():
            meta["metadata"][row[0].strip()] = [c.strip() for c in row[1:]]
    raise UserError(f"{path}: no header line starting with {cm['seq']!r} found (is this a vendor CSV export?)")


def _column_index(header, cm, path) -> dict:
    """Column number of each mapped quantity (the magnetometer may be absent)."""
    index = {}
    for key in ["seq", *_VALUE_KEYS]:
        name = cm[key]
        if name is None and key.startswith("mag_"):
            continue
        if name not in header:
            found = ", ".join(h for h in header if h)
            raise UserError(f"{path}: expected column {name!r} ({key}) not found; columns found: {found}")
        index[key] = header.index(name)
    return index


def _sample_rate(cm, meta, path) -> float:
    """fs from the column map, else the metadata line; also records the start time in meta."""
    fs_hz = cm["fs_hz"]
    if fs_hz is None:
        v = meta["metadata"].get(FS_KEY)
        try:
            fs_hz = float(v[0])
        except (TypeError, IndexError, ValueError):
            raise UserError(f"{path}: no '{FS_KEY},<Hz>' metadata line; give \"fs_hz\" in the column map") from None
    fs_hz = float(fs_hz)
    if not fs_hz > 0:
        raise UserError(f"{path}: sampling frequency must be > 0 (got {fs_hz})")
    start = meta["metadata"].get(START_KEY)
    meta["start_time_local"] = " ".join(start) if start else None
    meta["fs_hz"] = fs_hz
    return fs_hz


def _columns(body, index):
    """Numeric columns (NaN where a cell is missing; a row with a non-numeric cell is all NaN)."""
    n = len(body)
    cols = {k: np.full(n, np.nan) for k in index}
    bad_rows = 0
    for j, r in enumerate(body):
        try:
            for k, ci in index.items():
                cols[k][j] = _num(r[ci]) if ci < len(r) else np.nan
        except ValueError:
            bad_rows += 1
            for k in index:
                cols[k][j] = np.nan
    return cols, bad_rows


def _values(cols, index, keep, cm):
    """The kept rows' sensor values, missing cells forward-filled; returns (values, cells filled)."""
    filled = 0
    vals = {}
    for k in _VALUE_KEYS:
        if k not in index:
            vals[k] = np.full(int(keep.sum()), np.nan)
            continue
        a = cols[k][keep]
        if cm["zero_is_missing"]:
            a[a == 0.0] = np.nan
        missing = np.isnan(a)
        filled += int(missing.sum())
        # forward fill: index of the last non-missing value at or before each row
        idx = np.where(~missing, np.arange(a.shape[0]), -1)
        np.maximum.accumulate(idx, out=idx)
        vals[k] = np.where(idx >= 0, a[np.maximum(idx, 0)], np.nan)
    return vals, filled


def _samples(seq, vals, cm, fs_hz):
    """The sample table: times from seq and fs, axes signed as the column map says."""
    out = np.zeros(seq.shape[0], SAMPLE_DTYPE)
    out["sensor_id"] = int(cm["sensor_id"])
    out["seq"] = seq
    out["device_time_us"] = np.rint(seq * (1e6 / fs_hz)).astype(np.int64)
    out["device_time_s"] = seq / fs_hz
    out["host_time_s"] = np.nan
    for name, sign_key in (("acc", "acc_sign"), ("gyro", "gyro_sign"), ("mag", "mag_sign")):
        field = {"acc": "acc_g", "gyro": "gyro_dps", "mag": "mag_uT"}[name]
        out[field] = np.stack([vals[f"{name}_{a}"] for a in "xyz"], axis=1) * float(cm[sign_key])
    return out
