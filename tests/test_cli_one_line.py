"""Every way a command can fail gives one line and an exit code, never a traceback (viz/boundary.py).

Bad arguments, outputs that cannot be written (a missing folder, /dev/full, a real full disk on a
tiny tmpfs where this machine lets the test mount one), and the boundary itself.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest
from gyromag.acquire.errors import UserError
from gyromag.viz.boundary import run_handler
from gyromag.viz.cli import main

GYROMAG = str(Path(sys.executable).with_name("gyromag"))


def _one_line(code, err, expect_code=2) -> str:
    assert code == expect_code, (code, err)
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _main(capsys, *argv) -> str:
    try:
        code = main(list(map(str, argv)))
    except SystemExit as e:  # argparse
        code = e.code
    return _one_line(code, capsys.readouterr().err)


@pytest.fixture(scope="module")
def walk_bin(tmp_path_factory):
    p = tmp_path_factory.mktemp("in") / "walk.bin"
    assert main(["simulate", "walk", "--duration", "20", "--speed", "max", "--out", str(p)]) == 0
    return p


@pytest.mark.parametrize("argv, expect", [
    (["record", "--port", "/dev/null", "--out", "x.log", "--baud", "1000000000000"], "--baud"),
    (["live", "--simulate", "walk", "--duration", "1", "--baud", "1000000000000"], "--baud"),
    (["record", "--port", "/dev/null", "--out", "x.log", "--baud", "fast"], "--baud"),
    (["simulate", "walk", "--duration", "inf", "--out", "x.bin"], "finite"),
    (["simulate", "walk", "--duration", "1e9", "--out", "x.bin"], "samples per sensor"),
    (["simulate", "walk", "--rate", "0", "--out", "x.bin"], "0 Hz"),
    (["live", "--simulate", "walk", "--duration", "inf"], "finite"),
    (["record", "--out", "x.log"], "--port"),
    (["export"], "required"),
    (["nosuchcommand"], "invalid choice"),
])
def test_bad_arguments_are_one_line(argv, expect, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert expect in _main(capsys, *argv)
    assert not os.listdir(tmp_path)  # nothing was written


def test_replay_speed_0_is_refused(walk_bin, capsys):
    assert "--speed 0" in _main(capsys, "replay", walk_bin, "--speed", "0", "--save", walk_bin.with_suffix(".rrd"))


@pytest.mark.parametrize("out", ["/dev/full", "/dev/full/sub/c.json", "/proc/no/such/dir/c.json"])
def test_unwritable_outputs_are_one_line_naming_the_file(walk_bin, capsys, out):
    for argv in (["calibrate", walk_bin, "--out", out], ["export", walk_bin, "--out", out],
                 ["replay", walk_bin, "--speed", "max", "--save", out], ["simulate", "static", "--duration", "2",
                                                                         "--speed", "max", "--out", out]):
        line = _main(capsys, *argv)
        assert out in line or os.path.dirname(out) in line, (argv, line)


def test_live_save_and_reproduce_out_to_unwritable_places(capsys):
    assert "/dev/full" in _main(capsys, "live", "--simulate", "walk", "--duration", "1", "--save", "/dev/full")
    assert "/dev/full" in _main(capsys, "reproduce", "exp1", "--quick", "--out", "/dev/full/x")


# --- a real full disk ----------------------------------------------------------------------------
@pytest.fixture
def tiny_disk(tmp_path):
    """A mounted tmpfs of a given size (needs the right to mount, as root in a container)."""
    mounts = []

    def make(size_kb: int) -> Path:
        d = tmp_path / f"disk{len(mounts)}"
        d.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(d)], capture_output=True)
        if r.returncode != 0:
            pytest.skip("cannot mount a tmpfs here (not root)")
        mounts.append(d)
        return d

    yield make
    for d in mounts:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(d: Path) -> None:
    fd = os.open(d / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError:  # ENOSPC: the disk is full
        pass
    finally:
        os.close(fd)


def _run(*argv, timeout=120):
    return subprocess.run([GYROMAG, *map(str, argv)], capture_output=True, text=True, timeout=timeout)


def test_a_full_disk_is_one_line_for_every_command(walk_bin, tiny_disk):
    full = tiny_disk(64)
    _fill(full)
    cases = [("export", walk_bin, "--out", full / "s.csv"), ("process", walk_bin, "--out", full / "p"),
             ("simulate", "walk", "--duration", "20", "--speed", "max", "--out", full / "w.bin"),
             ("calibrate", walk_bin, "--out", full / "c.json"),
             ("replay", walk_bin, "--speed", "max", "--save", full / "r.rrd"),
             ("demo", "--duration", "2", "--out", full / "demo"),
             ("reproduce", "exp1", "--quick", "--out", full / "rep")]
    for argv in cases:
        r = _run(*argv)
        line = _one_line(r.returncode, r.stderr)
        assert "No space left on device" in line and str(full) in line, (argv, line)


def test_a_disk_that_fills_while_replay_writes_the_rrd(tmp_path, tiny_disk):
    walk = tmp_path / "w.bin"
    assert main(["simulate", "walk", "--duration", "180", "--speed", "max", "--out", str(walk)]) == 0
    d = tiny_disk(1100)  # room for the start of the .rrd, not for all of it
    r = _run("replay", walk, "--speed", "max", "--save", d / "r.rrd")
    line = _one_line(r.returncode, r.stderr)
    assert "No space left on device" in line and "r.rrd" in line


# --- the boundary ---------------------------------------------------------------------------------
def _raises(exc):
    def handler(args):
        raise exc
    return handler


def test_the_boundary_turns_each_kind_of_failure_into_one_line(capsys):
    assert run_handler(_raises(UserError("bad input")), None) == 2
    assert capsys.readouterr().err == "gyromag: error: bad input\n"
    assert run_handler(_raises(OSError(28, "No space left on device", "/data/out.csv")), None) == 2
    assert capsys.readouterr().err == "gyromag: error: /data/out.csv: No space left on device\n"
    assert run_handler(_raises(KeyboardInterrupt()), None) == 130
    assert capsys.readouterr().err == "gyromag: interrupted\n"
    assert run_handler(_raises(BrokenPipeError()), None) == 0


def test_a_bug_is_one_line_and_its_traceback_is_saved(capsys):
    def buggy(args):
        return {}["missing key"]

    assert run_handler(buggy, None) == 1
    line = _one_line(1, capsys.readouterr().err, expect_code=1)
    assert line.startswith("gyromag: internal error: KeyError")
    path = line.split("traceback saved to ")[1].split(";")[0]
    try:
        text = Path(path).read_text()
        assert "Traceback" in text and "buggy" in text and "KeyError" in text
    finally:
        os.remove(path)
