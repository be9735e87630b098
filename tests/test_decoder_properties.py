"""Decoder properties (hypothesis): chunking invariance, no phantom samples, every intact frame recovered,
plus the spec's worked examples and the counters."""
from __future__ import annotations

import numpy as np
import pytest
from decoder_reference import (
    decode_bytes_reference,  # tests/decoder_reference.py: the vectorised oracle
)
from gyromag.acquire.crc import crc16
from gyromag.acquire.decoder import FrameDecoder, decode_bytes
from gyromag.acquire.wire import DeviceInfo, Scales, encode_info, encode_samples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

SPEC_SAMPLE = bytes.fromhex("aa551a01012a0040420f00000000000008a4000000aeffc800e4ffee00522e")
SPEC_INFO = bytes.fromhex("aa 55 14 02 01 00 00 00 00 00 00 64 00 00 08 a4 00 96 00 01 04 02 00 ca fa")


def _frame(sid, seq, t_us, counts, scales=Scales()):
    """One sample frame from int16 counts (so the expected values are exact)."""
    c = np.asarray(counts, dtype=np.float64)
    return encode_samples(sid, [seq], [t_us], [c[0:3] * scales.acc_g_per_lsb], [c[3:6] * scales.gyro_dps_per_lsb],
                          [c[6:9] * scales.mag_uT_per_lsb], scales)[0].tobytes()


@st.composite
def streams(draw, max_frames=40):
    """A valid stream of one or two sensors (seq/time wraps, info frames with other scales), as
    (list of (bytes, sent-key or None)), where sent-key identifies a sample frame."""
    n = draw(st.integers(1, max_frames))
    sensors = draw(st.sampled_from([(1,), (1, 2), (7, 200)]))
    state = {s: [draw(st.integers(0, 65535)), draw(st.integers(0, (1 << 32) - 1)), Scales()] for s in sensors}
    items = []
    for _ in range(n):
        s = draw(st.sampled_from(sensors))
        seq, t, sc = state[s]
        if draw(st.integers(0, 9)) == 0:
            sc = Scales(draw(st.sampled_from([2048, 4096, 1024])), draw(st.sampled_from([164, 328, 655])),
                        draw(st.sampled_from([150, 300, 100])))
            state[s][2] = sc
            items.append((encode_info(s, 0, t, DeviceInfo(100, sc, (1, 2, 3))), None))
            continue
        counts = draw(st.lists(st.integers(-32768, 32767), min_size=9, max_size=9))
        items.append((_frame(s, seq, t, counts, sc), (s, seq, t, tuple(counts))))
        state[s][0] = (seq + draw(st.integers(1, 3))) % 65536  # steps of 2-3 are gaps
        state[s][1] = (t + draw(st.integers(1, 40000))) % (1 << 32)
    return items


def _decoded_keys(out):
    """(sensor, raw seq, raw time) of each decoded sample."""
    return [(int(r["sensor_id"]), int(r["seq"]) % 65536, int(r["device_time_us"]) % (1 << 32)) for r in out]


def _chunks(data: bytes, cuts: list[int]):
    cuts = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


COUNTER_FIELDS = ("ok", "samples", "info", "unknown_type", "gaps", "duplicates", "out_of_order", "crc_fail", "bytes_skipped", "bytes_in")


def _assert_same_counters(a, b):
    for f in COUNTER_FIELDS:
        assert getattr(a.counters, f) == getattr(b.counters, f), f
    assert {k: v.as_dict() for k, v in a.sensor_counters.items()} == {k: v.as_dict() for k, v in b.sensor_counters.items()}
    assert a.info == b.info


def _feed_all(chunks):
    dec = FrameDecoder()
    parts = [dec.feed(c, float(i)) for i, c in enumerate(chunks)] + [dec.finish()]
    return np.concatenate(parts), dec


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items=streams(), garbage=st.lists(st.binary(max_size=12), max_size=6), cuts=st.lists(st.integers(0, 10**6), max_size=30))
def test_any_chunking_gives_identical_output(items, garbage, cuts):
    data = b"".join(b for b, _ in items[:3]) + b"".join(garbage) + b"".join(b for b, _ in items[3:])
    chunks = _chunks(data, cuts)
    inc, dec_i = _feed_all(chunks)
    ends = np.cumsum([len(c) for c in chunks])
    whole, dec_w = decode_bytes(data, ends, np.arange(len(chunks), dtype=float))
    assert inc.tobytes() == whole.tobytes()
    _assert_same_counters(dec_i, dec_w)
    ref, dec_r = decode_bytes_reference(data, ends, np.arange(len(chunks), dtype=float))
    assert whole.tobytes() == ref.tobytes()
    _assert_same_counters(dec_w, dec_r)
    # one byte at a time too
    one, _ = _feed_all([data[i:i + 1] for i in range(len(data))])
    one["host_time_s"] = whole["host_time_s"]  # host times differ by construction (one chunk per byte)
    assert one.tobytes() == whole.tobytes()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items=streams(), data=st.data())
def test_garbage_and_bit_flips_never_invent_samples_and_keep_every_intact_frame(items, data):
    pieces, sent, intact = [], {}, set()
    for b, key in items:
        if data.draw(st.booleans()):
            pieces.append(data.draw(st.binary(max_size=40)))  # garbage between frames
        flip = key is not None and data.draw(st.integers(0, 4)) == 0
        if flip:
            i = data.draw(st.integers(0, len(b) * 8 - 1))
            b = bytearray(b)
            b[i // 8] ^= 1 << (i % 8)
            b = bytes(b)
        pieces.append(b)
        if key is not None:
            sent[key[:3]] = key[3]
            if not flip:
                intact.add(key[:3])
    stream = b"".join(pieces)
    cuts = data.draw(st.lists(st.integers(0, 10**6), max_size=10))
    out, dec = _feed_all(_chunks(stream, cuts))
    ref, dec_r = decode_bytes_reference(stream)
    out["host_time_s"] = ref["host_time_s"]  # chunk times are not part of this comparison
    assert out.tobytes() == ref.tobytes()
    _assert_same_counters(dec, dec_r)
    got = _decoded_keys(out)
    for k in got:
        assert k in sent, f"phantom sample {k}"
    missing = intact - set(got)
    assert not missing, f"intact frames lost: {missing}"


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items=streams(max_frames=12), data=st.data())
def test_hostile_bytes_match_the_vectorised_reference(items, data):
    """Frames cut short, stray sync pairs with any N, and frames hidden inside other candidates:
    the compiled scan and the vectorised oracle agree on every sample and counter."""
    pieces = []
    for b, _ in items:
        kind = data.draw(st.integers(0, 5))
        if kind == 0:
            pieces.append(b[: data.draw(st.integers(1, len(b)))])  # cut short; the next frame starts inside it
        elif kind == 1:
            pieces.append(b"\xaa\x55" + bytes([data.draw(st.integers(0, 255))]) + data.draw(st.binary(max_size=8)))
        elif kind == 2:
            pieces.append(b"\xaa")  # a sync byte right before a real one
        pieces.append(b)
    stream = b"".join(pieces) + data.draw(st.sampled_from([b"", b"\xaa", b"\xaa\x55", b"\xaa\x55\x1a"]))
    out, dec = decode_bytes(stream)
    ref, dec_r = decode_bytes_reference(stream)
    assert out.tobytes() == ref.tobytes()
    _assert_same_counters(dec, dec_r)


def test_spec_examples_and_crc_check_value():
    assert crc16(b"123456789") == 0x29B1
    out, dec = decode_bytes(SPEC_INFO + SPEC_SAMPLE)
    assert dec.counters.ok == 2 and dec.counters.info == 1 and dec.counters.samples == 1
    assert dec.info[1].sample_rate_hz == 100 and dec.info[1].firmware == (1, 4, 2)
    r = out[0]
    assert (r["sensor_id"], r["seq"], r["device_time_us"]) == (1, 42, 1_000_000)
    assert r["device_time_s"] == 1.0
    np.testing.assert_allclose(r["acc_g"], [0, 0, 1])
    np.testing.assert_allclose(r["gyro_dps"], [10, 0, -5])
    np.testing.assert_allclose(r["mag_uT"], [30, -4.2, 35.7], atol=1e-12)


@pytest.mark.parametrize("decode", [decode_bytes, decode_bytes_reference], ids=["compiled", "reference"])
def test_counters_wraps_duplicates_unknown_and_scales(decode):
    f = [_frame(3, 65534, (1 << 32) - 1000, [1] * 9), _frame(3, 65535, (1 << 32) - 10, [2] * 9),
         _frame(3, 65535, (1 << 32) - 10, [2] * 9),  # duplicate: dropped
         _frame(3, 2, 5000, [3] * 9)]  # seq wraps; 0 and 1 lost (2 gaps); time wraps
    bad = bytearray(_frame(3, 3, 6000, [4] * 9))
    bad[15] ^= 0x10
    body = bytes([10, 0x7F, 3]) + bytes(8)  # N=10: type, id, seq, time, 2 payload bytes
    unknown = b"\xaa\x55" + body + crc16(body).to_bytes(2, "little")
    info = encode_info(3, 0, 7000, DeviceInfo(200, Scales(4096, 328, 300), (2, 0, 0)))
    after = _frame(3, 4, 8000, [4096, 0, 0, 328, 0, 0, 100, 0, 0], Scales(4096, 328, 300))
    stream = b"\x00\xaa\x55\xff" + b"".join(f) + bytes(bad) + unknown + info + after
    out, dec = decode(stream)
    c = dec.counters
    assert list(out["seq"]) == [65534, 65535, 65538, 65540]
    assert list(out["device_time_us"]) == [(1 << 32) - 1000, (1 << 32) - 10, (1 << 32) + 5000, (1 << 32) + 8000]
    assert (c.duplicates, c.gaps, c.crc_fail, c.unknown_type, c.info) == (1, 2 + 1, 1, 1, 1)
    assert c.bytes_skipped == 4 + len(bad)  # the lead-in garbage and the corrupted frame
    np.testing.assert_allclose(out[-1]["acc_g"], [1, 0, 0])
    np.testing.assert_allclose(out[-1]["gyro_dps"], [10, 0, 0])  # 328 LSB at 32.8 LSB per deg/s
    np.testing.assert_allclose(out[-1]["mag_uT"], [30, 0, 0])
    assert dec.sensor_counters[3].samples == 4


def test_truncated_tail_is_kept_until_finish():
    fr = _frame(1, 0, 0, [0] * 9)
    dec = FrameDecoder()
    assert dec.feed(fr[:-1], 1.0).size == 0 and dec.pending_bytes == len(fr) - 1
    assert dec.feed(fr[-1:], 2.0)["host_time_s"].tolist() == [2.0]
    assert dec.feed(fr[:10], 3.0).size == 0
    assert dec.finish().size == 0 and dec.counters.bytes_skipped == 10



def test_feed_of_any_buffer_kind_across_output_blocks_keeps_every_call_s_samples():
    """feed writes the samples of successive calls into one output block until it is full: those
    returned earlier and still held stay as they were while later calls fill that block and new
    ones (a block no longer held is used again), for bytes, bytearray, memoryview and uint8 array
    chunks, and a chunk longer than the pending buffer's room."""
    n = 6000  # ~5 output blocks
    k = np.arange(n)
    rng = np.random.default_rng(1)
    data = encode_samples(1 + k % 2, k // 2, k * 500, rng.normal(0, 1, (n, 3)), rng.normal(0, 100, (n, 3)),
                          rng.normal(0, 40, (n, 3))).tobytes() + encode_info(1, 0, 0, DeviceInfo(100))
    cuts = list(range(0, 50_000, 997)) + [50_000, 70_000] + list(range(70_000, len(data), 1499)) + [len(data)]
    kinds = [bytes, bytearray, memoryview, lambda b: np.frombuffer(b, np.uint8)]
    dec, held = FrameDecoder(), []
    for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        s = dec.feed(kinds[i % 4](data[a:b]), float(i))
        held.append(s if (i // 40) % 2 else s.copy())  # runs of calls not held: their block may be used again
    held.append(dec.finish())
    whole, ref = decode_bytes(data, np.array(cuts[1:]), np.arange(len(cuts) - 1, dtype=float))
    assert np.concatenate(held).tobytes() == whole.tobytes()
    _assert_same_counters(dec, ref)
    assert dec.counters.bytes_in == len(data) and dec.info == {1: DeviceInfo(100)}


@settings(max_examples=50, deadline=None)
@given(rows=st.lists(st.binary(min_size=1, max_size=70), min_size=1, max_size=20))
def test_compiled_crc_matches_binascii(rows):
    """The stdlib's binascii.crc_hqx(data, 0xFFFF) is the oracle of both compiled forms."""
    from gyromag.acquire.crc import TABLES_FLAT, crc16_one, crc16_rows

    want = [crc16(r) for r in rows]
    buf = np.frombuffer(b"".join(rows), dtype=np.uint8)
    at = np.cumsum([0] + [len(r) for r in rows])
    assert [crc16_one(buf, int(at[i]), len(r), TABLES_FLAT) for i, r in enumerate(rows)] == want
    same = [r for r in rows if len(r) == len(rows[0])]
    arr = np.frombuffer(b"".join(same), dtype=np.uint8).reshape(len(same), len(rows[0]))
    assert crc16_rows(arr).tolist() == [crc16(r) for r in same]
