"""The device byte stream decodes to the simulated samples, and injected faults are counted exactly."""
from __future__ import annotations

import numpy as np
import pytest
from gyromag.acquire.decoder import FrameDecoder, decode_bytes
from gyromag.acquire.errors import UserError
from gyromag.acquire.sim import scenarios
from gyromag.acquire.sim.faults import FaultSpec, apply_faults, parse_faults
from gyromag.acquire.sim.stream import build_stream, emission_times
from gyromag.acquire.wire import DEFAULT_SCALES, DeviceInfo, quantise

SC = DEFAULT_SCALES


def _quantised(s):
    return (SC.acc_g(quantise(s["acc_g"], SC.acc_g_per_lsb)),
            SC.gyro_dps(quantise(s["gyro_dps"], SC.gyro_dps_per_lsb)),
            SC.mag_uT(quantise(s["mag_uT"], SC.mag_uT_per_lsb)))


@pytest.fixture(scope="module")
def walk():
    return scenarios.generate("walk-floor28", duration_s=30.0, seed=2, seq_start={2: 65000})


def test_clean_stream_decodes_to_the_samples(walk):
    st = build_stream(walk)
    out, dec = decode_bytes(st.data)
    s = walk.samples
    assert out.shape == s.shape
    for f in ("sensor_id", "seq", "device_time_us"):
        np.testing.assert_array_equal(out[f], s[f])  # seq of sensor 2 wraps 65535 -> 0 and is unwrapped
    for got, want in zip((out["acc_g"], out["gyro_dps"], out["mag_uT"]), _quantised(s)):
        np.testing.assert_array_equal(got, want)
    c = dec.counters
    assert (c.crc_fail, c.bytes_skipped, c.gaps, c.duplicates, c.unknown_type) == (0, 0, 0, 0, 0)
    assert c.info == st.info_frames == 2 * 6  # t = 0, 5, ..., 25 s, per sensor
    assert dec.info[1] == DeviceInfo(100, SC, (1, 4, 2)) and dec.info[2].sample_rate_hz == 100
    # incremental decoding of the same bytes in device-sized chunks gives the same result
    inc = FrameDecoder()
    parts = [inc.feed(st.data[a:b]) for a, b in zip(range(0, len(st.data), 310), range(310, len(st.data) + 310, 310))]
    assert np.concatenate(parts + [inc.finish()]).tobytes() == out.tobytes()  # (host_time_s NaN in both)


def test_fault_counts_match_the_decoder(walk):
    spec = parse_faults("garbage=0.05,garbage_max=24,bitflip=0.01,drop=0.02,disconnect=12.5+2,seed=7")
    st = build_stream(walk, spec)
    r = st.report
    assert r.dropped > 50 and r.bitflipped > 20 and r.garbage_bursts > 200 and r.disconnect_lost_samples == 400
    out, dec = decode_bytes(st.data)
    c = dec.counters
    assert c.samples == r.delivered_intact == r.sample_frames_in - r.dropped - r.bitflipped - r.disconnect_lost_samples
    assert c.bytes_skipped == r.garbage_bytes + 31 * r.bitflipped
    assert c.gaps == sum(len(v) for v in r.lost_seq.values())  # (the last frames of both sensors arrived)
    assert c.info == st.info_frames
    for sid, lost in r.lost_seq.items():
        got = out["seq"][out["sensor_id"] == sid]
        allseq = walk.samples["seq"][walk.samples["sensor_id"] == sid]
        np.testing.assert_array_equal(got, np.setdiff1d(allseq, lost))
    # the disconnect: nothing in [12.5, 14.5) s, and an info frame per sensor right after it
    t = emission_times(walk)
    (at, dur, offset), = st.disconnects
    before, _ = decode_bytes(st.data[:offset])
    key = lambda a: a["sensor_id"].astype(np.int64) << 40 | a["seq"]
    delivered = np.isin(key(walk.samples), key(out))
    assert before.shape[0] == int(np.sum(delivered & (t < at)))
    assert not np.any(delivered & (t >= at) & (t < at + dur))
    after = FrameDecoder()
    after.feed(st.data[offset:offset + 60])
    assert after.counters.info == 2


def test_faults_are_pure_and_seeded(walk):
    s = walk.samples
    frames = np.zeros((s.shape[0], 31), np.uint8)
    frames[:] = np.arange(31, dtype=np.uint8)
    copy = frames.copy()
    t = emission_times(walk)
    spec = FaultSpec(garbage=0.1, bitflip=0.1, drop=0.1, seed=1)
    a = apply_faults(frames, t, s["sensor_id"], s["seq"], spec)
    b = apply_faults(frames, t, s["sensor_id"], s["seq"], spec)
    c = apply_faults(frames, t, s["sensor_id"], s["seq"], FaultSpec(garbage=0.1, bitflip=0.1, drop=0.1, seed=2))
    assert np.array_equal(frames, copy)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.keep, b.keep) and np.array_equal(a.garbage, b.garbage)
    assert not np.array_equal(a.keep, c.keep)
    # every flipped frame differs from the original in exactly one bit
    diff = np.unpackbits(a.frames ^ frames, axis=1).sum(axis=1)
    assert set(np.unique(diff)) == {0, 1} and diff.sum() == a.report.bitflipped
    assert a.report.bitflipped == int(((diff == 1) & a.keep).sum())


def test_parse_faults():
    f = parse_faults("garbage=0.01, bitflip=0.002,drop=0.5,disconnect=20+3,seed=4,garbage_max=8")
    assert (f.garbage, f.bitflip, f.drop, f.disconnect_at_s, f.disconnect_s, f.seed, f.garbage_max) == \
        (0.01, 0.002, 0.5, 20.0, 3.0, 4, 8)
    assert parse_faults("disconnect=5").disconnect_s == 2.0
    assert not parse_faults("").any
    for bad in ("garbage=2", "flip=0.1", "drop", "disconnect=x+1", "garbage_max=0"):
        with pytest.raises(UserError):
            parse_faults(bad)
