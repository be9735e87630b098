"""SyntheticDevice through a real pty and real pyserial; the simulate CLI."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import serial
from gyromag.acquire.decoder import FrameDecoder, decode_bytes
from gyromag.acquire.errors import UserError
from gyromag.acquire.sim import cli, scenarios
from gyromag.acquire.sim.device import DeviceSettings, SyntheticDevice
from gyromag.acquire.sim.faults import parse_faults
from gyromag.acquire.sim.stream import build_stream
from gyromag.acquire.wire import DEFAULT_SCALES, quantise

SC = DEFAULT_SCALES


def _read_for(port, seconds, dec, chunks):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        b = port.read(4096)
        if b:
            chunks.append(dec.feed(b, time.monotonic()))


def _key(a):
    return a["sensor_id"].astype(np.int64) << 40 | a["seq"]


def test_pty_streams_the_scenario_in_real_time():
    sim = scenarios.generate("walk", duration_s=20.0)
    with SyntheticDevice(sim) as dev:
        assert os.path.islink(dev.port_path) and os.readlink(dev.port_path).startswith("/dev/pts/")
        port = serial.serial_for_url(dev.port_path, baudrate=921600, timeout=0.02)
        dec, chunks = FrameDecoder(), []
        t0 = time.monotonic()
        _read_for(port, 1.0, dec, chunks)
        elapsed = time.monotonic() - t0
        port.close()
        assert not dev.done.is_set()
    out = np.concatenate(chunks)
    # real time: ~100 Hz per sensor, two sensors
    assert 0.7 * 200 * elapsed < out.shape[0] < 1.3 * 200 * elapsed + 10
    assert set(np.unique(out["sensor_id"])) == {1, 2}
    assert dec.counters.crc_fail == 0 and dec.counters.gaps == 0
    # every decoded sample is the simulated one, quantised
    s = sim.samples
    lookup = {k: i for i, k in enumerate(_key(s).tolist())}
    idx = np.array([lookup[k] for k in _key(out).tolist()])
    ref = s[idx]
    np.testing.assert_array_equal(out["device_time_us"], ref["device_time_us"])
    for f, per, phys in (("acc_g", SC.acc_g_per_lsb, SC.acc_g), ("gyro_dps", SC.gyro_dps_per_lsb, SC.gyro_dps),
                         ("mag_uT", SC.mag_uT_per_lsb, SC.mag_uT)):
        np.testing.assert_array_equal(out[f], phys(quantise(ref[f], per)))
    # arrival paced by the scenario clock: host time span ~ device time span
    s1 = out[out["sensor_id"] == 1]
    span_dev = s1["device_time_s"][-1] - s1["device_time_s"][0]
    span_host = s1["host_time_s"][-1] - s1["host_time_s"][0]
    assert abs(span_dev - span_host) < 0.1


def test_disconnect_keeps_the_port_path_and_comes_back():
    sim = scenarios.generate("jig-park", duration_s=6.0)
    faults = parse_faults("disconnect=1.0+0.8")
    st = build_stream(sim, faults)
    dev = SyntheticDevice(st).start()
    try:
        path = dev.port_path
        port = serial.serial_for_url(path, timeout=0.02)
        dec, chunks = FrameDecoder(), []
        saw_error = saw_missing = False
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            try:
                b = port.read(4096)
                if b:
                    chunks.append(dec.feed(b, time.monotonic()))
            except serial.SerialException:
                saw_error = True
                port.close()
                while time.monotonic() < t_end:  # reopen the same path, as a reader thread would
                    saw_missing |= not os.path.exists(path)
                    try:
                        port = serial.serial_for_url(path, timeout=0.02)
                        break
                    except serial.SerialException:
                        time.sleep(0.02)
        port.close()
        assert saw_error and saw_missing and dev.counters.disconnects == 1
        assert os.path.islink(path)
    finally:
        dev.stop()
    assert not os.path.lexists(path)
    out = np.concatenate(chunks)
    t = out["device_time_s"]
    assert t.min() < 1.0 and t.max() > 2.5  # frames from before and after the disconnect
    assert not np.any((t >= 1.0) & (t < 1.8))  # nothing while unplugged
    assert dec.counters.gaps >= 80  # ~0.8 s at 100 Hz lost, seq continues across the gap
    assert dec.counters.crc_fail == 0


def test_writes_never_block_without_a_reader():
    sim = scenarios.generate("walk", duration_s=40.0)
    dev = SyntheticDevice(sim, settings=DeviceSettings(speed=40.0, linger_s=0.0)).start()
    try:
        assert dev.done.wait(5.0), "device thread stuck writing to an unread pty"
        assert dev.counters.bytes_dropped > 0
        assert dev.counters.bytes_written + dev.counters.bytes_dropped <= dev.counters.stream_bytes
    finally:
        dev.stop()


def _parser():
    p = argparse.ArgumentParser(prog="gyromag")
    cli.register(p.add_subparsers(dest="command"))
    return p


def test_cli_out_file_is_the_device_stream(tmp_path):
    out, truth = tmp_path / "w.bin", tmp_path / "w.npz"
    args = _parser().parse_args(["simulate", "walk-basement", "--speed", "max", "--out", str(out), "--truth",
                                 str(truth), "--duration", "5", "--rate", "200", "--seed", "3", "--faults",
                                 "drop=0.01,seed=2", "--soft-iron"])
    assert args.func(args) == 0
    sim = scenarios.generate("walk-basement", seed=3, fs_hz=200, duration_s=5, soft_iron=True)
    assert out.read_bytes() == build_stream(sim, parse_faults("drop=0.01,seed=2")).data
    t = scenarios.load_truth(truth)
    assert t.fs_hz == 200 and np.array_equal(t.truth[1].soft_iron, sim.truth[1].soft_iron)
    samples, dec = decode_bytes(out.read_bytes())
    assert dec.counters.gaps > 0 and samples.shape[0] == sim.samples.shape[0] - dec.counters.gaps


@pytest.mark.parametrize("argv,msg", [
    (["simulate", "walk", "--speed", "max"], "--out"),
    (["simulate", "treadmill"], "jig-park"),
    (["simulate", "walk", "--speed", "0"], "--speed"),
    (["simulate", "walk", "--faults", "spark=1"], "unknown fault"),
])
def test_cli_errors_are_one_line(argv, msg):
    args = _parser().parse_args(argv)
    with pytest.raises(UserError, match=msg) as e:
        args.func(args)
    assert "\n" not in str(e.value)


def test_cli_prints_the_port_and_streams(tmp_path):
    code = ("import argparse, sys; from gyromag.acquire.sim import cli; p = argparse.ArgumentParser(); "
            "cli.register(p.add_subparsers()); a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))")
    proc = subprocess.Popen([sys.executable, "-c", code, "simulate", "static", "--duration", "2", "--speed", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.endswith("gyromag-sim-ttyIMU0")
        port = serial.serial_for_url(path, timeout=0.02)
        dec, chunks = FrameDecoder(), []
        _read_for(port, 0.5, dec, chunks)
        port.close()
        assert dec.counters.samples > 50  # 2x real time at 100 Hz
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()
    assert not os.path.lexists(path)
