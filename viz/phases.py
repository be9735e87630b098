"""A scripted session's phases, followed in the samples as they arrive (the demo's scenario).

``acquire.sim.session`` describes the phases on the scenario's true time. ``PhaseFollower``
turns each start into the thigh's device time and watches the batches' device times, so the
same samples start the same phase whatever the batching: before the batch that reaches a phase,
it returns that phase's Event (for the event log) and, at the standing phase, starts the knee
(``Processor.start_knee``: the sensors are on the leg from then on).
"""
from __future__ import annotations

import numpy as np

from acquire.events import Event

KNEE_PHASE = "standing"


class PhaseFollower:
    """``phases``: (start_s, name, text) on true time; ``sensor_id``'s clock (offset s, drift ppm)
    maps them to its device time."""

    def __init__(self, phases, sensor_id: int, clock_offset_s: float = 0.0, clock_drift_ppm: float = 0.0) -> None:
        self.phases = list(phases)
        self.sensor_id = int(sensor_id)
        scale = 1.0 + 1e-6 * float(clock_drift_ppm)
        self.starts_device_s = [float(clock_offset_s) + scale * p.start_s for p in self.phases]
        self.next = 0
        self.current = None  # the running Phase (None before the first sample)

    @classmethod
    def of_sim(cls, sim, sensor_id: int | None = None) -> "PhaseFollower | None":
        """The follower of a SimResult with phases (None without), on its lowest sensor id (the thigh)."""
        if not getattr(sim, "phases", ()):
            return None
        sid = min(sim.sensor_ids) if sensor_id is None else sensor_id
        tr = sim.truth[sid]
        return cls(sim.phases, sid, tr.clock_offset_s, tr.clock_drift_ppm)

    def status(self) -> str:
        return "" if self.current is None else f"phase: {self.current.text}"

    def before_batch(self, samples: dict, processor=None) -> list[Event]:
        """Called with each batch ({sensor id: samples}) before it is processed: the Events of the
        phases it reaches (the knee is started on ``processor`` at the standing phase)."""
        a = samples.get(self.sensor_id)
        if a is None or len(a) == 0 or self.next >= len(self.phases):
            return []
        t_dev = a["device_time_s"]
        out = []
        while self.next < len(self.phases) and t_dev[-1] >= self.starts_device_s[self.next]:
            out.append(self._begin(self.next, a, processor))
            self.next += 1
        return out

    def _begin(self, k: int, a, processor) -> Event:
        phase, t0 = self.phases[k], self.starts_device_s[k]
        self.current = phase
        i = min(int(np.searchsorted(a["device_time_s"], t0)), len(a) - 1)  # the phase's first sample
        if phase.name == KNEE_PHASE and processor is not None:
            processor.start_knee(t0)
        return Event("phase", f"phase: {phase.text}", sensor_id=self.sensor_id, time_s=float(a["host_time_s"][i]),
                     device_time_s=float(a["device_time_s"][i]), fields={"phase": phase.name})
