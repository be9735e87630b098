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


def native_rerun() -> str:
    """rerun's own binary itself (``.venv/bin/rerun`` is a Python wrapper that SIGKILLs it on Ctrl-C,
    which would cut the received file short)."""
    import rerun_cli

    return os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")


def free_port() -> int:
    """A TCP port nothing listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _default_sigint() -> None:
    """In the server process before exec: Ctrl-C ends it (background jobs start with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def stop_pid(pid: int, timeout_s: float = 30.0) -> None:
    """Ctrl-C a server started elsewhere (by its pid) and wait until it has ended; SIGKILL after
    ``timeout_s``."""
    def alive() -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    if not alive():
        return
    os.kill(pid, signal.SIGINT)
    end = time.monotonic() + timeout_s
    while alive():
        if time.monotonic() > end:
            os.kill(pid, signal.SIGKILL)
            return
        time.sleep(0.1)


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
        self.proc = subprocess.Popen([native_rerun(), "--port", str(self.port), "--save", self.save_path],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     env={**os.environ, "RERUN_ANALYTICS": "0"}, preexec_fn=_default_sigint)
        end = time.monotonic() + self.start_timeout_s
        while not _listening(self.port):
            if self.proc.poll() is not None or time.monotonic() > end:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.poll() is not None else ""
                self.stop()
                raise RuntimeError(f"rerun server did not start on port {self.port}: {err[-500:]}")
            time.sleep(0.1)
        return self

    def stop(self, timeout_s: float = 30.0) -> int | None:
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
