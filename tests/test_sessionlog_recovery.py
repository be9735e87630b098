"""Session log recovery: a corrupt length (past the end, huge, in the header or an event) or any
damaged stretch skips only the damaged bytes; every intact record after it is read back, and the
note says how many bytes were skipped. The property test damages logs at random places."""
from __future__ import annotations

import json
import struct

from gyromag.acquire.sessionlog import (
    _REC,
    DATA,
    END,
    EVENT,
    HEADER,
    MAGIC,
    MAX_PAYLOAD,
    encode_record,
    parse_session_log,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def _records(n_data: int, seed: int = 0) -> list[tuple[int, int, float, bytes]]:
    """A header, an event, n_data data records (mixed sizes, two ports), an event, an end record."""
    header = json.dumps({"format": "gyromag-session-log", "format_version": 1, "ports": ["a", "b"]}).encode()
    recs = [(HEADER, 0, 0.0, header), (EVENT, 0, 0.001, b'{"event": "connected", "port": "a"}')]
    for i in range(n_data):
        size = (i * 37 + seed) % 300 + 1
        recs.append((DATA, i % 2, 0.01 * (i + 1), bytes((i + k + seed) % 256 for k in range(size))))
    recs.append((EVENT, 1, 9.0, b'{"event": "closed", "port": "b"}'))
    recs.append((END, 0, 9.5, b'{"duration_s": 9.5}'))
    return recs


def _build(recs) -> tuple[bytes, list[tuple[int, int]]]:
    """The log bytes and each record's (start, end) byte span."""
    out, spans, pos = [MAGIC], [], len(MAGIC)
    for r in recs:
        b = encode_record(*r)
        out.append(b)
        spans.append((pos, pos + len(b)))
        pos += len(b)
    return b"".join(out), spans


def _read_back(sess) -> list[tuple[int, int, float, bytes]]:
    """Data and event records as read (type, port, t, payload); events compared by their JSON name."""
    got = [(DATA, p, t, b) for p, t, b in sess.chunks]
    got += [(EVENT, e.port_index, e.time_s, e.kind) for e in sess.events]
    return sorted(got, key=lambda r: (r[2], r[0]))


def _expected(recs, keep) -> list:
    out = []
    for r, k in zip(recs, keep):
        if k and r[0] == DATA:
            out.append(r)
        elif k and r[0] == EVENT:
            out.append((EVENT, r[1], r[2], json.loads(r[3])["event"]))
    return sorted(out, key=lambda r: (r[2], r[0]))


def _set_length(data: bytes, start: int, length: int) -> bytes:
    b = bytearray(data)
    struct.pack_into("<I", b, start + 2, length)
    return bytes(b)


def test_length_past_the_end_of_the_file_skips_one_record_not_the_rest():
    recs = _records(40)
    data, spans = _build(recs)
    bad = _set_length(data, spans[10][0], len(data))  # points past the end of the file
    s = parse_session_log(bad)
    keep = [i != 10 for i in range(len(recs))]
    assert _read_back(s) == _expected(recs, keep)
    assert s.complete
    n = spans[10][1] - spans[10][0]
    assert f"{n} bytes skipped" in s.note and s.bytes_skipped == n


def test_huge_length_in_the_first_event_record_keeps_every_sample():
    recs = _records(40)
    data, spans = _build(recs)
    bad = _set_length(data, spans[1][0], MAX_PAYLOAD)  # 0x100000: allowed size, past the end
    s = parse_session_log(bad)
    assert _read_back(s) == _expected(recs, [i != 1 for i in range(len(recs))])
    assert s.header["ports"] == ["a", "b"] and s.complete


def test_corrupt_header_length_keeps_the_data():
    recs = _records(10)
    data, spans = _build(recs)
    s = parse_session_log(_set_length(data, spans[0][0], 0xFFFFFFFF))
    assert _read_back(s) == _expected(recs, [i != 0 for i in range(len(recs))])
    assert "header record missing" in s.note


def test_zero_filled_stretch_is_skipped_and_counted():
    recs = _records(10)
    data, spans = _build(recs)
    a, b = spans[4][0] + 3, spans[6][0] - 5  # zeros from inside record 4 to inside record 5
    z = 1 << 20
    s = parse_session_log(data[:a] + bytes(z) + data[b:])
    assert _read_back(s) == _expected(recs, [i not in (4, 5) for i in range(len(recs))])
    assert s.bytes_skipped == spans[6][0] - spans[4][0] + z - (b - a)


def test_a_real_cut_is_still_reported_as_a_cut():
    recs = _records(10)
    data, spans = _build(recs)
    s = parse_session_log(data[:spans[5][0] + 20])
    assert s.note == f"cut at byte {spans[5][0] + 20}: last record incomplete (20 of {spans[5][1] - spans[5][0]} bytes)"
    assert s.bytes_skipped == 0


def test_clean_log_reads_with_no_note():
    recs = _records(10)
    data, _ = _build(recs)
    s = parse_session_log(data)
    assert s.note is None and s.bytes_skipped == 0 and _read_back(s) == _expected(recs, [True] * len(recs))


# --- property: damage at random places --------------------------------------------------------
FIELDS = ("type", "length", "time", "payload", "crc", "anywhere")


@st.composite
def damages(draw, spans):
    """(kind, record index, field, offset in field, width, garbage) for one damage."""
    kind = draw(st.sampled_from(["overwrite", "delete", "insert", "truncate", "length"]))
    i = draw(st.integers(0, len(spans) - 1))
    if kind == "length":  # a plausible wrong length: past the end, the maximum, huge, short
        n = draw(st.one_of(st.integers(0, 2 * MAX_PAYLOAD), st.sampled_from([MAX_PAYLOAD, 0xFFFFFFFF, 0])))
        return kind, i, "length", 0, 4, struct.pack("<I", n)
    fld = draw(st.sampled_from(FIELDS))
    return kind, i, fld, draw(st.integers(0, 1 << 16)), draw(st.integers(1, 40)), draw(st.binary(min_size=1, max_size=60))


def _field_range(spans, i, fld) -> tuple[int, int]:
    s, e = spans[i]
    return {"type": (s, s + 1), "length": (s + 2, s + 6), "time": (s + 6, s + 14),
            "payload": (s + _REC.size, max(s + _REC.size + 1, e - 4)), "crc": (e - 4, e), "anywhere": (s, e)}[fld]


def _place(spans, dmg) -> tuple[str, int, int, bytes]:
    """(kind, a, b, garbage): the damage at original byte offsets [a, b)."""
    kind, i, fld, off, width, garbage = dmg
    lo, hi = _field_range(spans, i, fld)
    a = lo + off % (hi - lo)
    b = {"truncate": 1 << 62, "insert": a}.get(kind, a + width)
    return kind, a, b, garbage


def _apply(data: bytes, kind: str, a: int, b: int, garbage: bytes) -> bytes:
    if kind == "truncate":
        return data[:a]
    if kind == "insert":
        return data[:a] + garbage + data[a:]
    if kind == "delete":
        return data[:a] + data[b:]
    if kind == "length":
        return data[:a] + garbage + data[b:]
    flipped = bytes(x ^ (g | 1) for x, g in zip(data[a:b], garbage * 40))  # every byte changes
    return data[:a] + flipped + data[b:]


def _touched(span, a: int, b: int) -> bool:
    s, e = span
    return (a < e and b > s) if b > a else s < a < e  # an insertion splits a record only if inside it


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_every_intact_record_after_random_damage_is_recovered(data_st):
    recs = _records(data_st.draw(st.integers(1, 25)), seed=data_st.draw(st.integers(0, 255)))
    data, spans = _build(recs)
    placed = sorted((_place(spans, d) for d in data_st.draw(st.lists(damages(spans), min_size=1, max_size=3))),
                    key=lambda d: -d[1])  # from the back, so the earlier offsets stay valid
    keep, limit = [True] * len(recs), 1 << 62
    for kind, a, b, garbage in placed:
        b = min(b, limit, len(data)) if kind != "insert" else a  # damages do not overlap
        if kind in ("overwrite", "delete") and b <= a or kind == "length" and data[a:b] == garbage:
            continue
        limit = a
        data = _apply(data, kind, a, b, garbage)
        keep = [k and not _touched(sp, a, b if kind != "truncate" else 1 << 62) for k, sp in zip(keep, spans)]
    s = parse_session_log(data)
    got, every, intact = _read_back(s), _expected(recs, [True] * len(recs)), _expected(recs, keep)
    assert set(intact) <= set(got)  # nothing intact is lost
    assert _is_subsequence(got, every)  # nothing invented (a deletion may leave a record whole again)
    assert s.complete or not keep[-1]
    if not all(keep):
        assert s.note


def _is_subsequence(sub, seq) -> bool:
    it = iter(seq)
    return all(any(x == y for y in it) for x in sub)


def test_export_of_a_log_with_a_length_past_the_end_keeps_the_samples_after_it(tmp_path, capsys):
    from gyromag.acquire.commands import read_samples_csv
    from gyromag.acquire.sim import scenarios
    from gyromag.acquire.sim.stream import build_stream, write_session_log
    from gyromag.viz.cli import main

    log = tmp_path / "s.log"
    write_session_log(build_stream(scenarios.generate("walk", seed=0, fs_hz=100, duration_s=10.0)), log)
    data = log.read_bytes()
    spans, pos = [], len(MAGIC)
    while pos < len(data):  # every record's start
        spans.append(pos)
        pos += _REC.size + _REC.unpack_from(data, pos)[2] + 4
    clean = tmp_path / "clean.csv"
    assert main(["export", str(log), "--out", str(clean)]) == 0
    n_clean = read_samples_csv(str(clean)).shape[0]
    bad = tmp_path / "bad.log"
    bad.write_bytes(_set_length(data, spans[len(spans) // 3], len(data)))
    out = tmp_path / "bad.csv"
    assert main(["export", str(bad), "--out", str(out)]) == 0
    n = read_samples_csv(str(out)).shape[0]
    assert n_clean - 4 <= n < n_clean  # one 5 ms chunk lost (its frames, and the ones it splits), not the rest
    assert "bytes skipped" in capsys.readouterr().err
