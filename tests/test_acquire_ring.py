"""Ring buffer semantics: order, wrap, overrun counting, per-sensor demux, 2-thread stress."""
import threading
import time

import numpy as np
from gyromag.acquire.ring import RingBuffer, SensorRings
from gyromag.acquire.samples import SAMPLE_DTYPE, empty


def _rows(start, n, sid=1):
    s = empty(n)
    s["sensor_id"] = sid
    s["seq"] = np.arange(start, start + n)
    s["acc_g"] = s["seq"][:, None] * np.array([1.0, 2.0, 3.0])
    s["mag_uT"] = -s["seq"][:, None].astype(float)
    return s


def _consistent(a):
    """Each row's payload matches its seq (a torn row mixes two pushes and fails this)."""
    seq = a["seq"].astype(float)
    return np.array_equal(a["acc_g"], seq[:, None] * np.array([1.0, 2.0, 3.0])) and np.array_equal(
        a["mag_uT"], np.repeat(-seq[:, None], 3, axis=1))


def test_read_returns_everything_new_as_one_array():
    r = RingBuffer(10)
    assert r.read().shape == (0,)
    r.push(_rows(0, 3))
    r.push(_rows(3, 4))
    a = r.read()
    assert a.dtype == SAMPLE_DTYPE and a["seq"].tolist() == list(range(7))
    assert r.read().shape == (0,)
    r.push(_rows(7, 6))  # wraps around the end of the buffer
    a = r.read()
    assert a["seq"].tolist() == list(range(7, 13)) and _consistent(a)
    assert r.overruns == 0


def test_read_is_a_copy_not_changed_by_later_pushes():
    r = RingBuffer(4)
    r.push(_rows(0, 4))
    a = r.read()
    r.push(_rows(4, 4))
    assert a["seq"].tolist() == [0, 1, 2, 3]


def test_overrun_overwrites_oldest_and_counts():
    r = RingBuffer(8)
    r.push(_rows(0, 5))
    r.push(_rows(5, 7))  # 12 pushed, capacity 8: 0..3 overwritten
    assert r.overruns == 4  # visible before the consumer reads
    a = r.read()
    assert a["seq"].tolist() == list(range(4, 12)) and _consistent(a)
    assert r.overruns == 4
    r.push(_rows(12, 30))  # one batch larger than the capacity: only the newest 8 are kept
    a = r.read()
    assert a["seq"].tolist() == list(range(34, 42)) and _consistent(a)
    assert r.overruns == 4 + 22
    assert r.total_pushed == 42


def test_exactly_full_ring():
    r = RingBuffer(5)
    r.push(_rows(0, 5))
    assert r.pending == 5
    assert r.read()["seq"].tolist() == [0, 1, 2, 3, 4]
    assert r.overruns == 0


def test_sensor_rings_demux_and_per_sensor_overruns():
    rings = SensorRings(capacity_per_sensor=6)
    a = _rows(0, 10, sid=1)
    b = _rows(100, 4, sid=2)
    mixed = np.concatenate([a, b])[np.argsort(np.r_[np.arange(10) * 2, np.arange(4) * 2 + 1], kind="stable")]
    rings.push(mixed)
    out = rings.read()
    assert sorted(out) == [1, 2]
    assert out[1]["seq"].tolist() == list(range(4, 10))
    assert out[2]["seq"].tolist() == list(range(100, 104))
    assert rings.overruns == {1: 4, 2: 0}
    assert rings.read() == {}
    rings.push(_rows(10, 2, sid=7))  # a new id gets a ring on first sight
    assert rings.sensor_ids == [1, 2, 7] and rings.read()[7]["seq"].tolist() == [10, 11]


def _stress(capacity, total, consumer_sleep_s):
    ring = RingBuffer(capacity)
    rng = np.random.default_rng(1)
    sizes = rng.integers(1, 60, size=total)
    got = []
    done = threading.Event()

    def producer():
        k = 0
        for n in sizes:
            n = int(min(n, total - k))
            if n <= 0:
                break
            ring.push(_rows(k, n))
            k += n
            if k % 7 == 0:
                time.sleep(0)  # let the consumer interleave
        done.set()

    def consumer():
        while not done.is_set():
            got.append(ring.read())
            if consumer_sleep_s:
                time.sleep(consumer_sleep_s)
        got.append(ring.read())

    threads = [threading.Thread(target=producer), threading.Thread(target=consumer)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    a = np.concatenate(got)
    return ring, a


def test_two_thread_stress_no_loss_when_consumer_keeps_up():
    ring, a = _stress(capacity=1 << 16, total=100_000, consumer_sleep_s=0.0001)
    assert a["seq"].tolist() == list(range(100_000))
    assert _consistent(a)
    assert ring.overruns == 0


def test_two_thread_stress_with_overruns_never_returns_torn_or_reordered_rows():
    ring, a = _stress(capacity=128, total=100_000, consumer_sleep_s=0.0005)
    seq = a["seq"]
    assert np.all(np.diff(seq) > 0), "rows must come out once each, in order"
    assert _consistent(a), "a row mixed two pushes"
    assert ring.overruns > 0  # the consumer was made to lag
    assert seq.shape[0] + ring.overruns == 100_000, "every sample is either read or counted lost"
