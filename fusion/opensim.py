"""OpenSense / OpenSim export (``gyromag process --opensim``): the two sensors' orientations as an
OpenSense orientations file (.sto) and the knee angles as a motion file (.mot).

**Frames.** OpenSim's ground frame is Y-up; gyromag's world is ENU (x east, y north, z up,
fusion/orientation.py). The orientations are written in the Y-up frame Rx(-90 deg) * ENU:
X = east, Y = up, Z = south (right-handed), i.e. q_ground_sensor = Q_GROUND_ENU * q_world_sensor,
scalar first (w, x, y, z), the Hamilton product of fusion/quat.py. The sensor frame is unchanged
(the axes printed on the case). So in OpenSense's IMU placer set
``sensor_to_opensim_rotations`` to ``0 0 0`` (the -90 deg about X that a Z-up IMU needs is already
applied), and use its heading correction (``base_imu_label``, ``base_heading_axis``): ground X here
is magnetic east, not the direction the subject faces.

**Time base.** Both files are on the thigh's device time. The shank is slerped onto the thigh's
samples on the common time axis that the knee uses (fusion/offline.py ``Pairing``: host times, or
their stand-ins aligned from the motion); rows where the shank's data does not reach are left out.

**Files** (OpenSim's documented formats: tab-separated, a header of ``key=value`` lines ended
by ``endheader``, then the column labels):

- orientations .sto::

      DataRate=100.000000
      DataType=Quaternion
      version=3
      OpenSimVersion=4.5
      endheader
      time<TAB>femur_r_imu<TAB>tibia_r_imu
      0.0<TAB>w,x,y,z<TAB>w,x,y,z

  one column per IMU named ``<body>_imu`` after the body of OpenSim's gait models it sits on
  (femur_r/l: thigh, tibia_r/l: shank), each cell the quaternion's four components;
- knee .mot (a Storage file, version 1): a name line, ``version=1``, ``nRows``, ``nColumns``,
  ``inDegrees=yes``, ``endheader``, then ``time``, ``knee_flexion_<s>``, ``knee_adduction_<s>``,
  ``knee_rotation_<s>`` (s = r or l) in degrees with knee.csv's signs (fusion/knee.py: flexion
  positive; adduction = varus and rotation = internal positive). These are not a model's
  coordinates: gait2392's ``knee_angle_r``, for one, is negative in flexion.
"""
from __future__ import annotations

import numpy as np

from . import quat

#: Rx(-90 deg): ENU coordinates -> OpenSim ground (X east, Y up, Z south), scalar first.
Q_GROUND_ENU = np.array([np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
OPENSIM_VERSION = "4.5"  # the version the header names (the format is OpenSense's since 4.1)
QUAT_DECIMALS = 9


def to_ground(q_world_sensor: np.ndarray) -> np.ndarray:
    """(n, 4) sensor-to-ENU quaternions -> sensor-to-OpenSim-ground, w >= 0."""
    q = quat.mul(Q_GROUND_ENU, np.asarray(q_world_sensor, dtype=np.float64))
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def imu_labels(side: str) -> tuple[str, str]:
    """(thigh, shank) column labels."""
    s = "r" if side == "right" else "l"
    return f"femur_{s}_imu", f"tibia_{s}_imu"


def quat_cells(q: np.ndarray):
    """'w,x,y,z' text per row (shortest exact decimals of the rounded components)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    qr = np.round(q, QUAT_DECIMALS) + 0.0  # + 0.0: no "-0"
    return pc.binary_join_element_wise(*[pa.array(qr[:, i]).cast(pa.string()) for i in range(4)], ",")


def sto_header(rate_hz: float) -> bytes:
    """The orientations file's header lines (up to ``endheader``)."""
    return (f"DataRate={rate_hz:.6f}\nDataType=Quaternion\nversion=3\n"
            f"OpenSimVersion={OPENSIM_VERSION}\nendheader\n").encode("ascii")


def mot_header(n_rows: int, n_columns: int, name: str = "knee") -> bytes:
    """A motion file's header lines (up to ``endheader``); the columns include time."""
    return f"{name}\nversion=1\nnRows={n_rows}\nnColumns={n_columns}\ninDegrees=yes\nendheader\n".encode("ascii")
