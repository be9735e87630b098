"""Time lost to an unplug beyond the outage itself: the synthetic device (a real pty) unplugs for
--outage seconds (its --faults disconnect), the real ReaderThread reopens the port with its
backoff, and the decoder counts the frames that never arrived.

    .venv/bin/python benchmarks/bench_reconnect.py [--outage 2] [--runs 3] [--old]

--old uses the backoff gyromag had before (0.1 s doubling to 2 s, no fast phase) for comparison.
"""
from __future__ import annotations

import argparse
import time

from gyromag.acquire.decoder import FrameDecoder
from gyromag.acquire.reader import DecodingProtocol, ReaderSettings, ReaderThread
from gyromag.acquire.sim import scenarios
from gyromag.acquire.sim.device import DeviceSettings, SyntheticDevice
from gyromag.acquire.sim.faults import FaultSpec


def one_run(outage_s: float, settings: ReaderSettings, seed: int) -> tuple[float, float]:
    """(lost s, outage s) for one unplug of ``outage_s`` at 2 s into a 1 kHz static scenario."""
    at_s = 2.0
    sim = scenarios.generate("static", seed=seed, fs_hz=1000, duration_s=at_s + outage_s + 3.0)
    dev = SyntheticDevice(sim, FaultSpec(disconnect_at_s=at_s, disconnect_s=outage_s), DeviceSettings(linger_s=1.0))
    dec = FrameDecoder()
    dev.start()
    r = ReaderThread(dev.port_path, DecodingProtocol(dec), settings)
    r.start()
    dev.wait(60)
    time.sleep(0.3)
    r.stop()
    dev.stop()
    n_sensors = len(sim.sensor_ids)
    lost_s = dec.counters.gaps / n_sensors / sim.fs_hz
    return lost_s, outage_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--outage", type=float, default=2.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--old", action="store_true", help="the old backoff (0.1 s doubling to 2 s)")
    a = ap.parse_args()
    settings = ReaderSettings(backoff_initial_s=0.1, fast_retry_for_s=0.0) if a.old else ReaderSettings()
    for k in range(a.runs):
        lost, outage = one_run(a.outage, settings, k)
        print(f"run {k}: outage {outage:.2f} s, data lost {lost:.3f} s, beyond the outage {lost - outage:+.3f} s",
              flush=True)


if __name__ == "__main__":
    main()
