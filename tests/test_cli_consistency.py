"""One name per option across commands, and gyromag's own outputs accepted as inputs."""
from __future__ import annotations

import subprocess
import sys

import numpy as np

CLI = [sys.executable, "-c", "import sys; from viz.cli import main; sys.exit(main())"]


def _run(*args, timeout=240):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=timeout)


def test_sample_rate_is_rate_in_simulate_and_live_and_fs_still_parses():
    from viz.cli import build_parser

    p = build_parser()
    assert p.parse_args(["simulate", "walk", "--rate", "200"]).rate == 200
    assert p.parse_args(["live", "--simulate", "walk", "--rate", "200"]).rate == 200
    assert p.parse_args(["live", "--simulate", "walk", "--fs", "250"]).rate == 250  # hidden old name
    live_help = _run("live", "--help").stdout
    assert "--rate HZ" in live_help and "--fs" not in live_help


def test_rate_errors_name_the_option_in_one_line(tmp_path):
    for args, msg in ((["live", "--port", tmp_path / "nope", "--rate", "100"], "--rate only applies to --simulate"),
                      (["live", "--simulate", "walk", "--fs", "0"], "--rate must be between")):
        r = _run(*args)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and msg in r.stderr, r.stderr
