"""One reader per port: ports are opened exclusively and compared by their resolved device.

Real ptys, real pyserial, the console script in subprocesses.
"""
import os
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest
from gyromag.acquire.reader import PortError, open_port
from gyromag.acquire.sessionlog import read_session_log

GYROMAG = str(Path(sys.executable).with_name("gyromag"))


@pytest.fixture
def pty_link(tmp_path):
    master, slave = os.openpty()
    tty.setraw(slave)
    link = tmp_path / "ttyIMU"
    os.symlink(os.ttyname(slave), link)
    yield link, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_a_second_open_of_one_pty_is_refused(pty_link):
    link, target = pty_link
    first = open_port(str(link))
    try:
        with pytest.raises(PortError, match="busy"):
            open_port(target)
    finally:
        first.close()
    open_port(target).close()  # free again once the first reader closed it


def _events(path) -> list[str]:
    try:
        return [e.kind for e in read_session_log(path).events]
    except Exception:  # not created yet
        return []


def test_two_record_processes_on_one_pty(tmp_path, pty_link):
    link, target = pty_link
    first = subprocess.Popen([GYROMAG, "record", "--port", str(link), "--out", str(tmp_path / "a.log"),
                              "--duration", "20"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 30
        while "connected" not in _events(tmp_path / "a.log") and time.monotonic() < end:
            time.sleep(0.05)
        r = subprocess.run([GYROMAG, "record", "--port", target, "--out", str(tmp_path / "b.log"), "--duration", "1"],
                           capture_output=True, text=True, timeout=30)
        assert first.poll() is None  # the first recording goes on
    finally:
        first.kill()
        first.wait(timeout=10)
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "busy" in lines[0], r.stderr
    assert not (tmp_path / "b.log").exists()


@pytest.mark.parametrize("command", [["record", "--out", "s.log", "--duration", "1"], ["live", "--duration", "1"]])
def test_a_symlink_and_its_target_are_one_port(tmp_path, pty_link, command):
    link, target = pty_link
    r = subprocess.run([GYROMAG, *command, "--port", str(link), "--port", target], capture_output=True, text=True,
                       timeout=30, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "same device" in lines[0], r.stderr
    assert not os.path.exists(tmp_path / "s.log")
