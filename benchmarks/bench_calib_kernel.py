"""CPU cost of the production calibrator's compiled loop alone (``production_core.update``: the gyro
paired with each field sample, then ``run``), as the live Processor drives it: the 40 s synthetic
walk at 1 kHz, both sensors, raw field, fed in 30-sample batches through
``ProductionCalibrator.update`` (only the time of its call of the compiled ``update``, which it
makes without numba's dispatch, counted).

Prints us of this thread's CPU per sample (best of ``--repeats``, a fresh calibrator each run),
the stage reached, and a sha256 digest of every output (the unit field and the final state
record) of the timed run plus the jig data with the diagonal and the full model, so a change
can be checked to leave the numbers bit-identical.

Run: .venv/bin/python benchmarks/bench_calib_kernel.py [--repeats 7] [--duration 40]
"""
from __future__ import annotations

import hashlib
import time

import numpy as np
from best_of import best_of, figures, timing_parser
from gyromag.acquire.sim import scenarios
from gyromag.calib import CalibratorSettings, jigsim
from gyromag.calib import production as prod

FS_HZ = 1000.0
_cpu = [0.0]


def _timed(kernel):
    """``kernel`` with this thread's CPU time in it added to _cpu."""
    def run(*args):
        c0 = time.thread_time()
        r = kernel(*args)
        _cpu[0] += time.thread_time() - c0
        return r
    return run


def walk(duration_s: float) -> list[tuple]:
    """Per sensor (t_s, gyro_dps, mag_uT) of the walk."""
    sim = scenarios.generate("walk", seed=0, fs_hz=FS_HZ, duration_s=duration_s)
    out = []
    for sid in np.unique(sim.samples["sensor_id"]):
        r = sim.samples[sim.samples["sensor_id"] == sid]
        out.append(tuple(np.ascontiguousarray(r[k]) for k in ("device_time_s", "gyro_dps", "mag_uT")))
    return out


def calibrate(data: list[tuple], fs_hz: float, chunk: int, settings=None) -> tuple[float, list]:
    """(CPU s inside production_core.update, per sensor (unit field, final state, stage))."""
    _cpu[0] = 0.0
    res = []
    for t, g, m in data:
        cal = prod.ProductionCalibrator(fs_hz, settings=settings)
        cal._pick_kernels()
        cal._update = _timed(cal._update)  # the compiled update, as the calibrator calls it
        outs = [cal.update(t[a:a + chunk], g[a:a + chunk], m[a:a + chunk]) for a in range(0, len(t), chunk)]
        res.append((np.concatenate(outs), cal._state_arg.copy(), int(cal.state.stage)))
    return _cpu[0], res


def digest(res) -> str:
    h = hashlib.sha256()
    for out, state, _stage in res:
        h.update(out.tobytes() + state.tobytes())
    return h.hexdigest()


def main() -> None:
    ap = timing_parser(__doc__, 7, chunk=True)
    a = ap.parse_args()
    data = walk(a.duration)
    calibrate([tuple(x[:200] for x in d) for d in data], FS_HZ, a.chunk)  # compile or load the caches
    n = sum(len(d[0]) for d in data)
    stages = []

    def once():
        cpu, res = calibrate(data, FS_HZ, a.chunk)
        stages[:] = [r[2] for r in res]
        return cpu, digest(res)

    times, dig = best_of(once, a.repeats)
    per = [1e6 * t / n for t in times]
    print(f"{len(data)} sensors x {a.duration:g} s x {FS_HZ:.0f} Hz = {n} samples in {a.chunk}-sample calls "
          f"(final stages {stages}: 0 coarse, 1 EKF)")
    print(f"production_core.update: {figures(per, 'us/sample')}")
    print(f"= {100 * min(per) * 1e-6 * 2 * FS_HZ:.2f} % of one core for 2 sensors x {FS_HZ:.0f} Hz")
    print("digest " + dig)
    jig = jigsim.jig_site("jig-park")
    jd = [(jig.t_s, jig.gyro_dps, jig.mag_uT)]
    other = calibrate(jd, jig.fs_hz, a.chunk)[1] + calibrate(jd, jig.fs_hz, a.chunk, CalibratorSettings(model="full"))[1]
    print(f"digest of the jig data, diagonal and full model (final stages {[r[2] for r in other]}) " + digest(other))


if __name__ == "__main__":
    main()
