"""``gyromag process``: the pipeline as an offline job over the whole recording. Live and
replay stay causal (processor.py); docs/fusion.md says which does what.

1. clocks: where a sensor has no host times (a .bin dump, vendor CSVs), the shank's clock is
   aligned to the thigh's from the motion (motion_align: an offset and, on a long recording,
   the clocks' relative drift); when that fails the knee is left out, with the reason, rather
   than written from misaligned clocks;
2. pass 1: the online pipeline (Processor) over everything gives each sensor's final
   calibration;
3. pass 2: the Processor again with that calibration applied from the first sample, so every
   orientation has the calibrated heading throughout (an unconverged sensor gets the file's
   safe stand-in: the prior or no correction, calib.result.safe_to_apply);
4. the shank paired with the thigh's samples on the common time axis (``Pairing``: the knee's
   and the OpenSim export's one time base), and the knee from pass 2's orientations over the
   whole recording (knee_offline).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from gyromag.acquire.errors import UserError
from gyromag.acquire.events import INFO, WARN, Event
from gyromag.acquire.samples import by_sensor

from .knee_offline import OfflineKnee, OfflineKneeSettings, whole_recording_knee
from .motion_align import MotionAlignment, align_from_motion
from .processor import ProcessorSettings


@dataclass
class OfflineResult:
    orient: dict  # sid -> (device_time_s, q, flags) from pass 2 (flags: orientation.FLAG_* per sample)
    knee: OfflineKnee | None  # None with fewer than two sensors
    calibrations: dict  # sid -> CalibrationResult (pass 1's, or the one given)
    events: list = field(default_factory=list)
    alignment: MotionAlignment | None = None  # set when the clocks were aligned from the motion
    heading_calibrated: dict = field(default_factory=dict)  # sid -> bool: pass 2 applied a converged calibration
    pairing: "Pairing | None" = None  # thigh and shank on the thigh's samples (None: fewer than two, or clocks not aligned)


def knee_ids(sensor_ids, thigh_id=None, shank_id=None):
    """Thigh and shank: as given, else the two lowest ids (lower = thigh), as the Processor picks."""
    ids = sorted(sensor_ids)
    th = thigh_id if thigh_id is not None else next((i for i in ids if i != shank_id), None)
    sh = shank_id if shank_id is not None else next((i for i in ids if i != th), None)
    return th, sh


def _no_host_times(per, sid) -> bool:
    return not np.isfinite(per[sid]["host_time_s"]).any()


def align_clocks(samples, th, sh, settings=None):
    """The table with host-time stand-ins from the motion when the thigh or the shank has no
    host times: the thigh's device time since its first sample, and the shank's device time
    mapped to the thigh's clock through the fitted line (MotionAlignment.to_reference_s: offset
    and drift), on the same origin (so the Processor's clock fit pairs them).
    ``settings``: motion_align.MotionAlignmentSettings (default: its defaults). Returns (table,
    alignment or None: no alignment was needed)."""
    per = by_sensor(samples)
    if th is None or sh is None or not (_no_host_times(per, th) or _no_host_times(per, sh)):
        return samples, None
    a = align_from_motion(per[th]["device_time_s"], per[th]["gyro_dps"], per[sh]["device_time_s"], per[sh]["gyro_dps"],
                          settings)
    if not a.found:
        return samples, a
    out = samples.copy()
    t0 = float(per[th]["device_time_s"][0])
    for sid, to_thigh in ((th, lambda t: t), (sh, a.to_reference_s)):
        m = out["sensor_id"] == sid
        out["host_time_s"][m] = to_thigh(out["device_time_s"][m]) - t0
    return out, a


def alignment_event(a: MotionAlignment, th, sh) -> Event:
    if a.found:
        drift = (f"drift {a.drift_ppm:+.1f} +/- {a.drift_sigma_ppm:.1f} ppm over {a.drift_windows} windows; the offset at "
                 f"sensor {th}'s device time {a.t_ref_s:.1f} s" if not a.drift_reason else f"no drift: {a.drift_reason}")
        return Event("clock-aligned", f"clocks: no host times; sensor {sh}'s clock aligned to sensor {th}'s from the "
                     f"motion: offset {a.offset_s:+.4f} s (correlation {a.peak:.2f}, confidence {a.confidence:.2f}, "
                     f"hinge residual {a.hinge_residual_dps:.1f} deg/s; {drift})", INFO)
    return Event("clock-unaligned", f"clocks: no host times and sensor {th}'s and {sh}'s clocks could not be aligned "
                 f"from the motion ({a.reason}): no knee", WARN)


def process_offline(samples, calibration=None, thigh_id=None, shank_id=None, progress=None, settings=None,
                    threads=None, side: str = "right", knee_settings: OfflineKneeSettings | None = None,
                    safe_calibration=None) -> OfflineResult:
    """The offline job (module docstring). ``safe_calibration(sid, result)``: the calibration pass 2
    applies for pass 1's result (default: calib.result.safe_to_apply with that sensor's field)."""
    from gyromag.calib.result import problem, safe_to_apply

    from .commands import process_recording

    ids = np.unique(samples["sensor_id"]).tolist()
    for sid in (thigh_id, shank_id):
        if sid is not None and sid not in ids:
            raise UserError(f"sensor {sid} is not in the input (sensors: {', '.join(map(str, ids))})")
    th, sh = knee_ids(ids, thigh_id, shank_id)
    events: list = []
    ks = knee_settings or OfflineKneeSettings()
    no_gait = _no_gait(samples, th, sh, ks)
    aligned, alignment = (samples, None) if no_gait else align_clocks(samples, th, sh)
    if alignment is not None:
        events.append(alignment_event(alignment, th, sh))
    cals = calibration
    if cals is None:  # pass 1: the online calibration over the whole recording
        _pass(progress, "pass 1/2: calibrating")
        _, _, cals, ev1 = process_recording(aligned, None, thigh_id, shank_id, progress, settings, threads, knee=False)
        events += ev1
    usable = {}
    for sid, r in cals.items():
        ok = r.converged and problem(r) is None
        usable[sid] = r if ok else (safe_calibration(sid, r) if safe_calibration else
                                    safe_to_apply(r, samples["mag_uT"][samples["sensor_id"] == sid]))
    # pass 2: every sample with the final calibration (the knee is the whole-recording one below)
    _pass(progress, "pass 2/2: orientation" if calibration is None else "orientation")
    orient, _, _, _ = process_recording(aligned, usable, thigh_id, shank_id, progress, settings, threads, knee=False)
    result = OfflineResult(orient, None, cals, events, alignment,
                           {sid: bool(r.converged and problem(r) is None) for sid, r in cals.items()})
    if th is None or sh is None or (alignment is not None and not alignment.found):
        return result
    max_gap = (settings or ProcessorSettings()).knee_max_shank_gap_s
    result.pairing = pair_shank_on_thigh(aligned, orient, th, sh, max_gap)
    result.knee = OfflineKnee(reason=no_gait) if no_gait else _knee(aligned, result.pairing, side, ks, max_gap)
    if result.knee.reason:
        events.append(Event("knee-none", f"knee: {result.knee.reason}", WARN))
    events += [Event("knee-quality", w, WARN) for w in result.knee.warnings]
    events += [Event("knee-gap", n, INFO) for n in result.knee.notes]
    return result


def _no_gait(samples, th, sh, ks: OfflineKneeSettings) -> str:
    """The reason there can be no knee for want of gait ("" when either sensor has enough)."""
    if th is None or sh is None:
        return ""
    per = by_sensor(samples)
    gait_s = []
    for sid in (th, sh):
        t = per[sid]["device_time_s"]
        fs = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 100.0
        gait_s.append(float((np.linalg.norm(per[sid]["gyro_dps"], axis=1) > ks.gait_dps).sum()) / fs)
    if max(gait_s) < ks.min_gait_s:
        return f"the recording has {max(gait_s):.1f} s of gait (at least {ks.min_gait_s:g} s needed): no knee"
    return ""


def _pass(progress, label: str) -> None:
    if progress is not None and hasattr(progress, "next_pass"):
        progress.next_pass(label)


@dataclass
class Pairing:
    """The shank on the thigh's samples: the common time axis of the clock fit (the samples' host
    times, or their stand-ins from the motion) pairs each thigh sample with the shank slerped to it."""

    thigh_id: int
    shank_id: int
    time_s: np.ndarray  # the thigh's device time
    q_thigh: np.ndarray  # (n, 4) sensor-to-ENU, scalar first
    q_shank: np.ndarray  # (n, 4) the shank's, slerped to the thigh's samples
    common_thigh_s: np.ndarray  # the thigh's samples on the common axis
    common_shank_s: np.ndarray  # the shank's samples on the common axis
    inside: np.ndarray  # bool: the shank's data covers this thigh sample (knee.unpaired; elsewhere q_shank is held or interpolated, not real)


def pair_shank_on_thigh(samples, orient, th, sh, max_gap_s: float = 0.1) -> Pairing:
    """Both sensors' orientations on the thigh's samples (Pairing); ``max_gap_s``: a longer gap
    between two shank samples (its own clock) does not cover the thigh samples in it."""
    from . import clock, knee

    per = by_sensor(samples)
    common = {}
    for sid in (th, sh):
        fit = clock.fit_clock(per[sid]["device_time_s"], per[sid]["host_time_s"])
        common[sid] = fit.to_common(per[sid]["device_time_s"])
    q2 = knee.interp_compiled(common[sh], orient[sh][1], common[th])
    inside = ~knee.unpaired(common[sh], per[sh]["device_time_s"], common[th], max_gap_s)
    return Pairing(th, sh, orient[th][0], orient[th][1], q2, common[th], common[sh], inside)


def _knee(samples, pair: Pairing, side, knee_settings, max_gap_s: float) -> OfflineKnee:
    """The whole-recording knee on the pairing's samples (the shank's gyro and acc interpolated
    onto them on the common time axis as its orientation was)."""
    per = by_sensor(samples)
    th, sh, ct, cs = pair.thigh_id, pair.shank_id, pair.common_thigh_s, pair.common_shank_s
    g2 = np.stack([np.interp(ct, cs, per[sh]["gyro_dps"][:, i].astype(np.float64)) for i in range(3)], 1)
    a2 = np.stack([np.interp(ct, cs, per[sh]["acc_g"][:, i].astype(np.float64)) for i in range(3)], 1)
    t1 = pair.time_s
    fs = 1.0 / float(np.median(np.diff(t1))) if len(t1) > 1 else 100.0
    k = whole_recording_knee(t1, pair.q_thigh, pair.q_shank, per[th]["gyro_dps"].astype(np.float64), g2,
                             per[th]["acc_g"].astype(np.float64), a2, fs, knee_settings, side)
    gap = ~pair.inside
    if len(k.time_s) and gap.any():  # no shank there: no knee (never an interpolated or held shank)
        for a in (k.flexion_deg, k.adduction_deg, k.rotation_deg):
            a[gap] = np.nan
        k.notes.append(f"knee: {int(gap.sum())} thigh sample(s) have no value: the shank's data does not cover "
                       f"them ({float(np.mean(gap)) * 100:.2f} % of the recording: its ends, or gaps over "
                       f"{max_gap_s:g} s)")
    return k
