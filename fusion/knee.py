"""Knee angle from the thigh and shank orientations (quaternions scalar-first (w, x, y, z),
sensor-to-ENU).

Definitions (stated once, here):
- relative heading: each sensor's filter has its own world frame; they differ by a rotation
  Rz(delta) about the vertical whenever the headings disagree (6-axis mode, a miscalibrated or
  locally disturbed field). For a hinge the axis is one vector in the world, R_thigh j1 =
  R_shank j2, so delta is the horizontal angle from R_shank j2 to R_thigh j1 (the
  magnitude-weighted circular mean over the gait window; of delta and delta + 180 deg, which
  both map the axis onto its line, the one whose flexion spans less is kept: choose_branch). The shank is brought into the thigh's
  world frame: q_shank' = Rz(delta) q_shank. The standing pose gets its own delta0 from the same
  axes (the hinge axis is common to both segments at rest too). Without this a relative heading error delta turns
  the flexion axis by delta and scales the angle by about cos(delta).
- q_rel = conj(q_thigh) * q_shank': the shank sensor's orientation in the thigh sensor's frame.
- q_rel0: the same at the standing pose (mean over a rest interval of both sensors): zero.
- delta = q_rel * conj(q_rel0): the rotation since standing, in the thigh sensor's axes. For a
  hinge knee it is a rotation about the flexion axis j1 (thigh frame, segment.fit_hinge_axes).
- knee flexion = the twist of delta about j1 (swing-twist decomposition):
  2 atan2(delta_xyz . j1, delta_w), in degrees; 0 at the standing pose.
- sign: the hinge constraint leaves j1's sign open. Flexion is taken positive in the direction
  in which the knee moves further from the standing pose during gait (the knee flexes ~60 deg
  in swing and hyperextends only a few degrees): j1 is flipped so that the 99th percentile of
  the angle exceeds minus its 1st percentile.
- before an axis is known there is no estimate (NaN, see processor.py); flexion_deg with
  j1=None gives the total rotation angle since standing, for diagnostics only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
# the per-sample rotation matrix and Hamilton product (numba register_jitable)
from gyromag.acquire.jitmath import qmat_to as _qmat_to
from gyromag.acquire.jitmath import qmul_to as _qmul_to
from numba import njit

from . import quat


def relative(q_thigh: np.ndarray, q_shank: np.ndarray) -> np.ndarray:
    """q_rel = conj(q_thigh) * q_shank (shank in thigh axes)."""
    return quat.mul(quat.conj(q_thigh), q_shank)


def unpaired(shank_common_s: np.ndarray, shank_device_s: np.ndarray, t_s: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Which common times ``t_s`` the shank's samples do not cover: before its first or after its
    last sample (common times, sorted), or between two of its samples further apart than
    ``max_gap_s`` on its own device clock (where a gap is a gap, whatever the host's timing). No
    knee is given there: the shank's orientation would be made up by interpolation or by holding
    its last value."""
    sc = np.asarray(shank_common_s, dtype=np.float64)
    sd = np.asarray(shank_device_s, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    if len(sc) == 0:
        return np.ones(len(t), bool)
    i = np.clip(np.searchsorted(sc, t, side="right"), 1, max(1, len(sc) - 1))
    gap = sd[i] - sd[i - 1] if len(sc) > 1 else np.zeros(len(t))
    return (t < sc[0]) | (t > sc[-1]) | (gap > max_gap_s)


def rz(delta_rad) -> np.ndarray:
    """Rotation(s) about the world vertical (z up) by delta (rad)."""
    d = np.asarray(delta_rad, dtype=np.float64)
    z = np.zeros(d.shape)
    return np.stack([np.cos(d / 2), z, z, np.sin(d / 2)], -1)


def relative_pair(q1, q2, z1, z2, delta, delta0):
    """(q_rel, q_rel0) with the shank brought into the thigh's world frame: Rz(delta) during
    gait, Rz(delta0) at the standing pose."""
    return relative(q1, quat.mul(rz(delta), q2)), relative(z1, quat.mul(rz(delta0), z2))


def swing_deg(q_rel, q_rel0, j1) -> np.ndarray:
    """Rotation angle left after removing the twist about j1 (0 for a perfect hinge)."""
    d = quat.mul(q_rel, quat.conj(q_rel0))
    d = d * np.where(d[:, :1] < 0, -1.0, 1.0)
    th = 2.0 * np.arctan2(d[:, 1:] @ j1, d[:, 0])
    tw = quat.from_axis_angle(np.broadcast_to(j1, (len(th), 3)), th)
    return np.degrees(quat.angle_rad(quat.mul(d, quat.conj(tw))))


def hangle_reference(q1, q2, j1, j2):
    """Complex sum of (R1 j1)_h * conj((R2 j2)_h): its angle is delta (numpy: _hangle's reference)."""
    a1 = quat.rotate(q1, np.broadcast_to(j1, (len(q1), 3)))
    a2 = quat.rotate(q2, np.broadcast_to(j2, (len(q2), 3)))
    return ((a1[:, 0] + 1j * a1[:, 1]) * np.conj(a2[:, 0] + 1j * a2[:, 1])).sum()


def _hangle(q1, q2, j1, j2) -> complex:
    """hangle_reference, compiled (its sums in another order: equal to ~1e-15 relative): numpy's
    matrices and complex products were ~0.15 ms of each of a replay's ~300 relative-heading fits."""
    re, im = _hangle_loop(_f64(q1), _f64(q2), _f64(j1), _f64(j2))
    return complex(re, im)


@njit(cache=True, nogil=True)
def _hangle_loop(q1, q2, j1, j2):  # pragma: no cover - compiled
    R1, R2 = np.empty((3, 3)), np.empty((3, 3))
    re = im = 0.0
    for i in range(q1.shape[0]):
        _qmat_to(R1, q1[i])
        _qmat_to(R2, q2[i])
        ax = R1[0, 0] * j1[0] + R1[0, 1] * j1[1] + R1[0, 2] * j1[2]
        ay = R1[1, 0] * j1[0] + R1[1, 1] * j1[1] + R1[1, 2] * j1[2]
        bx = R2[0, 0] * j2[0] + R2[0, 1] * j2[1] + R2[0, 2] * j2[2]
        by = R2[1, 0] * j2[0] + R2[1, 1] * j2[1] + R2[1, 2] * j2[2]
        re += ax * bx + ay * by  # (ax + i ay) (bx - i by)
        im += ay * bx - ax * by
    return re, im


def _wrap(a):
    return float((a + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class KneeGates:
    """What both knees (the whole recording's, knee_offline; the causal one, knee_schedule) check
    (unit, default, and the recordings each default was checked on)."""

    zero_gyro_dps: float = 10.0
    """standing pose: both |w| below this (deg/s); default 10."""
    zero_rest_s: float = 0.5
    """standing pose: for this long (s); default 0.5."""
    gait_dps: float = 30.0
    """a pair is gait when either |w| exceeds this (deg/s); default 30 (the slowest real walkers,
    Marpino's elderly, swing the shank at 150-250 deg/s and stand at a few)."""
    poor_hinge_ratio: float = 0.8
    """a relative hinge residual (segment.relative_hinge_residual) above this is a poor fit
    (unitless): a warning offline, no first solution live; default 0.8. Real knees at their true
    pairing: 0.33-0.70 (22 HuGaDB and 38 Marpino leg-walks; the simulated walks 0.38-0.48),
    while their absolute residual is 25-87 deg/s (soft tissue, a knee that is no pure hinge);
    the same walks paired 0.5 s off: 0.49-0.92, and with another walk's shank 0.64-1.40."""
    no_hinge_ratio: float = 1.0
    """above this the two sensors do not move like one knee, and there is no knee (unitless);
    default 1.0 (the residual as large as the motion it should explain; another walk's shank gave
    up to 1.40, no real knee more than 0.70)."""
    peak_flexion_deg: tuple = (20.0, 110.0)
    """a peak flexion (99th percentile over gait) outside this range is implausible for walking
    (deg); default 20-110 (Marpino's young and elderly walkers, 70 leg-walks with a standing
    start: 39-86; walking 40-75, stairs and running more; walkers in knee braces stay under 20,
    and are told to check theirs)."""
    zero_band_deg: tuple = (-15.0, 20.0)
    """the flexion's 1st percentile over gait is inside this range when the zero is a straight
    stance: the knee extends to about it at every heel strike (deg); default -15..20 (the same 70
    leg-walks: -9..+5). Below: past the zero into hyperextension; above: the knee never comes
    back to the zero (taken sitting, say)."""
    possible_flexion_deg: tuple = (-60.0, 150.0)
    """a flexion (1st, 99th percentile over gait) outside this is no knee's: the two sensors'
    relative rotation is something else (sensors not on one leg, unrelated data), and there is
    no knee (deg); default -60..150 (a knee flexes to 140-160 deg at most and hyperextends a
    few; real walks: 1st percentile -9..+6, 99th 37-72)."""
    branch_margin_deg: float = 5.0
    """the relative heading's two branches are told apart by the flexion's span through gait
    when theirs differ by at least this (deg), else by the relative rotation (decide_branch);
    default 5: on 126 real leg-walks (Marpino's walking dataset) the branch of the smaller span
    spanned 4-134 deg (median 68) and the other 11-129 (median 103); the spans came within 5 deg
    once, and the smaller span was the branch whose flexion stays one-sided (the knee extends to
    about its zero at each step and hyperextends little) in all but one, a tie of the latter."""


def check_solution(g: KneeGates, hinge_ratio: float, peak_deg: float, low_deg: float, uncertain: str = "") -> dict:
    """The warnings a knee solution earns (each threshold in KneeGates, with its data): {kind:
    "knee: ..."}, kinds "direction", "hinge", "peak", "zero"."""
    w = {}
    if uncertain:
        w["direction"] = f"knee: the flexion's direction is uncertain: {uncertain}"
    if hinge_ratio > g.poor_hinge_ratio:
        w["hinge"] = (f"knee: the thigh's and shank's rotations fit a hinge poorly (relative residual {hinge_ratio:.2f}; "
                      "real knees 0.3-0.7): the flexion axis is uncertain (a loose strap, sensors not on one leg?)")
    lo, hi = g.peak_flexion_deg
    if not lo <= peak_deg <= hi:
        w["peak"] = (f"knee: the flexion peaks at {peak_deg:.0f} deg over the gait, outside the {lo:g}-{hi:g} deg of "
                     "walking: check the result (the axis, the zero)")
    z_lo, z_hi = g.zero_band_deg
    if low_deg < z_lo:
        w["zero"] = (f"knee: the flexion reaches {low_deg:.0f} deg, past the zero into hyperextension: the zero may not "
                     "be a straight stance")
    elif low_deg > z_hi:
        w["zero"] = (f"knee: the flexion never comes within {low_deg:.0f} deg of the zero while walking: the zero may "
                     "not be a straight stance (taken sitting?)")
    return w


def branch_cost(q1, q2, zero, delta, delta0) -> float:
    """How far the shank turns from the standing pose relative to the thigh, with the shank
    brought into the thigh's world frame by Rz(delta) (Rz(delta0) at the standing pose): the mean
    squared relative rotation angle (rad^2). Thigh and shank move together in the world (both
    pitch through the stride, both sway, both turn), and that common motion cancels in the
    relative rotation with the true heading and adds up with the other branch, which turns
    every horizontal rotation of the shank the other way; on the simulator that decides, on
    real walks soft tissue blurs it (it disagreed with the lowest flexion on 28 of 132 Marpino
    leg-walks), so ``choose_branch`` asks it only when the flexion cannot tell."""
    qr, qr0 = relative_pair(q1, q2, zero[0], zero[1], delta, delta0)
    return float(np.mean(quat.angle_rad(quat.mul(qr, quat.conj(qr0))) ** 2))


def extension_rows(flexion_deg: np.ndarray, p2_deg: float) -> np.ndarray:
    """The rows at the knee's extension through gait, whose mean relative orientation is the zero
    where there is no standing pose: flexion within 2 deg of its 2nd percentile ``p2_deg``, else
    the 10 nearest it (a boolean mask, or indices)."""
    near = np.abs(flexion_deg - p2_deg) <= 2.0
    return near if near.any() else np.argsort(np.abs(flexion_deg - p2_deg))[:10]


def flexion_sign(p1_deg: float, p99_deg: float, p50_deg: float | None = None) -> float:
    """The sign that makes a twist series with 1st/99th percentiles p1, p99 about j1 positive
    in flexion. Against the standing pose (``p50_deg`` None): its 99th percentile exceeds minus
    its 1st (the knee flexes ~60 deg in swing and hyperextends only a few). Against a zero that
    is some posture in gait (no standing pose): its long tail, the swing, is positive: p99 - p50
    >= p50 - p1, since the knee stays near extension through stance and flexes briefly in swing
    (Vicon's knee on biomechZoo's walk: 1st percentile -1 deg, median 12-15, 99th 62-65). The
    first rule is arbitrary there; it gave 5 of 14 HuGaDB leg-walks the other sign (a median
    flexion of 41-43 deg, 14-20 below the peak)."""
    if p50_deg is not None:
        return 1.0 if p99_deg - p50_deg >= p50_deg - p1_deg else -1.0
    return 1.0 if p99_deg >= -p1_deg else -1.0


def decide_branch(span_deg, cost, margin_deg: float = KneeGates.branch_margin_deg) -> tuple[int, str]:
    """Which branch (0: delta, 1: delta + 180 deg) from each one's flexion span through gait (its
    99th minus its 1st percentile, deg) and its branch_cost. The true branch's flexion is the
    difference of the thigh's and the shank's pitch, the other's their sum; the two swing
    forward and back together, so the difference spans less (a knee's 50-65 deg; the sum
    80-100: on a planar walk it gave 2 x the truth - 22 deg). The span does not depend on
    where the zero is (a recording without a standing pose has none yet). Within
    ``margin_deg`` the smaller relative rotation decides. Returns (branch, why uncertain or "")."""
    if abs(span_deg[0] - span_deg[1]) >= margin_deg:
        return (0 if span_deg[0] < span_deg[1] else 1), ""
    b = 0 if cost[0] <= cost[1] else 1
    close = abs(cost[0] - cost[1]) <= 0.1 * max(cost[0], cost[1], 1e-12)
    why = (f"the two relative headings 180 deg apart fit about equally (the flexion spans {span_deg[0]:.0f} and "
           f"{span_deg[1]:.0f} deg)") if close else ""
    return b, why


def choose_branch(q1, q2, zero, delta, delta0, j1, margin_deg: float = KneeGates.branch_margin_deg):
    """decide_branch on paired gait orientations q1, q2 (the relative heading delta, delta0 as
    heading_offsets finds them without a branch): (flip, j1 signed for positive flexion, why
    uncertain or "")."""
    span, cost, sign = [], [], []
    for b in (0.0, np.pi):
        qr, qr0 = relative_pair(q1, q2, zero[0], zero[1], delta + b, delta0 + b)
        a = flexion_deg(qr, qr0, j1)
        a = a[np.isfinite(a)]
        p1, p99 = np.percentile(a, (1, 99)) if len(a) else (0.0, 0.0)
        span.append(float(p99 - p1))
        sign.append(flexion_sign(p1, p99))
        cost.append(float(np.mean(quat.angle_rad(quat.mul(qr, quat.conj(qr0))) ** 2)))
    b, why = decide_branch(span, cost, margin_deg)
    return bool(b), sign[b] * np.asarray(j1, dtype=np.float64), why


def heading_offsets(q1, q2, j1, j2, zero, flip: bool | None = None) -> tuple[float, float, bool]:
    """(delta during gait, delta0 at the standing pose, flip), rad: Rz(delta) R_shank j2 ~ R_thigh j1
    in the horizontal (module docstring). Both come from the same hinge axes, so the standing
    zero and the gait samples are put into one frame even when a heading changed in between
    (e.g. the online calibration converged after the standing pose). flip: whether the
    delta + 180 deg branch was taken (choose_branch); it depends only on the signs of j1 and j2,
    so a caller whose axes have not changed passes the previous one back and skips the choice."""
    z = _hangle(q1, q2, j1, j2)
    z0 = _hangle(zero[0][None], zero[1][None], j1, j2)
    if len(q1) == 0 or abs(z) == 0:
        return 0.0, 0.0, False
    d, d0 = float(np.angle(z)), float(np.angle(z0)) if abs(z0) > 0 else float(np.angle(z))
    if flip is None:  # j2's sign: both deltas flip together
        flip = choose_branch(q1, q2, zero, d, d0, j1)[0]
    if flip:
        d, d0 = d + np.pi, d0 + np.pi
    return _wrap(d), _wrap(d0), bool(flip)


def mean_quat(q: np.ndarray) -> np.ndarray:
    """Average of nearby unit quaternions (sign-aligned mean, renormalised)."""
    q = np.asarray(q, dtype=np.float64)
    q = q * np.where(np.sum(q * q[:1], 1, keepdims=True) < 0, -1.0, 1.0)
    m = q.mean(0)
    return m / np.linalg.norm(m)


def flexion_deg(q_rel: np.ndarray, q_rel0: np.ndarray, j1: np.ndarray) -> np.ndarray:
    """Knee flexion (deg) about j1 (thigh frame). q_rel0 (4,) or (n,4); j1 (3,) or (n,3)."""
    d = quat.mul(q_rel, quat.conj(q_rel0))
    j1 = np.broadcast_to(np.asarray(j1, dtype=np.float64), d[:, 1:].shape)
    a = 2.0 * np.arctan2(np.sum(d[:, 1:] * j1, 1), d[:, 0])
    a = (a + np.pi) % (2 * np.pi) - np.pi
    return np.degrees(a)


def segment_axes(j_ml: np.ndarray, acc_standing_g: np.ndarray) -> np.ndarray:
    """A segment's anatomical axes in its sensor's frame, as the columns (x anterior, y the
    flexion axis, z proximal) of a 3x3 matrix: y = j_ml (signed as orient_axis leaves it, so
    it points to the walker's left), z = the standing pose's "up" (the accelerometer's mean
    there) made orthogonal to y, x = y x z."""
    y = np.asarray(j_ml, dtype=np.float64) / np.linalg.norm(j_ml)
    up = np.asarray(acc_standing_g, dtype=np.float64)
    z = up - np.dot(up, y) * y
    z /= np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z], axis=1)


def jcs_angles_deg(q1, q2, delta, c_thigh, c_shank, side: str = "right"):
    """(flexion, ab/adduction, rotation) in deg: the joint coordinate system of Grood & Suntay
    (1983), as ISB recommends. Its axes are the thigh's flexion axis (e1, fixed in the thigh), the
    shank's long axis (e3, fixed in the shank) and their common perpendicular (e2, floating);
    the three angles are the intrinsic y-x'-z'' Cardan angles of the shank's anatomical frame in
    the thigh's (segment_axes). Signs, stated once: flexion positive (shank backward);
    adduction positive = varus (the shank's distal end toward the midline); rotation positive
    = internal (the tibia's front toward the midline). The midline is +y (left) for a right
    leg, -y for a left one, so ``side="left"`` negates adduction and rotation. q1/q2 thigh and
    shank sensor-to-ENU, delta the relative heading (rad) that brings the shank into the thigh's
    world frame (heading_offsets), c_* from segment_axes."""
    from scipy.spatial.transform import Rotation

    r1 = Rotation.from_quat(np.asarray(q1, dtype=np.float64), scalar_first=True)
    r2 = Rotation.from_quat(quat.mul(rz(delta), np.asarray(q2, dtype=np.float64)), scalar_first=True)
    thigh = r1 * Rotation.from_matrix(c_thigh)
    shank = r2 * Rotation.from_matrix(c_shank)
    flex, add, rot = np.degrees((thigh.inv() * shank).as_euler("YXZ")).T
    sign = 1.0 if side == "right" else -1.0
    return flex, sign * add, sign * rot


def orient_axis(q_rel: np.ndarray, q_rel0: np.ndarray, j1: np.ndarray) -> np.ndarray:
    """Flip j1 so that flexion is positive (the sign rule in the module docstring)."""
    a = flexion_deg(q_rel, q_rel0, j1)
    a = a[np.isfinite(a)]
    if len(a) and np.percentile(a, 99) < -np.percentile(a, 1):
        return -np.asarray(j1)
    return np.asarray(j1)


@njit(cache=True, nogil=True)
def _interp(sc, sq, c, left, q2_out):  # pragma: no cover - compiled
    m = sc.shape[0]
    for i in range(c.shape[0]):
        if m == 1:
            q2_out[i] = sq[0]
            continue
        k = min(max(left[i], 0), m - 2)
        dt = sc[k + 1] - sc[k]
        u = min(max((c[i] - sc[k]) / (dt if dt > 0 else 1.0), 0.0), 1.0)
        a0, a1, a2, a3 = sq[k, 0], sq[k, 1], sq[k, 2], sq[k, 3]
        b0, b1, b2, b3 = sq[k + 1, 0], sq[k + 1, 1], sq[k + 1, 2], sq[k + 1, 3]
        d = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
        if d < 0:
            b0, b1, b2, b3, d = -b0, -b1, -b2, -b3, -d
        th = np.arccos(min(max(d, -1.0), 1.0))
        if th < 1e-6:
            fa, fb = 1.0 - u, u
        else:
            sth = np.sin(th)
            fa, fb = np.sin((1.0 - u) * th) / sth, np.sin(u * th) / sth
        w, x, y, z = fa * a0 + fb * b0, fa * a1 + fb * b1, fa * a2 + fb * b2, fa * a3 + fb * b3
        nrm = np.sqrt(w * w + x * x + y * y + z * z)
        q2_out[i, 0], q2_out[i, 1], q2_out[i, 2], q2_out[i, 3] = w / nrm, x / nrm, y / nrm, z / nrm


@njit(cache=True, nogil=True)
def _flexion(q1, q2, z1, z2, delta, delta0, axes, out):  # pragma: no cover - compiled
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    # Rz(delta) and the zero's relative orientation r0 are worked out again only when their inputs
    # change (the state changes at a few events a session): the same products, fewer of them
    rz, rz0, c, a, r, r0, e = np.empty(4), np.empty(4), np.empty(4), np.empty(4), np.empty(4), np.empty(4), np.empty(4)
    last_d = last_d0 = np.nan
    last_z = np.full(8, np.nan)  # the zero's (z1, z2) that r0 was made of
    for i in range(q1.shape[0]):
        if np.isnan(axes[i, 0]):
            out[i] = np.nan
            continue
        # relative_pair: q_rel = conj(q1) (Rz(delta) q2), q_rel0 likewise at the standing pose
        if not delta[i] == last_d:
            h = 0.5 * delta[i]
            rz[0], rz[1], rz[2], rz[3] = np.cos(h), 0.0, 0.0, np.sin(h)
            last_d = delta[i]
        for k in range(4):
            c[k] = q1[i, k] * conj[k]
        _qmul_to(a, rz, q2[i])
        _qmul_to(r, c, a)
        same = delta0[i] == last_d0
        for k in range(4):
            same = same and z1[i, k] == last_z[k] and z2[i, k] == last_z[4 + k]
        if not same:
            h0 = 0.5 * delta0[i]
            rz0[0], rz0[1], rz0[2], rz0[3] = np.cos(h0), 0.0, 0.0, np.sin(h0)
            for k in range(4):
                c[k] = z1[i, k] * conj[k]
                last_z[k], last_z[4 + k] = z1[i, k], z2[i, k]
            _qmul_to(a, rz0, z2[i])
            _qmul_to(r0, c, a)
            last_d0 = delta0[i]
        # flexion_deg: the twist about j1 of q_rel conj(q_rel0)
        for k in range(4):
            c[k] = r0[k] * conj[k]
        _qmul_to(e, r, c)
        ang = 2.0 * np.arctan2(e[1] * axes[i, 0] + e[2] * axes[i, 1] + e[3] * axes[i, 2], e[0])
        out[i] = np.degrees((ang + np.pi) % (2 * np.pi) - np.pi)


@njit(cache=True, nogil=True)
def _unpaired(sc, sd, t, right, max_gap_s, out):  # pragma: no cover - compiled
    m = sc.shape[0]
    for q in range(t.shape[0]):
        gap = 0.0
        if m > 1:
            i = min(max(right[q], 1), m - 1)
            gap = sd[i] - sd[i - 1]
        out[q] = t[q] < sc[0] or t[q] > sc[m - 1] or gap > max_gap_s


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


# The live knee's per-sample math as compiled loops: the numpy compositions take ~30 calls per
# 30 ms live batch, which cost more than the arithmetic. tests/test_fusion_knee.py checks both.
def interp_compiled(t_s: np.ndarray, q: np.ndarray, t_query_s: np.ndarray) -> np.ndarray:
    """quat.interp (slerp of a series at query times, clamped at the ends), compiled."""
    out = np.empty((len(t_query_s), 4))
    t_s = _f64(t_s)
    left = t_s.searchsorted(t_query_s, side="right") - 1  # (the method: np.searchsorted's Python layer costs more)
    _interp(t_s, _f64(q), _f64(t_query_s), left, out)
    return out


def unpaired_compiled(shank_common_s, shank_device_s, t_s, max_gap_s: float) -> np.ndarray:
    """``unpaired``, compiled (the same booleans): its dozen numpy calls per live batch cost more
    than the comparisons."""
    sc, t = _f64(shank_common_s), _f64(t_s)
    if len(sc) == 0:
        return np.ones(len(t), bool)
    out = np.empty(len(t), bool)
    _unpaired(sc, _f64(shank_device_s), t, sc.searchsorted(t, side="right"), float(max_gap_s), out)
    return out


def flexion_compiled(q1, q2, z1, z2, delta, delta0, axes) -> np.ndarray:
    """flexion_deg of relative_pair(q1, q2, z1, z2, delta, delta0) about per-sample ``axes``
    (rows of NaN: NaN), compiled."""
    out = np.empty(len(q1))
    _flexion(_f64(q1), _f64(q2), _f64(z1), _f64(z2), _f64(delta), _f64(delta0), _f64(axes), out)
    return out
