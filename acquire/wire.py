"""gyromag wire format v1: constants and the encoder (the decoder is in ``decoder.py``).

The spec is docs/frame-format.md (copied from the shared spec); this module is its only
encoding. The synthetic device and the tests use it, so product and tests share one definition.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .crc import crc16, crc16_rows

SYNC = b"\xaa\x55"
TYPE_SAMPLE = 0x01
TYPE_INFO = 0x02
N_SAMPLE = 26  # bytes from type to end of payload
N_INFO = 20
N_MIN = 8  # type + id + seq + time, empty payload
N_MAX = 64
SAMPLE_FRAME_BYTES = N_SAMPLE + 5  # 31
INFO_FRAME_BYTES = N_INFO + 5  # 25


@dataclass(frozen=True)
class Scales:
    """Raw-to-physical scales carried by an info frame (defaults until one arrives)."""

    acc_lsb_per_g: int = 2048
    gyro_lsb_per_dps_x10: int = 164  # 16.4 LSB per deg/s
    mag_nT_per_lsb: int = 150  # 0.15 uT per LSB

    # counts -> physical values; the decoder uses exactly these formulas (integer scale fields, one rounding)
    def acc_g(self, counts):
        return np.divide(counts, self.acc_lsb_per_g)

    def gyro_dps(self, counts):
        return np.divide(np.multiply(counts, 10.0), self.gyro_lsb_per_dps_x10)

    def mag_uT(self, counts):
        return np.divide(np.multiply(counts, float(self.mag_nT_per_lsb)), 1000.0)

    @property
    def acc_g_per_lsb(self) -> float:
        return 1.0 / self.acc_lsb_per_g

    @property
    def gyro_dps_per_lsb(self) -> float:
        return 10.0 / self.gyro_lsb_per_dps_x10

    @property
    def mag_uT_per_lsb(self) -> float:
        return self.mag_nT_per_lsb / 1000.0


DEFAULT_SCALES = Scales()


@dataclass(frozen=True)
class DeviceInfo:
    """Payload of an info frame (type 0x02)."""

    sample_rate_hz: int = 100
    scales: Scales = DEFAULT_SCALES
    firmware: tuple[int, int, int] = (1, 0, 0)

    def to_json(self) -> dict:
        return {
            "sample_rate_hz": self.sample_rate_hz,
            "acc_lsb_per_g": self.scales.acc_lsb_per_g,
            "gyro_lsb_per_dps_x10": self.scales.gyro_lsb_per_dps_x10,
            "mag_nT_per_lsb": self.scales.mag_nT_per_lsb,
            "firmware": ".".join(map(str, self.firmware)),
        }


def quantise(values: np.ndarray, per_lsb: float) -> np.ndarray:
    """Physical values -> int16 counts (rounded, saturated at the int16 range)."""
    return np.clip(np.rint(np.asarray(values, dtype=np.float64) / per_lsb), -32768, 32767).astype(np.int16)


def encode_samples(
    sensor_id: int | np.ndarray,
    seq: np.ndarray,
    device_time_us: np.ndarray,
    acc_g: np.ndarray,
    gyro_dps: np.ndarray,
    mag_uT: np.ndarray,
    scales: Scales = DEFAULT_SCALES,
) -> np.ndarray:
    """Encode n sample frames; returns an (n, 31) uint8 array, one frame per row.

    ``seq`` and ``device_time_us`` may be unwrapped; they are taken modulo 2**16 and 2**32.
    """
    seq = np.asarray(seq, dtype=np.int64)
    n = seq.shape[0]
    out = np.zeros((n, SAMPLE_FRAME_BYTES), dtype=np.uint8)
    out[:, 0], out[:, 1], out[:, 2], out[:, 3] = 0xAA, 0x55, N_SAMPLE, TYPE_SAMPLE
    out[:, 4] = np.broadcast_to(np.asarray(sensor_id, dtype=np.uint8), (n,))
    out[:, 5:7] = (seq % 65536).astype("<u2").view(np.uint8).reshape(n, 2)
    t = np.asarray(device_time_us, dtype=np.int64) % (1 << 32)
    out[:, 7:11] = t.astype("<u4").view(np.uint8).reshape(n, 4)
    payload = np.concatenate(
        [
            quantise(acc_g, scales.acc_g_per_lsb),
            quantise(gyro_dps, scales.gyro_dps_per_lsb),
            quantise(mag_uT, scales.mag_uT_per_lsb),
        ],
        axis=1,
    ).astype("<i2")
    out[:, 11:29] = payload.view(np.uint8).reshape(n, 18)
    crc = crc16_rows(out[:, 2:29])
    out[:, 29] = crc & 0xFF  # CRC little-endian, like every multi-byte field
    out[:, 30] = crc >> 8
    return out


def encode_info(sensor_id: int, seq: int, device_time_us: int, info: DeviceInfo) -> bytes:
    """Encode one device-info frame (25 bytes)."""
    s = info.scales
    body = bytearray([N_INFO, TYPE_INFO, sensor_id & 0xFF])
    body += int(seq % 65536).to_bytes(2, "little") + int(device_time_us % (1 << 32)).to_bytes(4, "little")
    body += int(info.sample_rate_hz).to_bytes(2, "little")
    body += s.acc_lsb_per_g.to_bytes(2, "little") + s.gyro_lsb_per_dps_x10.to_bytes(2, "little")
    body += s.mag_nT_per_lsb.to_bytes(2, "little")
    body += bytes(info.firmware) + b"\x00"
    return SYNC + bytes(body) + crc16(bytes(body)).to_bytes(2, "little")
