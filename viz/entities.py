"""The rerun entity tree and timeline names (stated once, here; the sink, blueprint and tests use them).

Timelines (all ``duration`` timelines, seconds):
- ``host_time``: host receive time since the session start (live: the reader's monotonic clock;
  replay of a session log: the recorded receive times; replay of a .bin / vendor CSV, which
  carry no host times: each sensor's device time minus that sensor's first device time).
- ``device_time_<id>``: sensor ``id``'s own clock (``device_time_s``), one timeline per sensor.

Entity tree::

    /unit_circle                       LineStrips2D, static: the unit circle (target of the corrected points)
    /unit_sphere                       LineStrips3D, static: unit-sphere wireframe
    /sensor/<id>/plane                 AnnotationContext, static: class RAW_CLASS "raw", CORRECTED_CLASS "corrected"
    /sensor/<id>/plane/{xy,yz,zx}      Points2D, projected on the plane, two classes of points (class_ids):
                                       raw field M / raw_scale_uT (RAW_CLASS) and corrected field
                                       m = matrix (M - offset) (CORRECTED_CLASS; unit when calibrated)
    /sensor/<id>/fit/{xy,yz,zx}        LineStrips2D: outline of the current fitted ellipsoid / raw_scale_uT (once converged)
    /sensor/<id>/sphere/field          Points3D: corrected unit field direction (sensor frame)
    /sensor/<id>/sphere/vector         Arrows3D: latest corrected field vector (sensor frame)
    /sensor/<id>/sphere/world          Transform3D: world (ENU) -> sensor rotation (the orientation)
    /sensor/<id>/sphere/world/axes     Arrows3D, static: E, N, U unit axes (drawn rotated into the sensor frame)
    /sensor/<id>/sphere/body           Boxes3D, static: the sensor case
    /sensor/<id>/norm                  Scalars [|M| / raw_scale_uT, |m|]
    /sensor/<id>/calib/G/{x,y,z}       Scalars [G - 1 sigma, G, G + 1 sigma] (uT)
    /sensor/<id>/calib/B/{x,y,z}       Scalars [B - 1 sigma, B, B + 1 sigma] (uT)
    /sensor/<id>/calib/state           Scalars [converged (0/1), coverage (0..1)]
    /knee/flexion                      Scalars: knee flexion (deg, + = flexion)
    /health/rate_hz                    Scalars, one series per sensor (rate(id)): samples per second received
    /health/errors                     Scalars, one series per counter, cumulative: frames lost (sequence
                                       gaps, gaps(id)), samples dropped by the ring buffer (overruns(id)),
                                       CRC failures (crc(k)) and reconnects (reconnects(k)) on port k
    /health/latency_ms                 Scalars [p50, p99, max] chunk read -> sink (ms; live only)
    /events                            TextLog: connected, disconnected, converged, disturbance rejected, phases, ...

A health entity's series are named by its static SeriesLines names, in the order they first
appeared (a series found later is appended, so a series keeps its index; a row written before it
appeared is shorter; a value missing from a row is NaN). One entity per quantity, not one per
counter: every entity is one rerun chunk per 0.2 s row on the way to a viewer.
"""
from __future__ import annotations

HOST_TIME = "host_time"
PLANES = ("xy", "yz", "zx")
#: axis indices of each plane (horizontal, vertical)
PLANE_AXES = {"xy": (0, 1), "yz": (1, 2), "zx": (2, 0)}

UNIT_CIRCLE = "/unit_circle"
UNIT_SPHERE = "/unit_sphere"
KNEE = "/knee/flexion"
EVENTS = "/events"
HEALTH = "/health"
#: class ids of the plane points (their colours and labels: the annotation context at plane_classes())
RAW_CLASS = 0
CORRECTED_CLASS = 1
LATENCY = "/health/latency_ms"
LATENCY_SERIES = ("p50", "p99", "max")
RATE = "/health/rate_hz"
ERRORS = "/health/errors"


def device_time(sensor_id: int) -> str:
    """Name of sensor ``sensor_id``'s device-time timeline."""
    return f"device_time_{int(sensor_id)}"


def sensor(sensor_id: int) -> str:
    return f"/sensor/{int(sensor_id)}"


def plane_classes(sensor_id: int) -> str:
    """The parent of the plane point entities (its annotation context names their classes)."""
    return f"{sensor(sensor_id)}/plane"


def plane(sensor_id: int, name: str) -> str:
    """Raw and corrected field points on plane ``name`` ("xy", "yz", "zx"): one entity, so one
    rerun chunk per update for both."""
    return f"{plane_classes(sensor_id)}/{name}"


def fit(sensor_id: int, plane: str) -> str:
    return f"{sensor(sensor_id)}/fit/{plane}"


def sphere(sensor_id: int) -> str:
    return f"{sensor(sensor_id)}/sphere"


def norm(sensor_id: int) -> str:
    return f"{sensor(sensor_id)}/norm"


def calib(sensor_id: int) -> str:
    return f"{sensor(sensor_id)}/calib"


def rate(sensor_id: int) -> str:
    """Series name (in RATE) of sensor ``sensor_id``'s sample rate."""
    return f"sensor {int(sensor_id)}"


def gaps(sensor_id: int) -> str:
    """Series name (in ERRORS) of sensor ``sensor_id``'s frames lost."""
    return f"frames lost, sensor {int(sensor_id)}"


def overruns(sensor_id: int) -> str:
    """Series name (in ERRORS) of sensor ``sensor_id``'s ring overruns."""
    return f"ring overruns, sensor {int(sensor_id)}"


def crc(port_index: int) -> str:
    """Series name (in ERRORS) of port ``port_index``'s CRC failures."""
    return f"CRC errors, port {int(port_index)}"


def reconnects(port_index: int) -> str:
    """Series name (in ERRORS) of port ``port_index``'s reconnects."""
    return f"reconnects, port {int(port_index)}"
