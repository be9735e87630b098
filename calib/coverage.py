"""Direction coverage (gyromag.calib.coverage): equal-area cells on the unit sphere (bands of equal z, equal azimuth sectors).

Band i covers z in [-1 + 2i/NZ, -1 + 2(i+1)/NZ) (equal area by Archimedes' hat-box theorem),
sector j covers azimuth atan2(y, x) in [2 pi j/NA - pi, ...). Cell id = i*NA + j.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Default grid: 12 bands x 24 sectors = 288 cells of ~0.044 sr (about 12 deg across).
N_BANDS = 12
N_SECTORS = 24


@njit(cache=True)
def cell_index(x: float, y: float, z: float, n_bands: int, n_sectors: int) -> int:
    """Cell id of the direction (x, y, z) (need not be unit; zero vector -> -1)."""
    r = math.sqrt(x * x + y * y + z * z)
    if not r > 0.0:
        return -1
    zb = int((z / r + 1.0) * 0.5 * n_bands)
    zb = min(max(zb, 0), n_bands - 1)
    sb = int((math.atan2(y, x) + math.pi) / (2.0 * math.pi) * n_sectors)
    sb = min(max(sb, 0), n_sectors - 1)
    return zb * n_sectors + sb


def coverage_fraction(m: np.ndarray, n_bands: int = N_BANDS, n_sectors: int = N_SECTORS) -> float:
    """Fraction of cells visited by the directions m (n,3) (vectorised twin of ``cell_index``)."""
    m = np.asarray(m, dtype=np.float64).reshape(-1, 3)
    r = np.linalg.norm(m, axis=1)
    ok = r > 0
    if not ok.any():
        return 0.0
    u = m[ok] / r[ok, None]
    zb = np.clip(((u[:, 2] + 1) * 0.5 * n_bands).astype(int), 0, n_bands - 1)
    sb = np.clip(((np.arctan2(u[:, 1], u[:, 0]) + np.pi) / (2 * np.pi) * n_sectors).astype(int), 0, n_sectors - 1)
    seen = np.zeros(n_bands * n_sectors, dtype=bool)
    seen[zb * n_sectors + sb] = True
    return float(seen.mean())
