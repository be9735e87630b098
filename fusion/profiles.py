"""Sensor profiles: processing settings for a known device, chosen with ``--sensor-profile``.

A profile holds what the pipeline cannot learn from the data of one recording: device properties
such as the magnetometer's latency behind the gyro, and the filter settings that only make sense
once that latency is known. The default profile is the synthetic device (and our wire format's
SS-WS1792-class sensors), for which nothing is known beyond the defaults.

- ``default``: ProcessorSettings() as documented.
- ``myon-aktos-t``: the IMU of the BROAD benchmark (285.7 Hz). Its magnetometer sample lags its
  gyro by 10.5 ms (3 samples), measured on BROAD trials 02, 07 and 30 alike: the world-frame field
  is tightest when read 4 samples behind the optical truth, the gyro 1 sample behind it. The
  Processor learns this lag online from the motion (calib.latency finds 3.1-3.2 samples on every
  dev trial that rotates enough); the profile only supplies it before the data have shown it, and
  for recordings that never do (little rotation, constant-rate turns).
"""
from __future__ import annotations

from dataclasses import replace

from gyromag.acquire.errors import UserError

from .processor import ProcessorSettings

PROFILES = {
    "default": {},
    "myon-aktos-t": {"mag_latency_s": 0.0105},
}


def settings_for(profile: str) -> ProcessorSettings:
    """ProcessorSettings of a named profile; a one-line UserError for an unknown name."""
    if profile not in PROFILES:
        raise UserError(f"unknown sensor profile {profile!r}; choose one of: {', '.join(PROFILES)}")
    p = dict(PROFILES[profile])
    ps = ProcessorSettings()
    orient = p.pop("orientation", {})
    if orient:
        p["orientation"] = replace(ps.orientation, **orient)
    return replace(ps, **p)
