"""Session log: round trip, a cut at every byte, corruption, flushing, two writer threads."""
import threading
import time

import pytest
from gyromag.acquire.errors import UserError
from gyromag.acquire.sessionlog import (
    MAGIC,
    SessionLogWriter,
    parse_session_log,
    read_session_log,
)


def _small_log(path):
    w = SessionLogWriter(path, ["/dev/ttyA", "/dev/ttyB"], extra_header={"baudrate": 921600})
    w.write_event(0, 0.01, "connected", port="/dev/ttyA")
    chunks = [(0, 0.02, b"\xaa\x55abc"), (1, 0.025, bytes(range(256))), (0, 0.03, b"x" * 40), (1, 0.5, b"\x00")]
    for p, t, b in chunks:
        w.write_chunk(p, t, b)
    w.write_event(1, 0.6, "device-info", sensor_id=2, sample_rate_hz=1000)
    w.close({"duration_s": 1.0})
    return chunks


def test_round_trip(tmp_path):
    p = tmp_path / "s.log"
    chunks = _small_log(p)
    s = read_session_log(p)
    assert s.complete and s.note is None
    assert s.chunks == chunks
    assert s.header["ports"] == ["/dev/ttyA", "/dev/ttyB"] and s.header["format_version"] == 1
    assert s.header["baudrate"] == 921600 and s.header["start_time_utc"].endswith("+00:00")
    assert [e.kind for e in s.events] == ["connected", "device-info"]
    assert s.events[1].port_index == 1 and s.events[1].time_s == 0.6
    assert s.end == {"duration_s": 1.0}


def test_cut_at_every_byte_reads_back_the_complete_records(tmp_path):
    p = tmp_path / "s.log"
    chunks = _small_log(p)
    data = p.read_bytes()
    full = parse_session_log(data)
    prev = 0
    for cut in range(1, len(data)):
        s = parse_session_log(data[:cut], name="cut")
        assert not s.complete
        assert s.note, cut
        # exactly a prefix of the chunks, growing with the cut point
        assert s.chunks == full.chunks[: len(s.chunks)]
        assert len(s.chunks) >= prev
        prev = len(s.chunks)
    assert prev == len(chunks)
    s = parse_session_log(data[:-3])
    assert s.note.startswith(f"cut at byte {len(data) - 3}: last record incomplete (")


def test_corrupt_record_is_skipped_and_later_records_kept(tmp_path):
    p = tmp_path / "s.log"
    chunks = _small_log(p)
    data = bytearray(p.read_bytes())
    i = data.index(bytes(range(256))) + 100  # inside the 2nd chunk's payload
    data[i] ^= 0xFF
    s = parse_session_log(bytes(data))
    assert s.complete
    assert s.chunks == [chunks[0], chunks[2], chunks[3]]
    assert "corrupt; skipped" in s.note


def test_not_a_session_log_is_one_line_user_error(tmp_path):
    p = tmp_path / "notes.log"
    p.write_text("hello, this is a text file\n")
    with pytest.raises(UserError, match="not a gyromag session log") as e:
        read_session_log(p)
    assert "\n" not in str(e.value)
    (tmp_path / "empty.log").write_bytes(b"")
    with pytest.raises(UserError, match="empty"):
        read_session_log(tmp_path / "empty.log")
    with pytest.raises(UserError, match="no such file"):
        read_session_log(tmp_path / "missing.log")


def test_writer_never_overwrites_a_recording(tmp_path):
    p = tmp_path / "s.log"
    _small_log(p)
    with pytest.raises(UserError, match="already exists"):
        SessionLogWriter(p, ["x"])
    assert read_session_log(p).complete


def test_data_reaches_the_disk_within_the_flush_interval_without_close(tmp_path):
    p = tmp_path / "s.log"
    w = SessionLogWriter(p, ["x"], flush_interval_s=0.2)
    w.write_chunk(0, 0.1, b"abc" * 10)
    w.maybe_flush()  # just after the header sync: not due yet
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        w.maybe_flush()  # what the reader loop does every iteration
        if len(read_session_log(p).chunks) == 1:
            break
        time.sleep(0.02)
    s = read_session_log(p)  # read while the writer is still open (as after a crash)
    assert s.chunks == [(0, 0.1, b"abc" * 10)] and not s.complete
    assert "no end record" in s.note
    w.close()


def test_two_writer_threads_interleave_whole_records(tmp_path):
    p = tmp_path / "s.log"
    w = SessionLogWriter(p, ["a", "b"], flush_interval_s=0.01)

    def run(port):
        for i in range(2000):
            w.write_chunk(port, i * 1e-3, bytes([port]) * (1 + i % 50))
            w.maybe_flush()

    ts = [threading.Thread(target=run, args=(k,)) for k in (0, 1)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    w.close()
    s = read_session_log(p)
    assert s.complete and s.note is None
    for port in (0, 1):
        mine = [c for c in s.chunks if c[0] == port]
        assert [c[2] for c in mine] == [bytes([port]) * (1 + i % 50) for i in range(2000)]


def test_magic_prefix_is_a_cut_log_not_an_error():
    s = parse_session_log(MAGIC[:5])
    assert s.header == {} and "inside the file magic" in s.note
