"""CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xor-out).

``crc16`` is the standard library's ``binascii.crc_hqx(data, 0xFFFF)``: the reference, and what
the tests check the compiled form against. The compiled form (``crc16_one``, 16 bits per step
with a 65536-entry table) exists because binascii cannot be called from the decoder's compiled
frame scan; ``crc16_rows`` runs it over many frames at once for the encoder.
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


@numba.njit(cache=True, nogil=True)
def crc16_one(buf, p, nbytes, table16, table8):  # pragma: no cover - compiled
    """CRC of buf[p:p+nbytes] (compiled; called from other compiled loops with TABLE16_U16, TABLE8_U16)."""
    c = np.int64(0xFFFF)
    for j in range(nbytes // 2):
        c = np.int64(table16[c ^ ((np.int64(buf[p + 2 * j]) << 8) | buf[p + 2 * j + 1])])
    if nbytes % 2:
        c = ((c << 8) & 0xFFFF) ^ np.int64(table8[((c >> 8) ^ buf[p + nbytes - 1]) & 0xFF])
    return c


@numba.njit(cache=True, nogil=True)
def _crc_rows(flat, n, k, table16, table8):  # pragma: no cover - compiled
    out = np.empty(n, np.uint16)
    for i in range(n):
        out[i] = crc16_one(flat, i * k, k, table16, table8)
    return out


def crc16_rows(rows: np.ndarray) -> np.ndarray:
    """CRC of each row of a (n, k) uint8 array, as uint16 (the compiled ``crc16_one`` per row)."""
    rows = np.ascontiguousarray(rows, dtype=np.uint8)
    n, k = rows.shape
    return _crc_rows(rows.reshape(-1), n, k, TABLE16_U16, TABLE8_U16)
