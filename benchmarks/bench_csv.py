"""samples.csv writer and reader: N rows (default 1e6) of a two-sensor table with the wire's
quantised values and jittered host times, written with ``acquire.commands.write_samples_csv`` and
read back with ``read_samples_csv``; prints seconds and MB/s for each and checks that every float64
reads back bit-exact (NaN host times as empty cells). Also times ``pyarrow.csv.write_csv`` alone on
the same columns, the library the writer is measured against.

    .venv/bin/python benchmarks/bench_csv.py [--rows 1000000] [--repeat 3]
"""
from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from gyromag.acquire.commands import read_samples_csv, write_samples_csv  # noqa: E402
from gyromag.acquire.samples import CSV_COLUMNS, empty  # noqa: E402


def make_table(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    s = empty(n)
    s["sensor_id"] = 1 + (np.arange(n) % 2)
    s["seq"] = np.arange(n) // 2
    s["device_time_us"] = (np.arange(n) // 2) * 10_000 + rng.integers(0, 3, n)
    s["device_time_s"] = s["device_time_us"] / 1e6
    s["host_time_s"] = s["device_time_s"] + 0.003 + rng.exponential(0.002, n)
    s["host_time_s"][::97] = np.nan
    s["acc_g"] = rng.integers(-32768, 32768, (n, 3)) / 2048
    s["gyro_dps"] = rng.integers(-32768, 32768, (n, 3)) / 16.4
    s["mag_uT"] = rng.integers(-32768, 32768, (n, 3)) * 0.15
    return s


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def _pyarrow_alone(s: np.ndarray) -> None:
    import pyarrow as pa
    import pyarrow.csv as pc

    cols = [s["sensor_id"].astype(np.int64), s["seq"], s["device_time_s"], s["host_time_s"]]
    cols += [s[f][:, a] for f in ("acc_g", "gyro_dps", "mag_uT") for a in range(3)]
    t = pa.table([pa.array(c, from_pandas=True) for c in cols], names=CSV_COLUMNS)
    pc.write_csv(t, io.BytesIO(), pc.WriteOptions(include_header=False, quoting_style="none"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    s = make_table(a.rows)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "samples.csv")

        def write():
            with open(p, "w", newline="") as f:
                write_samples_csv(f, s)

        tw = _best(write, a.repeat)
        mb = os.path.getsize(p) / 1e6
        back = None

        def read():
            nonlocal back
            back = read_samples_csv(p)

        tr = _best(read, a.repeat)
        exact = all(np.array_equal(back[f], s[f], equal_nan=f == "host_time_s")
                    for f in ("sensor_id", "seq", "device_time_s", "device_time_us", "host_time_s", "acc_g", "gyro_dps", "mag_uT"))
        tp = _best(lambda: _pyarrow_alone(s), a.repeat)
    print(f"{a.rows} rows, {mb:.1f} MB (best of {a.repeat})")
    print(f"write_samples_csv: {tw:.3f} s ({mb / tw:.0f} MB/s)")
    print(f"read_samples_csv:  {tr:.3f} s ({mb / tr:.0f} MB/s)")
    print(f"pyarrow.csv.write_csv alone (to memory): {tp:.3f} s")
    print(f"round trip bit-exact: {exact}")
    return 0 if exact else 1


if __name__ == "__main__":
    sys.exit(main())
