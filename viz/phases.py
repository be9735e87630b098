"""A scripted session's phases, followed in the samples as they arrive (the demo's scenario).

``acquire.sim.session`` describes the phases on the scenario's true time. ``PhaseFollower``
turns each start into the thigh's device time and watches the batches' device times, so the
same samples start the same phase whatever the batching: before the batch that reaches a phase,
it returns that phase's Event (for the event log; also recorded in the session log) and, at the
standing phase, starts the knee (``Processor.start_knee``: the sensors are on the leg from then
on). A replay of that session log does the same from the recorded events (``apply_phase``).
"""
from __future__ import annotations

import numpy as np
from gyromag.acquire.events import Event

KNEE_PHASE = "standing"


class PhaseFollower:
    """``phases``: (start_s, name, text) on true time; ``sensor_id``'s clock (offset s, drift ppm)
    maps them to its device time."""

    def __init__(self, phases, sensor_id: int, clock_offset_s: float = 0.0, clock_drift_ppm: float = 0.0) -> None:
        self.phases = list(phases)
        self.log_writer = None  # a SessionLogWriter: each phase is also recorded there (replay follows it)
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
        fields = {"phase": phase.name, "text": phase.text, "sensor_id": self.sensor_id,
                  "device_time_s": float(a["device_time_s"][i])}
        if phase.name == KNEE_PHASE:
            fields["knee_start_device_s"] = t0
        ev = Event("phase", f"phase: {phase.text}", sensor_id=self.sensor_id, time_s=float(a["host_time_s"][i]),
                   device_time_s=fields["device_time_s"], fields=fields)
        if self.log_writer is not None:
            self.log_writer.write_event(0, ev.time_s, "phase", **fields)
        if processor is not None:
            apply_phase(ev, processor)
        return ev


def apply_phase(ev: Event, processor) -> None:
    """What a phase event does to the Processor (live, and replay of its session log): the
    standing phase starts the knee at its thigh device time."""
    t0 = ev.fields.get("knee_start_device_s") if ev.kind == "phase" else None
    if t0 is not None:
        processor.start_knee(float(t0))


def knee_held(events) -> bool:
    """True when ``events`` (a session log's) start the knee with a phase: the Processor must hold it until then."""
    return any(e.kind == "phase" and "knee_start_device_s" in e.fields for e in events)
