"""Measurement sites: the geomagnetic vector of each, and the slow indoor disturbances.

World frame: ENU (x east, y north, z up), with "north" = magnetic north at the park site (as in
BROAD), so the park field has declination 0 and indoor fields are turned by their declination.
Field vector from norm F, dip I (positive: the field points below the horizon) and declination D
(positive: east of north): f = F (cos I sin D, cos I cos D, -sin I).

Indoor disturbances (basement, floor28), all smooth in time and space:
- additive world-field variation: sum of ``len(periods_s)`` sinusoids with random directions,
  amplitude ``temporal_uT`` each, plus ``len(wavelengths_m)`` plane-wave spatial patterns of
  amplitude ``spatial_uT`` (felt when the sensor moves through the room);
- a slow drift of each sensor's hard-iron offset by ``offset_drift_uT`` over the trial (applied
  in imu.py), so parameters fixed at the start do not hold for the whole measurement.
The park has neither.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Site:
    """One site's field. Units in the names; defaults are the park."""

    name: str = "park"
    field_norm_uT: float = 46.0  #: |F| of the undisturbed field, uT
    dip_deg: float = 49.0  #: inclination, deg, positive downwards
    declination_deg: float = 0.0  #: deg east of the world frame's north
    temporal_uT: float = 0.0  #: amplitude of each temporal disturbance sinusoid, uT
    periods_s: tuple = (13.0, 29.0, 53.0)  #: periods of the temporal sinusoids, s
    spatial_uT: float = 0.0  #: amplitude of each spatial pattern, uT
    wavelengths_m: tuple = (3.5, 7.0)  #: wavelengths of the spatial patterns, m
    offset_drift_uT: float = 0.0  #: |hard-iron offset drift| over the whole trial, uT

    @property
    def field_world_uT(self) -> np.ndarray:
        """The undisturbed field vector in ENU, uT."""
        I, D = np.radians(self.dip_deg), np.radians(self.declination_deg)
        return self.field_norm_uT * np.array([np.cos(I) * np.sin(D), np.cos(I) * np.cos(D), -np.sin(I)])

    @property
    def indoor(self) -> bool:
        return self.temporal_uT > 0 or self.spatial_uT > 0 or self.offset_drift_uT > 0


SITES: dict[str, Site] = {
    # Open park, Tokyo-like: |F| 46 uT, dip 49 deg, clean.
    "park": Site("park", 46.0, 49.0, 0.0),
    # Basement of a reinforced-concrete building: weaker, steeper, turned field; strong slow disturbances.
    "basement": Site("basement", 35.0, 58.0, -12.0, temporal_uT=2.5, spatial_uT=2.0, offset_drift_uT=4.0),
    # 28th floor of a steel building: |F| 40 uT, shallower dip, turned; slow disturbances.
    "floor28": Site("floor28", 40.0, 40.0, 9.0, temporal_uT=2.0, spatial_uT=1.5, offset_drift_uT=3.0),
}


@dataclass(frozen=True)
class FieldModel:
    """f_world(t, p) = F + sum_i a_i sin(2 pi t / T_i + phi_i) + sum_j b_j sin(k_j . p + psi_j), uT."""

    F_uT: np.ndarray
    temporal_amp_uT: np.ndarray  # (k,3)
    temporal_period_s: np.ndarray  # (k,)
    temporal_phase: np.ndarray  # (k,)
    spatial_amp_uT: np.ndarray  # (m,3)
    spatial_k_per_m: np.ndarray  # (m,3) wave vectors, rad/m
    spatial_phase: np.ndarray  # (m,)

    def __call__(self, t_s: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        f = np.broadcast_to(self.F_uT, (t.shape[0], 3)).copy()
        for a, T, ph in zip(self.temporal_amp_uT, self.temporal_period_s, self.temporal_phase):
            f += np.sin(2 * np.pi * t / T + ph)[:, None] * a
        for b, k, ph in zip(self.spatial_amp_uT, self.spatial_k_per_m, self.spatial_phase):
            f += np.sin(pos_m @ k + ph)[:, None] * b
        return f


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def field_model(site: Site, rng: np.random.Generator) -> FieldModel:
    """The site's field with its disturbance directions and phases drawn from ``rng``."""
    kt, km = len(site.periods_s), len(site.wavelengths_m)
    kdir = _unit(rng, km)
    kdir[:, 2] *= 0.2  # rooms vary mostly horizontally
    kdir /= np.linalg.norm(kdir, axis=1, keepdims=True)
    return FieldModel(
        F_uT=site.field_world_uT,
        temporal_amp_uT=site.temporal_uT * _unit(rng, kt),
        temporal_period_s=np.asarray(site.periods_s, dtype=float),
        temporal_phase=rng.uniform(0, 2 * np.pi, kt),
        spatial_amp_uT=site.spatial_uT * _unit(rng, km),
        spatial_k_per_m=kdir * (2 * np.pi / np.asarray(site.wavelengths_m, dtype=float))[:, None],
        spatial_phase=rng.uniform(0, 2 * np.pi, km),
    )
