"""The knee over a whole recording at once (``gyromag process``): one standing zero, one pair of
hinge axes and a relative heading that follows the recording, all found from every sample before
any angle is given, so each sample gets the final solution, from the first stride to the last.
Live and replay use the causal schedule in knee_schedule.py instead.

The recording is read as chunks of paired rows (fusion/pairing.py PAIR_DTYPE, in a
fusion/spill.Spill), several times over, so memory is one chunk and a heading window, whatever
the recording's length: ``solve`` finds the solution (KneeSolution) in five passes (gait and
the standing pose; the axis fit's rows; the headings; the axis refined and the headings again;
the relative heading's branch and the flexion's sign), and ``KneeSolution.angles`` gives any
chunk's angles from it. Without a standing pose the zero is the knee's extension through gait.
The solution is checked (knee.check_solution: the hinge's fit, the flexion's direction, its
range and zero), and what is uncertain is a warning, each threshold set on real walks
(knee.KneeGates).

Definitions (relative heading, q_rel, the flexion twist and its sign) are knee.py's; the joint
coordinate system's are in knee.jcs_angles_deg. Quaternions are scalar-first (w, x, y, z),
sensor-to-ENU.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import knee, quat, segment
from .spill import Spill

_HIST_STEP_DEG = 0.01  # the flexion's percentiles for its sign, from a histogram of this bin width


@dataclass
class OfflineKneeSettings(knee.KneeGates):
    """Parameters of the whole-recording knee (unit, default); the checks both knees make are
    knee.KneeGates'."""

    min_gait_s: float = 3.0
    """less gait than this in the whole recording: no knee (s); default 3 (3 strides: 5 m walks of
    elderly walkers in Marpino's dataset have 4.8-7 s of it)."""
    heading_window_s: float = 10.0
    """the relative heading is fitted in windows of this much time, centred every half window,
    and interpolated between them (s); default 10."""
    axis_samples: int = 6000
    """at most this many gait pairs, evenly spaced over the recording, enter the axis fit; default 6000."""
    world_axis_rounds: int = 2
    """rounds of refining the gyro hinge fit's axes on the orientations (segment.refine_axes), each
    with the relative heading refitted on the axes before it; 0: the gyro fit alone; default 2."""
    moving_start_settle_s: float = 10.0
    """a recording without a standing pose starts moving, and the orientation filters' tilt takes
    this long to settle from a first sample in motion, so the axis fit and the zero use none of
    its first this many seconds (s); default 10 (the simulated walk started 9 s into walking:
    thigh tilt error 30 deg at the start, 6 after 8 s, 1-3 after 14)."""
    min_late_rows: int = 100
    """... unless fewer than this many gait rows come after them (then all are used); default 100."""


@dataclass
class OfflineKnee:
    """The whole-recording knee at the thigh's samples; ``reason`` says why it is empty."""

    time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    knee_flexion_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))  # knee.csv's column names
    knee_adduction_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    knee_rotation_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reason: str = ""
    standing_s: float = float("nan")
    """thigh device time at which the standing pose (the zero) starts (s)."""
    hinge_residual_dps: float = float("nan")
    hinge_ratio: float = float("nan")
    """segment.relative_hinge_residual of the axis fit (unitless; a real knee's 0.3-0.7)."""
    peak_flexion_deg: float = float("nan")
    """the flexion's 99th percentile over gait (deg)."""
    low_flexion_deg: float = float("nan")
    """the flexion's 1st percentile over gait (deg)."""
    gait_s: float = 0.0
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    solution: "KneeSolution | None" = None
    """the angles of any paired rows (None when there is no knee)."""



@dataclass
class KneeSolution:
    """The whole recording's knee: its zero, axes and relative heading (knee.py's definitions)."""

    zero: tuple  # (thigh, shank) orientation at the standing pose, (4,) each
    j1: np.ndarray  # the flexion axis in the thigh's frame, signed for positive flexion
    j2: np.ndarray
    centres_s: np.ndarray  # the heading windows' mean thigh device time
    delta_rad: np.ndarray  # the relative heading at those, unwrapped
    delta0_rad: float  # the relative heading at the standing pose
    c1: np.ndarray  # anatomical axes (knee.segment_axes) of the thigh
    c2: np.ndarray
    add0_deg: float = 0.0  # ab/adduction and rotation at the standing pose (the zero)
    rot0_deg: float = 0.0
    side: str = "right"

    def delta(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(t_s, self.centres_s, self.delta_rad) if len(self.centres_s) else np.zeros(len(t_s))

    def angles(self, rows: np.ndarray):
        """(flexion, adduction, rotation) in deg at PAIR_DTYPE rows, NaN where the shank is not there."""
        n = len(rows)
        q1, q2, d = rows["q1"], rows["q2"], self.delta(rows["t_s"])
        z1, z2 = np.broadcast_to(self.zero[0], (n, 4)), np.broadcast_to(self.zero[1], (n, 4))
        flex = knee.flexion_compiled(q1, q2, z1, z2, d, np.full(n, self.delta0_rad), np.broadcast_to(self.j1, (n, 3)))
        _, add, rot = knee.jcs_angles_deg(q1, q2, d, self.c1, self.c2, self.side)
        out = (flex, add - self.add0_deg, rot - self.rot0_deg)
        for a in out:
            a[~rows["inside"]] = np.nan  # no shank there: no knee (never an interpolated or held shank)
        return out


def _rates(rows) -> tuple[np.ndarray, np.ndarray]:
    """|w| of the thigh and of the shank (deg/s) at paired rows."""
    return np.linalg.norm(rows["g1_dps"], axis=1), np.linalg.norm(rows["g2_dps"], axis=1)


def _moving(rows, st: OfflineKneeSettings) -> np.ndarray:
    """Gait rows: either |w| above gait_dps, with the shank there (not in a gap or past its end)."""
    w1, w2 = _rates(rows)
    return (np.maximum(w1, w2) > st.gait_dps) & rows["inside"]


def _survey(paired: Spill, n_rest: int, st: OfflineKneeSettings, rows: int):
    """Pass 1: (gait samples, the first run of ``n_rest`` still samples (a, b) or None)."""
    n_moving, run, rest = 0, 0, None
    for i0, r in paired.chunks(rows):
        w1, w2 = _rates(r)
        n_moving += int(np.count_nonzero((np.maximum(w1, w2) > st.gait_dps) & r["inside"]))  # _moving
        if rest is not None:
            continue
        still = (w1 < st.zero_gyro_dps) & (w2 < st.zero_gyro_dps)
        idx = np.arange(len(r))
        last_break = np.maximum.accumulate(np.where(~still, idx, -1 - run))  # the run so far counts on
        length = np.where(still, idx - last_break, 0)
        hit = np.flatnonzero(length >= n_rest)
        if len(hit):
            b = i0 + int(hit[0]) + 1
            rest = (b - n_rest, b)
        run = int(length[-1]) if len(length) else run
    return n_moving, rest


def _gait_rows(paired: Spill, n_moving: int, st: OfflineKneeSettings, rows: int) -> np.ndarray:
    """Pass 2: at most ``axis_samples`` gait rows, evenly spaced over the recording's gait."""
    want = np.linspace(0, n_moving - 1, min(n_moving, st.axis_samples)).astype(np.int64)
    out, seen = [], 0
    for _, r in paired.chunks(rows):
        m = np.flatnonzero(_moving(r, st))
        k = want[(want >= seen) & (want < seen + len(m))] - seen
        out.append(r[m[k]])
        seen += len(m)
    return np.concatenate(out) if out else np.zeros(0, paired.dtype)


def _headings(paired: Spill, j1, j2, zero, st: OfflineKneeSettings, rows: int):
    """(centres, deltas unwrapped, delta0): the relative heading fitted in overlapping windows
    of gait (Rz(delta) R_shank j2 along R_thigh j1, the branch not yet chosen), read forwards
    with one window's gait rows held."""
    t_first, t_last = float(paired.read(0, 1)["t_s"][0]), float(paired.read(paired.n - 1, paired.n)["t_s"][0])
    half = st.heading_window_s / 2
    grid = np.arange(t_first + half, t_last + half, half)
    centres, deltas, buf, k = [], [], [], 0
    state = {"d0": 0.0}

    def window(c):
        b = np.concatenate(buf) if len(buf) > 1 else buf[0]
        m = (b["t_s"] >= c - half) & (b["t_s"] < c + half)
        if m.sum() >= 10:  # without a branch: the whole recording's flexion chooses it (_branch_and_sign)
            d, state["d0"], _ = knee.heading_offsets(b["q1"][m], b["q2"][m], j1, j2, zero, False)
            centres.append(float(np.mean(b["t_s"][m])))
            deltas.append(d)
        keep = b[b["t_s"] >= c]  # the next window starts at c (windows every half window)
        buf[:] = [keep]

    seen = -np.inf
    for _, r in paired.chunks(rows):
        buf.append(r[_moving(r, st)][["t_s", "q1", "q2"]])
        seen = float(r["t_s"][-1])
        while k < len(grid) and seen >= grid[k] + half:
            window(grid[k])
            k += 1
    for c in grid[k:]:
        window(c)
    if not centres:
        return np.zeros(0), np.zeros(0), 0.0
    return np.array(centres), np.unwrap(deltas), float(state["d0"])


def _percentiles(hist: np.ndarray, qs) -> list[float]:
    """np.percentile's values within a bin, from a histogram of _HIST_STEP_DEG bins over -180..180."""
    c = np.cumsum(hist)
    return [float(-180.0 + (np.searchsorted(c, q / 100.0 * (c[-1] - 1), side="right") + 0.5) * _HIST_STEP_DEG)
            for q in qs]


def _branch_and_sign(paired: Spill, sol: KneeSolution, st: OfflineKneeSettings, rows: int, standing: bool = True):
    """knee.decide_branch over every gait row: the relative heading's branch (delta or delta +
    180 deg) and j1's sign for positive flexion, written into ``sol``; returns (why the branch is
    uncertain or "", the flexion's 1st, 2nd and 99th percentiles over gait in deg). Hand-written
    percentiles: exact ones need every value, a 0.01 deg histogram keeps memory flat."""
    nb = int(round(360.0 / _HIST_STEP_DEG))
    hist = [np.zeros(nb, np.int64), np.zeros(nb, np.int64)]
    cost = [0.0, 0.0]
    for _, r in paired.chunks(rows):
        r = r[_moving(r, st)]
        d = sol.delta(r["t_s"])
        for b in (0, 1):
            qr, qr0 = knee.relative_pair(r["q1"], r["q2"], sol.zero[0], sol.zero[1], d + b * np.pi,
                                         sol.delta0_rad + b * np.pi)
            a = knee.flexion_deg(qr, qr0, sol.j1)
            a = a[np.isfinite(a)]
            hist[b] += np.bincount(np.clip(((a + 180.0) / _HIST_STEP_DEG).astype(np.int64), 0, nb - 1), minlength=nb)
            cost[b] += float(np.sum(quat.angle_rad(quat.mul(qr, quat.conj(qr0))) ** 2))
    if hist[0].sum() == 0:
        return "", (np.nan, np.nan, np.nan)
    signs, span = [], []
    for h in hist:
        p1, p50, p99 = _percentiles(h, (1, 50, 99))
        signs.append(knee.flexion_sign(p1, p99, None if standing else p50))  # without one: the zero is a gait row
        span.append(p99 - p1)
    b, why = knee.decide_branch(span, cost, st.branch_margin_deg)
    sol.delta_rad, sol.delta0_rad = sol.delta_rad + b * np.pi, sol.delta0_rad + b * np.pi
    sol.j1 = signs[b] * sol.j1
    p = _percentiles(hist[b] if signs[b] > 0 else hist[b][::-1], (1, 2, 99))  # the signed flexion's
    return why, tuple(p)


def _gate(out: OfflineKnee, paired: Spill, fs_hz: float, st: OfflineKneeSettings, rows: int):
    """Pass 1 and the reasons for no knee: (the standing pose's rows or None, gait rows), or
    (None, -1) with out.reason set."""
    n_moving, rest = _survey(paired, max(1, int(round(st.zero_rest_s * fs_hz))), st, rows)
    out.gait_s = float(n_moving / fs_hz)
    if out.gait_s < st.min_gait_s:
        out.reason = f"the recording has {out.gait_s:.1f} s of gait (at least {st.min_gait_s:g} s needed): no knee"
        return None, -1
    if rest is None:
        out.warnings.append(f"knee: no standing pose (both sensors still for {st.zero_rest_s:g} s): the zero is the "
                            "knee's most extended posture during gait instead (about each heel strike), not a measured "
                            "straight stance; stand still for a moment in the recording for a true zero")
        return None, n_moving
    out.standing_s = float(paired.read(rest[0], rest[0] + 1)["t_s"][0])
    return paired.read(*rest), n_moving


def solve(paired: Spill, fs_hz: float, settings: OfflineKneeSettings | None = None, side: str = "right",
          rows: int = 1 << 16) -> OfflineKnee:
    """The whole-recording knee of paired rows (the shank's already at the thigh's times); the
    OfflineKnee's ``solution`` gives the angles of any rows, ``reason`` says why there is none,
    ``warnings`` what is uncertain about it."""
    st = settings or OfflineKneeSettings()
    out = OfflineKnee()
    stand, n_moving = _gate(out, paired, fs_hz, st, rows)
    if n_moving < 0:
        return out
    g = _gait_rows(paired, n_moving, st, rows)
    if stand is None:  # the filters' tilt settles in the first seconds of a recording that starts moving
        t0 = float(paired.read(0, 1)["t_s"][0])
        late = g["t_s"] >= t0 + st.moving_start_settle_s
        g = g[late] if np.count_nonzero(late) >= st.min_late_rows else g
    up = (stand["a1_g"].mean(axis=0), stand["a2_g"].mean(axis=0)) if stand is not None else \
        (g["a1_g"].mean(axis=0), g["a2_g"].mean(axis=0))  # each segment's long axis (segment.fit_hinge_axes)
    fit = segment.fit_hinge_axes(g["g1_dps"], g["g2_dps"], max_samples=len(g), up1=up[0], up2=up[1])
    if fit is None:
        out.reason = "too few gait samples for the flexion axis: no knee"
        return out
    j1, j2, resid = fit
    out.hinge_residual_dps = resid
    out.hinge_ratio = segment.relative_hinge_residual(g["g1_dps"], g["g2_dps"], j1, j2)
    if out.hinge_ratio > st.no_hinge_ratio:
        out.reason = (f"the thigh's and shank's rotations do not fit one knee (relative hinge residual "
                      f"{out.hinge_ratio:.2f}, a knee's 0.3-0.7): are both sensors on one leg, above and below the "
                      "knee, and their clocks paired? no knee")
        return out
    zero = (knee.mean_quat(stand["q1"]), knee.mean_quat(stand["q2"])) if stand is not None else (g["q1"][0], g["q2"][0])
    centres, deltas, delta0 = _headings(paired, j1, j2, zero, st, rows)
    for _ in range(st.world_axis_rounds):  # the headings follow the axes, and the axes the headings
        d_g = np.interp(g["t_s"], centres, deltas) if len(centres) else np.zeros(len(g))
        j1, j2 = segment.refine_axes(g["q1"], g["q2"], j1, j2, d_g)
        centres, deltas, delta0 = _headings(paired, j1, j2, zero, st, rows)
    sol = KneeSolution(zero, j1, j2, centres, deltas, delta0, np.eye(3), np.eye(3), side=side)
    uncertain, (p1, p2, p99) = _branch_and_sign(paired, sol, st, rows, standing=stand is not None)
    if stand is None:  # the zero at the knee's extension through gait, and the angles from it
        _zero_at_extension(sol, g, p2)
        p1, p99 = p1 - p2, p99 - p2
    lo, hi = st.possible_flexion_deg
    if not (lo <= p1 and p99 <= hi):
        out.reason = (f"the thigh's and shank's relative rotation is no knee's (its flexion would span {p1:.0f} to "
                      f"{p99:.0f} deg): are both sensors on one leg, above and below the knee? no knee")
        return out
    if out.hinge_ratio > st.poor_hinge_ratio and not st.peak_flexion_deg[0] <= p99 <= st.peak_flexion_deg[1]:
        # two signs at once, each a warning alone: a hinge no real knee fits this poorly (real walks
        # 0.33-0.70) and a peak no walk reaches; an unrelated shank's span depends on the filter's
        # tilt (-7..154 deg with the EKF, within -60..150 with offline VQF), this on neither
        out.reason = (f"the thigh's and shank's rotations fit a hinge poorly (relative residual {out.hinge_ratio:.2f}; "
                      f"a knee's 0.3-0.7) and the flexion would peak at {p99:.0f} deg: this relative rotation is no "
                      "knee's; are both sensors on one leg, above and below the knee? no knee")
        return out
    j2c = _aligned_shank_axis(sol.zero, sol.j1, j2, sol.delta0_rad)
    sol.c1, sol.c2 = knee.segment_axes(sol.j1, up[0]), knee.segment_axes(j2c, up[1])
    _, add0, rot0 = knee.jcs_angles_deg(sol.zero[0][None], sol.zero[1][None], np.array([sol.delta0_rad]), sol.c1,
                                        sol.c2, side)
    sol.add0_deg, sol.rot0_deg = float(add0[0]), float(rot0[0])
    out.solution = sol
    out.peak_flexion_deg, out.low_flexion_deg = p99, p1
    out.warnings += list(knee.check_solution(st, out.hinge_ratio, p99, p1, uncertain).values())
    return out


def _zero_at_extension(sol: KneeSolution, g: np.ndarray, p2_deg: float) -> None:
    """No standing pose: the zero becomes the knee's most extended posture through gait, the mean
    relative orientation of the gait rows ``g`` whose flexion is within 2 deg of its 2nd
    percentile ``p2_deg`` (written as a zero pair (identity, q_rel0), delta0 0)."""
    flex, _, _ = sol.angles(_inside(g))
    d = sol.delta(g["t_s"])
    near = knee.extension_rows(flex, p2_deg)
    q_rel = knee.relative(g["q1"][near], quat.mul(knee.rz(d[near]), g["q2"][near]))
    sol.zero = (np.array([1.0, 0.0, 0.0, 0.0]), knee.mean_quat(q_rel))
    sol.delta0_rad = 0.0


def _inside(rows: np.ndarray) -> np.ndarray:
    out = rows.copy()
    out["inside"] = True
    return out


def _aligned_shank_axis(zero, j1, j2, delta0):
    """j2 with the sign for which, at the standing pose, it points along j1 in the world."""
    a1 = quat.rotate(zero[0][None], j1[None])[0]
    a2 = quat.rotate(quat.mul(knee.rz(np.array([delta0])), zero[1][None]), j2[None])[0]
    return j2 if float(np.dot(a1, a2)) >= 0 else -j2
