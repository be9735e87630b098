"""The seed's session as one trajectory: experiment 1, then experiment 2 (the demo's scenario).

Both sensors are first turned in their XY, YZ and ZX planes (about their z, x, then y axis, as on
the seed's rotation jig, both at once, held tilted at the standing walker's sensor positions), so the
raw field draws an ellipse and the corrected one a unit circle plane by plane and the online
calibration converges. Then they are strapped on (a smooth turn from the rest pose to the
standing walker's sensor poses), the walker stands still (the knee's zero pose) and walks.

Phases (true time t, s; ``SessionSettings`` holds every length)::

    0 .. static_start_s            still, in the hand
    planes_xy, planes_yz, planes_zx   jig_move_s each: whole turns about z, x, y
    strap_on                       strap_s: the rest pose turns into the walker's sensor pose
    standing                       the walk's standing_s (still: the knee's zero)
    walking                        the rest of the duration

The walk is ``trajectory.WalkTrajectory`` shifted by ``walk_start_s``, so its motion, knee and
mounting are the walk scenarios' own.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .rotations import EX, EZ, axis_angle, chain, qconj, qmul
from .trajectory import (
    JigSettings,
    JigTrajectory,
    Motion,
    WalkSettings,
    WalkTrajectory,
    _smooth,
)

PLANE_NAMES = ("XY", "YZ", "ZX")


@dataclass(frozen=True)
class Phase:
    """One part of the session: from ``start_s`` (true time, s) until the next one."""

    start_s: float
    name: str
    text: str


@dataclass
class SessionSettings:
    """Lengths of the session's parts (s) and the turning of the sensors in their planes."""

    static_start_s: float = 1.0  #: still in the hand before the first turn, s
    jig_move_s: float = 7.0  #: length of one plane's turning (ramps included), s
    turns_per_move: int = 2  #: full turns per plane (2 turns in 7 s, 0.6 s ramps: 112 deg/s plateau)
    ramp_s: float = 0.6  #: speed ramp at each end of a plane's turning, s
    yaw0_deg: dict = field(default_factory=lambda: {1: 20.0, 2: 110.0})  #: rest heading of each sensor's x axis, deg
    #: the hand holds the sensors tilted by this about east (deg): turning in the XY plane is then
    #: not a steady turn about the vertical, which the accelerometer cannot see
    tilt_deg: float = -30.0
    strap_s: float = 3.0  #: strapping on: the turn from the rest pose to the walker's sensor pose, s
    walk: WalkSettings = field(default_factory=lambda: WalkSettings(standing_s=2.0, onset_s=1.0))

    @property
    def planes_end_s(self) -> float:
        return self.static_start_s + 3 * self.jig_move_s

    @property
    def walk_start_s(self) -> float:
        """Start of the walk trajectory (its standing pose)."""
        return self.planes_end_s + self.strap_s


class SessionTrajectory:
    """Sensor 1 on the right thigh, 2 on the right shank once strapped on (as in the walk)."""

    sensor_ids = (1, 2)
    segment_of = WalkTrajectory.segment_of

    def __init__(self, settings: SessionSettings | None = None, duration_s: float = 60.0,
                 mount_error: dict[int, np.ndarray] | None = None):
        self.s = settings or SessionSettings()
        self.duration_s = float(duration_s)
        self.t_walk = self.s.walk_start_s
        self.walk = WalkTrajectory(self.s.walk, max(self.duration_s - self.t_walk, 1.0), mount_error)
        self.mount = self.walk.mount
        self.jigs = {sid: JigTrajectory(self._jig_settings(sid)) for sid in self.sensor_ids}
        t0 = np.zeros(1)
        self.stand = {sid: self.walk.motion(sid, t0) for sid in self.sensor_ids}

    def _jig_settings(self, sid: int) -> JigSettings:
        s = self.s
        return JigSettings(static_start_s=s.static_start_s, move_s=s.jig_move_s, pause_s=0.0,
                           turns_per_move=s.turns_per_move, ramp_s=s.ramp_s, yaw0_deg=s.yaw0_deg[sid],
                           lever_arm_m=(0.0, 0.0, 0.0))

    def phases(self) -> tuple[Phase, ...]:
        s = self.s
        out = [Phase(0.0, "still", "session: sensors still in the hand")]
        for k, p in enumerate(PLANE_NAMES):
            out.append(Phase(s.static_start_s + k * s.jig_move_s, f"planes-{p.lower()}",
                             f"calibration: turning each sensor in its {p} plane"))
        out.append(Phase(s.planes_end_s, "strap-on", "strapping the sensors on (1 thigh, 2 shank)"))
        out.append(Phase(self.t_walk, "standing", "standing still: the knee's zero pose"))
        out.append(Phase(self.t_walk + s.walk.standing_s, "walking", "walking"))
        return tuple(out)

    # -- motion ---------------------------------------------------------------------------------
    def _tilt(self) -> np.ndarray:
        return axis_angle(EX, np.radians([self.s.tilt_deg]))[0]

    def _rest_pose(self, sid: int) -> np.ndarray:
        return qmul(self._tilt(), axis_angle(EZ, np.radians([self.s.yaw0_deg[sid]]))[0])

    def _turning(self, sid: int, t: np.ndarray):
        """The jig's turns, tilted (a constant rotation on the left: the body rates are the jig's)."""
        q, w, al = self.jigs[sid].rotation(t)
        return qmul(self._tilt(), q), w, al

    def _strap(self, sid: int, t: np.ndarray):
        """The rest pose turning smoothly into the walker's standing sensor pose over strap_s."""
        r0 = self._rest_pose(sid)
        rel = qmul(qconj(r0), self.stand[sid].q[0])
        rel = rel if rel[0] >= 0 else -rel
        phi = 2.0 * np.arctan2(np.linalg.norm(rel[1:]), rel[0])
        axis = rel[1:] / np.linalg.norm(rel[1:]) if phi > 1e-12 else EZ
        return chain([r0, (axis, *_smooth(t, self.s.planes_end_s, self.s.strap_s, phi))], t.shape[0])

    def motion(self, sid: int, t: np.ndarray) -> Motion:
        t = np.asarray(t, float)
        held = t < self.t_walk
        walk = self.walk.motion(sid, np.maximum(t - self.t_walk, 0.0))
        if not held.any():
            return walk
        q, w = walk.q.copy(), walk.omega_body_rps.copy()
        pos, acc = walk.pos_m.copy(), walk.acc_world_mps2.copy()
        jig = held & (t < self.s.planes_end_s)
        strap = held & ~jig
        for mask, part in ((jig, lambda tt: self._turning(sid, tt)), (strap, lambda tt: self._strap(sid, tt))):
            if mask.any():
                qm, wm, _ = part(t[mask])
                q[mask], w[mask] = qm, wm
        pos[held] = self.stand[sid].pos_m[0]  # held in place: no linear acceleration
        acc[held] = 0.0
        return Motion(q, w, pos, acc, walk.q_segment)

    def segment_rotation(self, segment: str, t: np.ndarray):
        return self.walk.segment_rotation(segment, np.maximum(np.asarray(t, float) - self.t_walk, 0.0))

    def hip_flexion_rad(self, t):
        return self.walk.hip_flexion_rad(np.asarray(t, float) - self.t_walk)

    def knee_truth_deg(self, t: np.ndarray) -> np.ndarray:
        """The walk's knee flexion once strapped on (standing pose onwards); NaN before."""
        t = np.asarray(t, float)
        out = self.walk.knee_truth_deg(np.maximum(t - self.t_walk, 0.0))
        out[t < self.t_walk] = np.nan
        return out
