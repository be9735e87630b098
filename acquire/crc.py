"""CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xor-out): scalar, vectorised, compiled.

Written by hand because neither the stdlib (binascii.crc_hqx has no vectorised form and cannot be
called from compiled code) nor numpy offers a CRC over many equal-length rows at once. Both the
vectorised form (the encoder's) and the compiled one (the decoder's) process 16 bits per step
with a 65536-entry table.
"""
from __future__ import annotations

import binascii

import numba
import numpy as np

POLY = 0x1021
INIT = 0xFFFF


def _table8() -> np.ndarray:
    t = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ POLY) if c & 0x8000 else (c << 1)
        t[i] = c & 0xFFFF
    return t


TABLE8 = _table8()


def _table16() -> np.ndarray:
    # T16[v] = register after shifting the 16 bits of v through a zero register.
    hi = np.arange(65536, dtype=np.uint32) >> 8
    lo = np.arange(65536, dtype=np.uint32) & 0xFF
    c = TABLE8[hi]  # after the high byte
    c = ((c << 8) & 0xFFFF) ^ TABLE8[((c >> 8) ^ lo) & 0xFF]
    return c.astype(np.uint32)


TABLE16 = _table16()
TABLE16_U16 = TABLE16.astype(np.uint16)
TABLE8_U16 = TABLE8.astype(np.uint16)


def crc16(data: bytes) -> int:
    """CRC of one byte string. binascii.crc_hqx is CRC-16/XMODEM; with init 0xFFFF it is CCITT-FALSE."""
    return binascii.crc_hqx(data, INIT)


def crc16_rows(rows: np.ndarray) -> np.ndarray:
    """CRC of each row of a (n, k) uint8 array, as uint16 (16 bits per step, columns made contiguous)."""
    rows = np.ascontiguousarray(rows, dtype=np.uint8)
    n, k = rows.shape
    words = np.ascontiguousarray(np.ascontiguousarray(rows[:, : k - k % 2]).view(">u2").T)
    c = np.full(n, INIT, dtype=np.uint16)
    for w in words:
        c = np.take(TABLE16_U16, c ^ w)
    if k % 2:
        c = (c << 8) ^ np.take(TABLE8_U16, (c >> 8) ^ rows[:, k - 1])
    return c


@numba.njit(cache=True, nogil=True)
def crc16_one(buf, p, nbytes, table16, table8):  # pragma: no cover - compiled
    """CRC of buf[p:p+nbytes] (compiled; called from other compiled loops with TABLE16_U16, TABLE8_U16)."""
    c = np.int64(0xFFFF)
    for j in range(nbytes // 2):
        c = np.int64(table16[c ^ ((np.int64(buf[p + 2 * j]) << 8) | buf[p + 2 * j + 1])])
    if nbytes % 2:
        c = ((c << 8) & 0xFFFF) ^ np.int64(table8[((c >> 8) ^ buf[p + nbytes - 1]) & 0xFF])
    return c
