"""SIGTERM is handled as Ctrl-C by every command: files closed, links removed, exit 130.

The console script in a subprocess; rerun's own CLI verifies the .rrd.
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

GYROMAG = str(Path(sys.executable).with_name("gyromag"))


def _verify_rrd(path) -> subprocess.CompletedProcess:
    # plain `rrd verify` in rerun 0.41 asks for the footer that a finalised .rrd has
    return subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True,
                          text=True, timeout=60)


def test_sigterm_on_simulate_removes_its_pty_link():
    for sig in (signal.SIGTERM, signal.SIGINT):
        p = subprocess.Popen([GYROMAG, "simulate", "walk"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            path = p.stdout.readline().strip()
            assert path.endswith("gyromag-sim-ttyIMU0") and os.path.lexists(path)
            p.send_signal(sig)
            _, err = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                p.kill()
        assert p.returncode == 130, (sig, err)
        assert not os.path.lexists(path)
        assert not os.path.exists(os.path.dirname(path))
        assert err.strip() == "gyromag: interrupted"


def test_sigterm_on_replay_is_ctrl_c_and_leaves_no_half_written_rrd(tmp_path):
    """SIGTERM is Ctrl-C: exit 130, no traceback, and the .rrd, written under a temporary name
    until the replay completes, is not left behind looking valid (the atomic-output rule)."""
    walk = tmp_path / "w.bin"
    subprocess.run([GYROMAG, "simulate", "walk", "--duration", "30", "--speed", "max", "--out", str(walk)],
                   check=True, capture_output=True, timeout=60)
    d = tmp_path / "out"
    d.mkdir()
    rrd = d / "w.rrd"
    p = subprocess.Popen([GYROMAG, "replay", str(walk), "--speed", "1", "--save", str(rrd)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        grown = lambda: any(f.name.endswith(".partial") and f.stat().st_size > 50_000 for f in d.iterdir())  # noqa: E731
        while time.monotonic() < end and not grown():
            time.sleep(0.1)  # replaying at real time: rows reach the temporary file every second
        assert grown()
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert list(d.iterdir()) == []


def test_a_signal_inside_numbas_compiler_lock_waits_until_it_is_free():
    """A kernel's first call compiles it or loads it through LLVM, which calls back into Python
    by ctypes under numba's compiler lock: a KeyboardInterrupt raised there is ignored and LLVM
    crashes (a SIGTERM on replay gave exit -11). Inside the lock the signal is held; it is
    raised once the lock is free."""
    from numba.core.compiler_lock import global_compiler_lock

    from gyromag.viz.boundary import sigterm_as_sigint

    with sigterm_as_sigint():
        with global_compiler_lock:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(20):
                time.sleep(0.01)  # bytecodes run: the handler has been called, and raised nothing
        with pytest.raises(KeyboardInterrupt):
            for _ in range(200):
                time.sleep(0.01)
    with sigterm_as_sigint():
        with pytest.raises(KeyboardInterrupt):  # outside the lock: at once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
