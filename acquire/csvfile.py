"""CSV files of numeric columns, written and read with ``pyarrow.csv`` (installed with rerun-sdk).

Text: a header line of column names, then one line per row, comma-separated, no quoting, "\\n"
line ends. An integer column holds decimal integers. A float column holds, per value, the shortest
decimal that reads back to the same float64 (Arrow's formatter: ``0.1``, ``100``, ``-0``,
``1e+16``, ``inf``), so every float round-trips bit-exact; NaN is an empty cell, and an empty
cell reads back as NaN. (Files written before this module, with Python's ``repr`` such as
``100.0`` and ``nan``, read the same.)

benchmarks/bench_csv.py measures it (1e6 sample rows, 167 MB, a shared 2-core machine, 2026-12-16):
write 2.5 s, read 0.9 s, bit-exact; the hand-written ``repr`` formatter and Python reader it
replaced took 5.2 s and 14.6 s.
"""
from __future__ import annotations

import numpy as np

from .errors import UserError

BLOCK_ROWS = 200_000  # rows converted to Arrow and written at a time (bounds the extra memory)


def _arrow_column(x):
    import pyarrow as pa

    if isinstance(x, (pa.Array, pa.ChunkedArray)):
        return x  # already Arrow (e.g. text cells)
    x = np.asarray(x)
    if x.dtype.kind in "iu":
        return pa.array(x.astype(np.int64, copy=False))
    return pa.array(np.asarray(x, dtype=np.float64), from_pandas=True)  # from_pandas: NaN -> null (empty)


def write_csv(f, names: list[str], columns: list, block_rows: int = BLOCK_ROWS, delimiter: str = ",") -> None:
    """Write equal-length numpy (or Arrow) columns under ``names`` to ``f`` (a binary file, or a
    text file with a ``buffer``, such as sys.stdout or ``open(path, "w")``)."""
    w = CsvWriter(f, names, delimiter)
    w.write(columns, block_rows)
    w.close()


class CsvWriter:
    """``write_csv`` a piece at a time: the header when created, then the rows of each ``write``
    (the bytes are those of one ``write_csv`` of all the rows); ``close`` flushes (the file itself
    stays open, the caller's)."""

    def __init__(self, f, names: list[str], delimiter: str = ",") -> None:
        import pyarrow.csv as pc

        self.names = list(names)
        header = (delimiter.join(names) + "\n").encode("ascii")
        raw = getattr(f, "buffer", None)
        if raw is None:
            f.write(header)
            raw = f
        else:
            f.write(header.decode("ascii"))
            f.flush()
        self._raw = raw
        self._opts = pc.WriteOptions(include_header=False, quoting_style="none", delimiter=delimiter)
        self._writer = None

    def write(self, columns: list, block_rows: int = BLOCK_ROWS) -> None:
        import pyarrow as pa
        import pyarrow.csv as pc

        n = len(columns[0]) if columns else 0
        for b in range(0, n, block_rows):
            table = pa.table([_arrow_column(c[b:b + block_rows]) for c in columns], names=self.names)
            if self._writer is None:
                self._writer = pc.CSVWriter(self._raw, table.schema, write_options=self._opts)
            self._writer.write_table(table)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._raw.flush()


def read_header(path: str) -> list[str]:
    """The column names of a CSV's first line ([] for an empty file)."""
    with open(path, "rb") as f:
        line = f.readline()
    return line.decode("utf-8", errors="replace").lstrip("\ufeff").rstrip("\r\n").split(",") if line else []


def read_csv(path: str, names: list[str], int_names: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Columns of a CSV whose header is exactly ``names``: int64 for ``int_names``, float64 (empty
    cells NaN) for the rest. A different header, a cell that is not a number, or an empty integer
    cell is a UserError naming the file."""
    parts = list(iter_csv(path, names, int_names))
    if not parts:
        return {c: np.zeros(0, np.int64 if c in int_names else np.float64) for c in names}
    return {c: np.concatenate([p[c] for p in parts]) for c in names}


READ_BLOCK_BYTES = 1 << 22  # bytes of CSV text parsed at a time by ``iter_csv``


def iter_csv(path: str, names: list[str], int_names: tuple[str, ...] = (), block_bytes: int = READ_BLOCK_BYTES):
    """``read_csv``'s columns a block of rows at a time (pyarrow's streaming reader): memory is
    one block, whatever the file's length. The same rules and one-line errors as ``read_csv``
    (an error in a later block comes when that block is read)."""
    import pyarrow as pa
    import pyarrow.csv as pc

    if read_header(path) != list(names):
        raise UserError(f"{path}: expected the columns {','.join(names)}")
    types = {c: (pa.int64() if c in int_names else pa.float64()) for c in names}
    try:
        reader = pc.open_csv(path, read_options=pc.ReadOptions(skip_rows=1, column_names=list(names),
                                                               block_size=block_bytes),
                             parse_options=pc.ParseOptions(newlines_in_values=False),
                             convert_options=pc.ConvertOptions(column_types=types, null_values=["", "nan", "NaN"],
                                                               strings_can_be_null=False))
        for batch in reader:
            yield _columns(batch, names, int_names, path)
    except (pa.ArrowInvalid, OSError) as e:
        raise UserError(f"{path}: not a CSV of numbers: {str(e).splitlines()[0]}") from None


def _columns(batch, names, int_names, path) -> dict[str, np.ndarray]:
    out = {}
    for c in names:
        col = batch.column(c)
        if c in int_names and col.null_count:
            raise UserError(f"{path}: column {c} has empty cells")
        out[c] = col.to_numpy() if c in int_names else col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
    return out
