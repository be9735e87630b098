"""gyromag's own sample CSV (``gyromag export``, ``process``'s samples.csv): columns
``samples.CSV_COLUMNS``, written and read through acquire/csvfile.py, so every float reads back
bit-exact and an empty host_time_s is NaN (no host times). It is also an INPUT of every command
(acquire/importers.py detects it by its header line)."""
from __future__ import annotations

import numpy as np

from .samples import CSV_COLUMNS, empty

_INT_COLUMNS = ("sensor_id", "seq")
_VECTORS = (("acc_g", ("ax_g", "ay_g", "az_g")), ("gyro_dps", ("gx_dps", "gy_dps", "gz_dps")),
            ("mag_uT", ("mx_uT", "my_uT", "mz_uT")))


def is_samples_csv(head: bytes) -> bool:
    """True if the first line of ``head`` is exactly the samples CSV header."""
    first = head.split(b"\n", 1)[0].rstrip(b"\r").lstrip(b"\xef\xbb\xbf")
    return first == ",".join(CSV_COLUMNS).encode("ascii")


def sample_columns(samples: np.ndarray) -> list[np.ndarray]:
    """A sample table's CSV_COLUMNS, in order (for csvfile.CsvWriter)."""
    cols = [samples["sensor_id"], samples["seq"], samples["device_time_s"], samples["host_time_s"]]
    return cols + [samples[field][:, a] for field, _ in _VECTORS for a in range(3)]


def write_samples_csv(f, samples, block_rows: int = 200_000) -> int:
    """Write a sample table (or an iterable of them: acquire.source chunks) with exactly
    CSV_COLUMNS to ``f`` (text or binary file); returns the number of rows written."""
    from .csvfile import CsvWriter

    w = CsvWriter(f, CSV_COLUMNS)
    n = 0
    for s in ([samples] if isinstance(samples, np.ndarray) else samples):
        w.write(sample_columns(s), block_rows)
        n += len(s)
    w.close()
    return n


def read_samples_csv(path: str) -> np.ndarray:
    """The sample table of a samples CSV; device_time_us is rebuilt as round(device_time_s * 1e6)."""
    parts = list(iter_samples_csv(path))
    return np.concatenate(parts) if parts else empty(0)


def iter_samples_csv(path: str, block_bytes: int | None = None):
    """``read_samples_csv``'s table a block of rows at a time (memory: one block)."""
    from .csvfile import READ_BLOCK_BYTES, iter_csv

    for c in iter_csv(path, CSV_COLUMNS, _INT_COLUMNS, block_bytes or READ_BLOCK_BYTES):
        yield _table(c, path)


def _table(c: dict, path: str) -> np.ndarray:
    from .errors import UserError

    s = empty(len(c["seq"]))
    if len(s) and not ((c["sensor_id"] >= 0) & (c["sensor_id"] <= 255)).all():
        raise UserError(f"{path}: sensor_id must be 0..255")
    s["sensor_id"] = c["sensor_id"]
    s["seq"] = c["seq"]
    s["device_time_s"] = c["device_time_s"]
    s["device_time_us"] = np.rint(np.nan_to_num(c["device_time_s"]) * 1e6).astype(np.int64)
    s["host_time_s"] = c["host_time_s"]
    for field, names in _VECTORS:
        s[field] = np.stack([c[n] for n in names], axis=1) if len(s) else np.zeros((0, 3))
    return s
