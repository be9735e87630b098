"""Fault injection on the frame list: a pure function, seeded, that reports what it did.

Faults (each independent, all off by default):
- ``garbage``: probability per sample frame that a burst of 1..``garbage_max`` random bytes is
  inserted just before it (bytes uniform 0-255, so they may contain false sync pairs);
- ``bitflip``: probability per sample frame that one random bit of it (any byte, sync and CRC
  included) is flipped; CRC-16 detects every single-bit error, so the frame is lost;
- ``drop``: probability per sample frame that it is not sent at all;
- ``disconnect_at_s`` / ``disconnect_s``: the link goes down at that true time for that long;
  every frame (samples, info, garbage) emitted in [at, at + duration) is lost. The device keeps
  sampling, so seq and device time jump across the gap.
Info frames are never dropped, flipped or preceded by garbage (only the disconnect removes them).

Spec string (CLI ``--faults``): comma-separated key=value, e.g.
``garbage=0.01,bitflip=0.002,drop=0.001,disconnect=20+3,seed=1`` (disconnect=AT+DURATION in s).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ..errors import UserError


@dataclass
class FaultSpec:
    """What to break. Rates are probabilities per sample frame."""

    garbage: float = 0.0  #: probability of a garbage burst before a sample frame
    garbage_max: int = 16  #: longest garbage burst, bytes
    bitflip: float = 0.0  #: probability of one flipped bit in a sample frame
    drop: float = 0.0  #: probability of dropping a sample frame
    disconnect_at_s: float | None = None  #: true time the link goes down, s (None: never)
    disconnect_s: float = 2.0  #: how long the link stays down, s
    seed: int = 0  #: seed of the fault pattern (independent of the scenario seed)

    @property
    def any(self) -> bool:
        return bool(self.garbage or self.bitflip or self.drop or self.disconnect_at_s is not None)


@dataclass
class FaultReport:
    """What apply_faults did (compare with the decoder's counters)."""

    sample_frames_in: int = 0  #: sample frames offered
    dropped: int = 0  #: sample frames removed by ``drop``
    bitflipped: int = 0  #: sample frames with one bit flipped (sent, but corrupt)
    garbage_bursts: int = 0
    garbage_bytes: int = 0
    disconnect_lost_samples: int = 0  #: sample frames lost while disconnected
    disconnect_lost_info: int = 0  #: info frames lost while disconnected
    delivered_intact: int = 0  #: sample frames that reach the wire unharmed
    #: per sensor id: seqs (unwrapped) of sample frames that do not arrive intact (dropped, flipped, disconnect)
    lost_seq: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "lost_seq"}
        d["lost_per_sensor"] = {int(k): int(len(v)) for k, v in self.lost_seq.items()}
        return d


def parse_faults(text: str | None) -> FaultSpec:
    """Parse a ``--faults`` spec string (see the module docstring); '' or None means no faults."""
    spec = FaultSpec()
    if not text:
        return spec
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        key, eq, val = item.partition("=")
        key = key.strip().replace("-", "_")
        try:
            if not eq:
                raise ValueError
            if key == "disconnect":
                at, _, dur = val.partition("+")
                spec.disconnect_at_s = float(at)
                if dur:
                    spec.disconnect_s = float(dur)
            elif key in ("garbage", "bitflip", "drop"):
                p = float(val)
                if not 0.0 <= p <= 1.0:
                    raise ValueError
                setattr(spec, key, p)
            elif key in ("garbage_max", "seed"):
                setattr(spec, key, int(val))
            else:
                raise KeyError
        except KeyError:
            raise UserError(f"unknown fault {key!r} in --faults; use garbage=P,bitflip=P,drop=P,"
                            f"disconnect=AT+DURATION,garbage_max=N,seed=N") from None
        except ValueError:
            raise UserError(f"bad fault value {item!r}; rates are 0..1, disconnect=AT+DURATION in seconds") from None
    if spec.garbage_max < 1 or spec.disconnect_s <= 0:
        raise UserError("garbage_max must be >= 1 and the disconnect duration > 0 s")
    return spec


@dataclass
class FaultPlan:
    """The faulted frame list, ready to be laid out as bytes (see stream.py)."""

    keep: np.ndarray  #: (n,) bool: sample frame i is sent
    frames: np.ndarray  #: (n,31) uint8 sample frames, bit flips applied
    garbage_len: np.ndarray  #: (n,) int: garbage bytes before sample frame i (0 if none or not sent)
    garbage: np.ndarray  #: (sum garbage_len,) uint8, in order
    report: FaultReport


def apply_faults(frames: np.ndarray, t_s: np.ndarray, sensor_id: np.ndarray, seq: np.ndarray,
                 spec: FaultSpec) -> FaultPlan:
    """Apply ``spec`` to n sample frames ((n,31) uint8, emission times t_s (n,), their sensor ids
    and unwrapped seqs). Pure: the input is not modified; same inputs give the same plan."""
    n = frames.shape[0]
    rng = np.random.default_rng(np.random.SeedSequence([int(spec.seed) & 0xFFFFFFFF, 0xFA017]))
    # draw every random number up front, so each fault's pattern does not depend on the others' rates
    u_drop, u_flip, u_garb = rng.random(n), rng.random(n), rng.random(n)
    flip_bit = rng.integers(0, frames.shape[1] * 8, n)
    glen = rng.integers(1, spec.garbage_max + 1, n)
    rep = FaultReport(sample_frames_in=n)

    down = np.zeros(n, dtype=bool)
    if spec.disconnect_at_s is not None:
        down = (t_s >= spec.disconnect_at_s) & (t_s < spec.disconnect_at_s + spec.disconnect_s)
    dropped = (u_drop < spec.drop) & ~down
    keep = ~down & ~dropped
    flipped = (u_flip < spec.bitflip) & keep
    out = frames.copy()
    rows = np.flatnonzero(flipped)
    out[rows, flip_bit[rows] // 8] ^= (1 << (flip_bit[rows] % 8)).astype(np.uint8)
    garbage_len = np.where((u_garb < spec.garbage) & keep, glen, 0)
    garbage = rng.integers(0, 256, int(garbage_len.sum()), dtype=np.uint8)

    rep.dropped = int(dropped.sum())
    rep.bitflipped = int(flipped.sum())
    rep.garbage_bursts = int((garbage_len > 0).sum())
    rep.garbage_bytes = int(garbage_len.sum())
    rep.disconnect_lost_samples = int(down.sum())
    lost = down | dropped | flipped
    rep.delivered_intact = int(n - lost.sum())
    rep.lost_seq = {int(s): seq[lost & (sensor_id == s)].copy() for s in np.unique(sensor_id)}
    return FaultPlan(keep, out, garbage_len, garbage, rep)
