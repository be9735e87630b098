"""acquire/source.py: inputs read in chunks. Per sensor, the chunks concatenated are exactly
load()'s samples, for every kind of input and any chunk size; the block-wise session-log reader
reads damaged logs exactly as the whole-file reader did (tests/sessionlog_reference.py)."""
from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
from gyromag.acquire.commands import write_samples_csv
from gyromag.acquire.decoder import FrameDecoder, decode_bytes
from gyromag.acquire.errors import UserError
from gyromag.acquire.importers import load
from gyromag.acquire.sessionlog import (
    MAGIC,
    Session,
    SessionLogWriter,
    iter_session_log,
    read_session_log,
)
from gyromag.acquire.source import open_input
from gyromag.acquire.wire import DeviceInfo, Scales, encode_info, encode_samples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sessionlog_reference import parse_session_log as parse_reference
from test_acquire_importers import ROWS, _vendor_csv
from test_sessionlog_recovery import _apply, _build, _place, _records, damages


def _frames(n: int, sid: int, seed: int, info: DeviceInfo | None = None) -> bytes:
    rng = np.random.default_rng(seed)
    seq = np.arange(n) + 65000  # the u16 seq wraps
    head = b"" if info is None else encode_info(sid, 0, 0, info)
    return head + encode_samples(np.full(n, sid), seq, seq * 1000 + 4_294_000_000, rng.normal(size=(n, 3)),
                                 rng.normal(size=(n, 3)) * 200, rng.normal(size=(n, 3)) * 40).tobytes()


def _two_port_log(path, n=(3000, 2500), seed=0) -> None:
    """Two ports, chunked at random; the host times of one port are sometimes a little behind the
    other's (two reader threads), and some are equal (ties between the ports)."""
    streams = [_frames(n[0], 1, seed + 1, DeviceInfo(500, Scales(4096, 328, 300), (2, 1, 0))),
               _frames(n[1], 2, seed + 2)]
    rng = np.random.default_rng(seed)
    w = SessionLogWriter(path, ["A", "B"], t0_monotonic_s=0.0)
    pos, t = [0, 0], [0.0, 0.0]
    while pos[0] < len(streams[0]) or pos[1] < len(streams[1]):
        p = int(rng.integers(0, 2))
        if pos[p] >= len(streams[p]):
            p = 1 - p
        k = int(rng.integers(1, 400))
        t[p] = max(t[p], t[1 - p] - float(rng.choice([0.0, 0.002, 0.004]))) + float(rng.choice([0.0, 0.001]))
        w.write_chunk(p, round(t[p], 3), streams[p][pos[p]:pos[p] + k])
        pos[p] += k
    w.write_event(0, t[0], "connected", port="A")
    w.close()


def _per_sensor(table: np.ndarray) -> dict[int, bytes]:
    return {int(s): table[table["sensor_id"] == s].tobytes() for s in np.unique(table["sensor_id"])}


def _check_contract(paths, chunk_rows: int) -> None:
    rec = load(paths)
    src = open_input(paths)
    parts = list(src.samples(chunk_rows))
    assert src.n_samples == rec.samples.shape[0] == sum(map(len, parts))
    assert all(len(p) <= 2 * max(chunk_rows, 200) for p in parts)  # (at least a block of 4 kB is decoded at a time)
    got = np.concatenate(parts)
    assert _per_sensor(got) == _per_sensor(rec.samples)
    assert src.meta == rec.meta and src.counters == rec.counters and src.kind == rec.kind
    if src.kind == "session-log":
        assert got.tobytes() == rec.samples.tobytes()  # ports merged by receive time across chunks too


@pytest.mark.parametrize("chunk_rows", [1, 97, 1000, 1 << 18])
def test_per_sensor_order_of_a_two_port_log_is_loads(tmp_path, chunk_rows):
    p = tmp_path / "s.log"
    _two_port_log(p)
    _check_contract(str(p), chunk_rows)


@pytest.mark.parametrize("chunk_rows", [1, 333, 1 << 18])
def test_bin_samples_csv_and_vendor_csvs_keep_loads_order(tmp_path, chunk_rows):
    b = tmp_path / "d.bin"
    b.write_bytes(b"\x00garbage" + _frames(1500, 3, 7) + _frames(700, 4, 8)[:-5])
    _check_contract(str(b), chunk_rows)
    c = tmp_path / "s.csv"
    s, _ = decode_bytes(_frames(1200, 5, 9))
    with open(c, "w", newline="") as f:
        write_samples_csv(f, s)
    _check_contract(str(c), chunk_rows)
    v1, v2 = tmp_path / "a.csv", tmp_path / "b.csv"
    _vendor_csv(v1, ROWS)
    _vendor_csv(v2, ROWS[:2])
    _check_contract(str(v1), chunk_rows)
    _check_contract([str(v1), str(v2)], chunk_rows)  # vendor CSVs as sensors 1 and 2


def test_several_inputs_one_after_the_other_and_a_repeated_id_refused(tmp_path):
    log, b = tmp_path / "s.log", tmp_path / "d.bin"
    _two_port_log(log)  # sensors 1, 2
    b.write_bytes(_frames(900, 3, 4))
    _check_contract([str(log), str(b)], 500)
    src = open_input([str(log), str(b)])
    ids = [np.unique(t["sensor_id"]).tolist() for t in src.samples(500)]
    assert ids[-1] == [3] and all(3 not in i for i in ids[:-2])  # the .bin after the whole log
    assert src.kind == "bin+session-log" and src.meta.file == f"{log} + {b}"
    clash = tmp_path / "again.bin"
    clash.write_bytes(_frames(50, 2, 5))
    with pytest.raises(UserError, match=r"sensor 2 is in both .*s\.log and .*again\.bin"):
        list(open_input([str(log), str(clash)]).samples())
    with pytest.raises(UserError, match="no such file"):
        open_input([str(log), str(tmp_path / "missing.bin")])  # every input detected up front


def test_chunk_size_does_not_change_a_one_port_log(tmp_path):
    p = tmp_path / "s.log"
    data = _frames(4000, 1, 3) + b"\xaa\x55\x1a" + _frames(10, 1, 4)
    w = SessionLogWriter(p, ["A"], t0_monotonic_s=0.0)
    for i in range(0, len(data), 500):
        w.write_chunk(0, i * 1e-4, data[i:i + 500])
    w.close()
    full = np.concatenate(list(open_input(str(p)).samples(1 << 18)))
    for rows in (1, 64, 999):
        assert np.concatenate(list(open_input(str(p)).samples(rows))).tobytes() == full.tobytes()
    dec = FrameDecoder()  # and equal to the live decoder fed the chunks one by one
    live = [dec.feed(data[i:i + 500], i * 1e-4) for i in range(0, len(data), 500)] + [dec.finish()]
    assert np.concatenate(live).tobytes() == full.tobytes()


def test_cut_and_corrupt_logs_give_the_same_notes_and_samples_in_chunks(tmp_path):
    p = tmp_path / "s.log"
    _two_port_log(p, n=(2000, 2000), seed=5)
    data = p.read_bytes()
    bad = bytearray(data[: len(data) * 2 // 3])
    struct.pack_into("<I", bad, len(MAGIC) + 2000, len(data))  # a length somewhere past the end
    bad[5000:5100] = bytes(100)
    q = tmp_path / "bad.log"
    q.write_bytes(bytes(bad))
    rec = load(str(q))
    assert "corrupt; skipped" in rec.notes[0] and "cut at byte" in rec.notes[0]
    src = open_input(str(q))
    assert _per_sensor(np.concatenate(list(src.samples(128)))) == _per_sensor(rec.samples)
    assert src.notes() == rec.notes
    assert list(src.chunks()) == read_session_log(q).chunks == rec.chunks


def _read_blockwise(data: bytes, block: int) -> Session:
    sess = Session(header={})
    sess.chunks = list(iter_session_log(io.BytesIO(data), len(data), "<bytes>", sess, block=block))
    return sess


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_blockwise_reader_reads_damaged_logs_as_the_whole_file_reader(data_st):
    recs = _records(data_st.draw(st.integers(1, 25)), seed=data_st.draw(st.integers(0, 255)))
    data, spans = _build(recs)
    for kind, a, b, garbage in sorted((_place(spans, d) for d in data_st.draw(st.lists(damages(spans), max_size=3))),
                                      key=lambda d: -d[1]):
        data = _apply(data, kind, a, min(b, len(data)) if kind != "insert" else a, garbage)
    if not data:
        return
    block = data_st.draw(st.sampled_from([1, 7, 64, 1000, 1 << 22]))
    want = parse_reference(data)
    got = _read_blockwise(data, block)
    assert got.chunks == want.chunks and got.note == want.note and got.header == want.header
    assert got.complete == want.complete and got.end == want.end and got.bytes_skipped == want.bytes_skipped
    assert [(e.kind, e.time_s, e.port_index) for e in got.events] == [(e.kind, e.time_s, e.port_index) for e in want.events]


def test_zero_filled_tail_and_garbage_read_blockwise_as_whole(tmp_path):
    recs = _records(30)
    data, _ = _build(recs[:-1])
    for tail in (bytes(5000), bytes(5000) + b"\x01\x00", b"\x00\x01" * 3000, json.dumps({"x": 1}).encode() * 50):
        for block in (1, 13, 4096):
            want, got = parse_reference(data + tail), _read_blockwise(data + tail, block)
            assert (got.chunks, got.note, got.bytes_skipped) == (want.chunks, want.note, want.bytes_skipped)


@pytest.mark.parametrize("kind", ["log", "bin"])
def test_export_streams_the_bytes_of_the_whole_table(tmp_path, monkeypatch, capfd, kind):
    """export writes chunk by chunk: the CSV is byte for byte the one written from load()'s
    whole table (the export before it streamed), to a file and to stdout."""
    from gyromag.acquire import source
    from gyromag.viz.cli import main

    p = tmp_path / ("s.log" if kind == "log" else "d.bin")
    if kind == "log":
        _two_port_log(p, n=(4000, 3500), seed=11)
    else:
        p.write_bytes(_frames(3000, 1, 1) + b"\xaa\x55junk" + _frames(2000, 2, 2))
    whole = tmp_path / "whole.csv"
    with open(whole, "w", newline="") as f:
        write_samples_csv(f, load(str(p)).samples)
    monkeypatch.setattr(source, "CHUNK_ROWS", 300)
    out = tmp_path / "out.csv"
    assert main(["export", str(p), "--out", str(out)]) == 0
    assert out.read_bytes() == whole.read_bytes()
    capfd.readouterr()
    assert main(["export", str(p), "--out", "-"]) == 0
    assert capfd.readouterr().out.encode() == whole.read_bytes()


def test_a_second_reading_hands_out_the_firsts_samples_and_a_long_input_is_read_again(tmp_path, monkeypatch):
    """A replay reads its input twice (a scan, then the replay): the second time from the first's
    tables while they fit in REREAD_BYTES, as copies (a consumer may write into its tables); a
    longer input, or a reading left unfinished, is read from the file again."""
    import gyromag.acquire.source as source

    p = tmp_path / "s.log"
    _two_port_log(p)
    src = open_input(p)
    first = [t.copy() for t in src.samples(500)]
    p.write_bytes(b"")  # the file is gone: a second reading can only be the kept one
    for t in src.samples(500):
        t["gyro_dps"] = 0.0  # a consumer that writes into its tables
    again = list(src.samples(500))
    assert [t.tobytes() for t in again] == [t.tobytes() for t in first]
    assert src.n_samples == sum(map(len, first))
    # over the limit: nothing kept, the file read again
    p.unlink()
    _two_port_log(p)
    monkeypatch.setattr(source, "REREAD_BYTES", first[0].nbytes)
    src = open_input(p)
    assert sum(map(len, src.samples(500))) == src.n_samples and src._kept is None
    p.write_bytes(b"")
    with pytest.raises(UserError):
        list(src.samples(500))
    # an unfinished reading keeps nothing either
    monkeypatch.setattr(source, "REREAD_BYTES", 64 << 20)
    p.unlink()
    _two_port_log(p)
    src = open_input(p)
    next(iter(src.samples(500)))
    assert src._kept is None
