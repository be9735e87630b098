"""The knee over a whole recording at once (``gyromag process``): one standing zero, one pair of
hinge axes and a relative heading that follows the recording, all found from every sample before
any angle is given, so each sample gets the final solution, from the first stride to the last.
Live and replay use the causal schedule in knee_schedule.py instead.

Definitions (relative heading, q_rel, the flexion twist and its sign) are knee.py's; the joint
coordinate system's are in knee.jcs_angles_deg. Quaternions are scalar-first (w, x, y, z),
sensor-to-ENU.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import knee, segment


@dataclass
class OfflineKneeSettings:
    """Parameters of the whole-recording knee (unit, default)."""

    zero_gyro_dps: float = 10.0
    """standing pose: both |w| below this (deg/s); default 10."""
    zero_rest_s: float = 0.5
    """standing pose: for this long (s); default 0.5."""
    gait_dps: float = 30.0
    """a pair is gait when either |w| exceeds this (deg/s); default 30."""
    min_gait_s: float = 5.0
    """less gait than this in the whole recording: no knee (s); default 5."""
    heading_window_s: float = 10.0
    """the relative heading is fitted in windows of this much time, centred every half window,
    and interpolated between them (s); default 10."""
    poor_hinge_dps: float = 20.0
    """a hinge residual above this is reported as a poor fit (deg/s); default 20 (good walks
    give 1-10, a knee with 5 deg varus and 10 deg tibial rotation in swing 16; a recording that
    starts mid-walk or a loose strap gives more)."""
    axis_samples: int = 6000
    """at most this many gait pairs, evenly spaced over the recording, enter the axis fit; default 6000."""
    world_axis_fit: bool = True
    """refine the gyro hinge fit's thigh axis on the orientations (segment.refine_thigh_axis); default True."""


@dataclass
class OfflineKnee:
    """The whole-recording knee at the thigh's samples; ``reason`` says why it is empty."""

    time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    flexion_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    adduction_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rotation_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reason: str = ""
    standing_s: float = float("nan")
    """thigh device time at which the standing pose (the zero) starts (s)."""
    hinge_residual_dps: float = float("nan")
    gait_s: float = 0.0
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def _standing(w1, w2, n_rest: int, st: OfflineKneeSettings):
    """Index range (a, b) of the first run of ``n_rest`` samples with both sensors still, or None."""
    still = (w1 < st.zero_gyro_dps) & (w2 < st.zero_gyro_dps)
    idx = np.arange(len(still))
    last_break = np.maximum.accumulate(np.where(~still, idx, -1))
    hit = np.flatnonzero(np.where(still, idx - last_break, 0) >= n_rest)
    if not len(hit):
        return None
    b = int(hit[0]) + 1
    return b - n_rest, b


def _headings(q1, q2, j1, j2, zero, t, moving, st: OfflineKneeSettings):
    """(delta per sample, delta0, flip): the relative heading fitted in overlapping windows of gait
    and interpolated (unwrapped) between their centres, held at the ends."""
    half = st.heading_window_s / 2
    centres, deltas = [], []
    flip = None
    d0 = 0.0
    for c in np.arange(t[0] + half, t[-1] + half, half):
        m = moving & (t >= c - half) & (t < c + half)
        if m.sum() < 10:
            continue
        d, d0, flip = knee.heading_offsets(q1[m], q2[m], j1, j2, zero, flip)
        centres.append(float(np.mean(t[m])))
        deltas.append(d)
    if not centres:
        return np.zeros(len(t)), 0.0, False
    return np.interp(t, centres, np.unwrap(deltas)), d0, bool(flip)


def whole_recording_knee(t_s, q1, q2, g1_dps, g2_dps, acc1_g, acc2_g, fs_hz: float,
                         settings: OfflineKneeSettings | None = None, side: str = "right") -> OfflineKnee:
    """The knee at every thigh sample from paired series (the shank's already at the thigh's
    times): thigh device time t_s, orientations q1/q2, gyros (deg/s), accelerometers (g)."""
    st = settings or OfflineKneeSettings()
    w1, w2 = np.linalg.norm(g1_dps, axis=1), np.linalg.norm(g2_dps, axis=1)
    moving = np.maximum(w1, w2) > st.gait_dps
    out = OfflineKnee(gait_s=float(moving.sum() / fs_hz))
    if out.gait_s < st.min_gait_s:
        out.reason = f"the recording has {out.gait_s:.1f} s of gait (at least {st.min_gait_s:g} s needed): no knee"
        return out
    rest = _standing(w1, w2, max(1, int(round(st.zero_rest_s * fs_hz))), st)
    if rest is None:
        out.reason = (f"no standing pose found (both sensors still for {st.zero_rest_s:g} s): the knee has no zero; "
                      "stand still for a moment in the recording")
        return out
    a, b = rest
    zero = (knee.mean_quat(q1[a:b]), knee.mean_quat(q2[a:b]))
    gi = np.flatnonzero(moving)
    gi = gi[np.linspace(0, len(gi) - 1, min(len(gi), st.axis_samples)).astype(np.int64)]
    fit = segment.fit_hinge_axes(g1_dps[gi], g2_dps[gi], max_samples=len(gi))
    if fit is None:
        out.reason = "too few gait samples for the flexion axis: no knee"
        return out
    j1, j2, resid = fit
    delta, delta0, _ = _headings(q1, q2, j1, j2, zero, t_s, moving, st)
    if st.world_axis_fit:
        j1 = segment.refine_thigh_axis(q1[gi], q2[gi], j1, j2, float(np.median(delta[gi])))
        delta, delta0, _ = _headings(q1, q2, j1, j2, zero, t_s, moving, st)
    z1, z2 = np.broadcast_to(zero[0], q1.shape), np.broadcast_to(zero[1], q2.shape)
    q_rel, q_rel0 = knee.relative_pair(q1[moving], q2[moving], zero[0], zero[1], delta[moving], delta0)
    j1 = knee.orient_axis(q_rel, q_rel0, j1)
    axes = np.broadcast_to(j1, (len(t_s), 3))
    d0 = np.full(len(t_s), delta0)
    out.time_s = np.asarray(t_s, dtype=np.float64)
    out.flexion_deg = knee.flexion_compiled(q1, q2, z1, z2, delta, d0, axes)
    c1 = knee.segment_axes(j1, acc1_g[a:b].mean(axis=0))
    c2 = knee.segment_axes(_aligned_shank_axis(zero, j1, j2, delta0), acc2_g[a:b].mean(axis=0))
    _, add, rot = knee.jcs_angles_deg(q1, q2, delta, c1, c2, side)
    _, add0, rot0 = knee.jcs_angles_deg(zero[0][None], zero[1][None], np.array([delta0]), c1, c2, side)
    out.adduction_deg, out.rotation_deg = add - add0[0], rot - rot0[0]
    out.standing_s, out.hinge_residual_dps = float(t_s[a]), resid
    if resid > st.poor_hinge_dps:
        out.warnings.append(f"knee: poor hinge fit (residual {resid:.1f} deg/s > {st.poor_hinge_dps:g}): "
                            "the flexion axis is uncertain (a loose strap, or a recording that starts mid-walk?)")
    return out


def _aligned_shank_axis(zero, j1, j2, delta0):
    """j2 with the sign for which, at the standing pose, it points along j1 in the world."""
    from . import quat

    a1 = quat.rotate(zero[0][None], j1[None])[0]
    a2 = quat.rotate(quat.mul(knee.rz(np.array([delta0])), zero[1][None]), j2[None])[0]
    return j2 if float(np.dot(a1, a2)) >= 0 else -j2
