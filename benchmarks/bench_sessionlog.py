"""Session-log reader speed: a 1-hour, 2-sensor, 1 kHz recording (223 MB of frames in 20 ms
chunks, as ``gyromag record`` writes it) read clean, with one corrupt length field, and with a
1 MiB zero-filled stretch (what a crash can leave): prints MB/s for each.

    .venv/bin/python benchmarks/bench_sessionlog.py [--seconds 3600]
"""
from __future__ import annotations

import argparse
import os
import struct
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

from bench_decode import make_stream  # noqa: E402
from gyromag.acquire.sessionlog import (  # noqa: E402
    DATA,
    END,
    HEADER,
    MAGIC,
    encode_record,
    parse_session_log,
)


def build_log(seconds: float, chunk_bytes: int = 1240) -> tuple[bytes, list[int]]:
    """The log bytes and the start offset of every data record (2 x 1 kHz x 31 B x 20 ms = 1240 B)."""
    stream, _ = make_stream(seconds)
    parts, starts, pos = [MAGIC, encode_record(HEADER, 0, 0.0, b'{"format_version": 1, "ports": ["p"]}')], [], 0
    pos = len(parts[0]) + len(parts[1])
    for k, i in enumerate(range(0, len(stream), chunk_bytes)):
        rec = encode_record(DATA, 0, 0.02 * (k + 1), stream[i:i + chunk_bytes])
        starts.append(pos)
        parts.append(rec)
        pos += len(rec)
    parts.append(encode_record(END, 0, seconds, b"{}"))
    return b"".join(parts), starts


def _with_length(data: bytes, start: int, length: int) -> bytes:
    bad = bytearray(data)
    struct.pack_into("<I", bad, start + 2, length)
    return bytes(bad)


def timed(label: str, data: bytes, repeat: int = 3) -> None:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        s = parse_session_log(data)
        best = min(best, time.perf_counter() - t)
    print(f"{label}: {best:.3f} s ({len(data) / 1e6 / best:.0f} MB/s), {len(s.chunks)} chunks, "
          f"note: {s.note}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0)
    args = ap.parse_args()
    data, starts = build_log(args.seconds)
    print(f"log: {len(data) / 1e6:.1f} MB, {len(starts)} data records")
    timed("clean", data)
    mid = starts[len(starts) // 2]
    timed("one huge length in the middle", _with_length(data, mid, 0xFFFFFFFF))
    timed("one length past the end (100 records before it)", _with_length(data, starts[-100], 1 << 20))
    timed("1 MiB of zeros in the middle", data[:mid + 7] + bytes(1 << 20) + data[mid + 7:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
