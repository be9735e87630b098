"""acquire/sim/blocks.py: a scenario generated and encoded a block of true time at a time gives
the bytes of the whole-trial generate + build_stream (and the same session log), for any block length."""
from __future__ import annotations

import io

import pytest
from gyromag.acquire.sessionlog import read_session_log
from gyromag.acquire.sim import blocks, scenarios
from gyromag.acquire.sim.stream import build_stream, write_session_log


@pytest.mark.parametrize("name,duration_s,fs_hz,overrides", [
    ("walk", 30.0, 1000.0, {}),
    ("session", 40.0, 200.0, {}),
    ("jig-basement", 25.0, 100.0, {"seq_start": 65500}),  # the u16 seq wraps
    ("walk3d-floor28", 12.0, 500.0, {"soft_iron": True}),
    ("static", 11.0, 50.0, {}),
])
def test_blocks_give_the_whole_trials_bytes(name, duration_s, fs_hz, overrides):
    sim = scenarios.generate(name, seed=4, fs_hz=fs_hz, duration_s=duration_s, **overrides)
    whole = build_stream(sim)
    p = scenarios.plan(name, seed=4, fs_hz=fs_hz, duration_s=duration_s, **overrides)
    for block_s in (1.3, 7.0, 1000.0):
        f = io.BytesIO()
        enc = blocks.write_bin(p, f, block_s=block_s)
        assert f.getvalue() == whole.data, block_s
        assert (enc.samples, enc.info_frames) == (sim.samples.shape[0], whole.info_frames)


def test_block_session_log_is_the_whole_trials(tmp_path):
    sim = scenarios.generate("walk", seed=1, fs_hz=200.0, duration_s=20.0)
    write_session_log(build_stream(sim), tmp_path / "a.log", port="sim://walk")
    blocks.write_session_log(scenarios.plan("walk", seed=1, fs_hz=200.0, duration_s=20.0), tmp_path / "b.log",
                             port="sim://walk", block_s=0.77)  # chunks of 5 ms cut by block ends too
    a, b = read_session_log(tmp_path / "a.log"), read_session_log(tmp_path / "b.log")
    assert a.chunks == b.chunks and a.header["ports"] == b.header["ports"] and b.complete


def test_simulate_out_streams_the_same_file(tmp_path):
    from gyromag.viz.cli import main

    out = tmp_path / "w.bin"
    assert main(["simulate", "walk", "--speed", "max", "--out", str(out), "--duration", "15", "--rate", "400",
                 "--seed", "3"]) == 0
    assert out.read_bytes() == build_stream(scenarios.generate("walk", seed=3, fs_hz=400.0, duration_s=15.0)).data
