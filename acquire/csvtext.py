"""Exact, fast CSV text for numeric columns: every number is written as Python's ``repr`` (the
shortest string that reads back to the same float), but without one ``repr`` call per value.

Written by hand because numpy has no fast shortest-round-trip formatter (``np.savetxt`` and
``np.char.mod`` call Python's formatting once per value, about 0.7 us each).

The exact shortcut: a value with at most 9 decimals and 1e-4 <= |x| < 1e6 (device times in microseconds, values
  rounded to 9 decimals) is its decimal digits, made with integer arithmetic on whole arrays.
That string is ``repr``'s: it reads back to x (IEEE division is correctly rounded), and no
shorter decimal can, because decimals with fewer digits are >= 1e-9 apart while a double
below 1e6 is resolved to 1.2e-10; repr only switches to exponent form outside that range.

Everything else (NaN, inf, -0.0, other floats such as counts x 0.15 uT) goes through ``repr``.
Either way each distinct value is formatted once (``np.unique``; quantised sensor values repeat
a lot) and the text is gathered. A column is an
``(n, w)`` uint8 array of characters in which 0 means "no character"; ``join_rows`` lays columns
out as CSV lines and drops the zeros in one boolean gather.
"""
from __future__ import annotations

import numpy as np

_FAST_MAX = 1e6  # |x| below this: 9 decimals are exact and shortest (see above)
_FAST_MIN = 1e-4  # repr writes smaller magnitudes in exponent form
_POW10 = 10 ** np.arange(19, dtype=np.int64)


def _chars(strings: list[str]) -> np.ndarray:
    """Strings -> (len, w) uint8, zero-padded."""
    if not strings:
        return np.zeros((0, 1), np.uint8)
    a = np.array(strings, dtype=f"S{max(1, *(len(s) for s in strings))}")
    return a.view(np.uint8).reshape(len(strings), -1)


def _put_digits(out: np.ndarray, v: np.ndarray, strip_leading: bool) -> None:
    """Write the decimal digits of non-negative v right-aligned into the columns of ``out``;
    leading zeros become 0 (no character) when ``strip_leading``, keeping at least one digit."""
    v = v.copy()
    w = out.shape[1]
    for j in range(w - 1, -1, -1):
        d = (v % 10).astype(np.uint8) + 48
        out[:, j] = np.where((v > 0) | (j == w - 1), d, 0) if strip_leading else d
        v //= 10


def _fast(x: np.ndarray) -> np.ndarray:
    """The decimal characters of values that pass ``_fast_ok``: sign, integer part, '.', the 9
    decimals without trailing zeros (at least one kept)."""
    k = np.rint(np.abs(x) * 1e9).astype(np.int64)
    ip, fp = np.divmod(k, 1_000_000_000)
    out = np.zeros((len(x), 17), np.uint8)
    out[:, 0] = np.where(x < 0, ord("-"), 0)
    _put_digits(out[:, 1:7], ip.astype(np.uint32), True)
    out[:, 7] = ord(".")
    frac = out[:, 8:17]
    _put_digits(frac, fp.astype(np.uint32), False)
    nz = frac != 48
    last = 8 - np.argmax(nz[:, ::-1], axis=1)  # index of the last non-zero decimal (8 if none: argmax 0)
    last[~nz.any(axis=1)] = 0
    frac[np.arange(9)[None, :] > last[:, None]] = 0
    return out


def _fast_ok(x: np.ndarray) -> np.ndarray:
    a = np.abs(x)
    with np.errstate(invalid="ignore"):
        ok = (a < _FAST_MAX) & ((a >= _FAST_MIN) | ((x == 0) & ~np.signbit(x)))
        a = np.where(ok, a, 0.0)
        ok &= np.rint(a * 1e9) / 1e9 == a
    return ok


def float_column(x: np.ndarray, empty_nan: bool = False) -> np.ndarray:
    """``repr`` of each float of x as an (n, w) character array; NaN as empty when ``empty_nan``."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    if len(x) == 0:
        return np.zeros((0, 1), np.uint8)
    bits, inv = np.unique(x.view(np.int64), return_inverse=True)  # each distinct value once (bits: -0.0 != 0.0)
    uniq = bits.view(np.float64)
    ok = _fast_ok(uniq)
    fast = _fast(np.where(ok, uniq, 0.0))
    rest = np.nonzero(~ok)[0]
    if len(rest):
        slow = _chars(["" if (empty_nan and v != v) else repr(v) for v in uniq[rest].tolist()])
        text = np.zeros((len(uniq), max(fast.shape[1], slow.shape[1])), np.uint8)
        text[:, :fast.shape[1]] = fast
        text[rest] = 0
        text[rest, :slow.shape[1]] = slow
    else:
        text = fast
    return text[inv.reshape(-1)]


def int_column(v: np.ndarray) -> np.ndarray:
    """``str`` of each integer of v as an (n, w) character array."""
    v = np.asarray(v, dtype=np.int64)
    if len(v) == 0:
        return np.zeros((0, 1), np.uint8)
    mag = np.abs(v)
    width = int(max(1, np.searchsorted(_POW10, mag.max(), side="right")))
    out = np.zeros((len(v), width + 1), np.uint8)
    out[:, 0] = np.where(v < 0, ord("-"), 0)
    _put_digits(out[:, 1:], mag, True)
    return out


def join_rows(columns: list[np.ndarray]) -> bytes:
    """CSV lines ("a,b,c\\n" per row) from character columns of equal length."""
    n = columns[0].shape[0]
    sep = np.full((n, 1), ord(","), np.uint8)
    nl = np.full((n, 1), ord("\n"), np.uint8)
    parts = []
    for c in columns:
        parts += [c, sep]
    parts[-1] = nl
    m = np.hstack(parts)
    return m[m != 0].tobytes()
