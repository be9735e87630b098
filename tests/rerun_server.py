"""A real rerun server for the tests and benchmarks: rerun 0.41's own binary as a message proxy.

``rerun --port P --save FILE`` listens for SDK connections on ``rerun+http://127.0.0.1:P/proxy``
and streams everything it receives (recording and blueprint stores) into FILE, which
``viz.readback.read_rrd`` then reads with rerun's own reader.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

RERUN = os.path.join(os.path.dirname(sys.executable), "rerun")


def free_port() -> int:
    """A TCP port nothing listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


class RerunServer:
    """``with RerunServer(path) as srv:`` srv.url takes ``--connect``; on leaving, the server is
    stopped (SIGINT, as Ctrl-C) and ``path`` holds what it received."""

    def __init__(self, save_path: str, start_timeout_s: float = 30.0) -> None:
        self.save_path = os.fspath(save_path)
        self.port = free_port()
        self.url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None

    def start(self) -> "RerunServer":
        self.proc = subprocess.Popen([RERUN, "--port", str(self.port), "--save", self.save_path],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     env={**os.environ, "RERUN_ANALYTICS": "0"})
        end = time.monotonic() + self.start_timeout_s
        while not _listening(self.port):
            if self.proc.poll() is not None or time.monotonic() > end:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.poll() is not None else ""
                self.stop()
                raise RuntimeError(f"rerun server did not start on port {self.port}: {err[-500:]}")
            time.sleep(0.1)
        return self

    def stop(self, timeout_s: float = 20.0) -> int | None:
        """Ctrl-C the server (it closes the file) and wait; killed if it does not end in time."""
        p = self.proc
        if p is None or p.poll() is not None:
            return None if p is None else p.returncode
        p.send_signal(signal.SIGINT)
        try:
            return p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(timeout=timeout_s)

    def __enter__(self) -> "RerunServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
