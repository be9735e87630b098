"""The one error boundary of every gyromag command (viz/cli.py runs each handler through it).

- ``UserError``: one line on stderr, exit 2.
- ``OSError`` (a file that cannot be read or written, a full disk): one line naming the file, exit 2.
- Ctrl-C, and SIGTERM (handled as Ctrl-C): "interrupted", exit 130; the handler closed its files.
- Anything else is a bug: one short line and the traceback saved to a file whose path is given,
  exit 1. Never a raw traceback.
"""
from __future__ import annotations

import os
import signal
import sys
import tempfile
import threading
import time
import traceback

from gyromag.acquire.errors import UserError

EXIT_USER = 2
EXIT_INTERRUPTED = 130
EXIT_INTERNAL = 1


def os_error_line(e: OSError) -> str:
    """'<file>: <reason>' for an OSError (the file is named when the error carries it)."""
    reason = e.strerror or str(e) or type(e).__name__
    name = e.filename if e.filename is not None else None
    return f"{name}: {reason}" if name is not None else f"{reason} (while reading or writing a file)"


def save_traceback(exc: BaseException) -> str | None:
    """Write ``exc``'s traceback to a new file in the temp folder; its path, or None if that failed."""
    stamp = time.strftime("%Y%m%dT%H%M%S")
    try:
        fd, path = tempfile.mkstemp(prefix=f"gyromag-crash-{stamp}-", suffix=".txt")
        with os.fdopen(fd, "w") as f:
            f.write(f"gyromag {' '.join(sys.argv[1:])}\n")
            f.write("".join(traceback.format_exception(exc)))
        return path
    except OSError:
        return None


def _numba_lock():
    """numba's global compiler lock, if numba is loaded (else None)."""
    m = sys.modules.get("numba.core.compiler_lock")
    return m.global_compiler_lock if m is not None else None


_resending = threading.Event()


def _interrupt(signum, frame):
    """Ctrl-C and SIGTERM: KeyboardInterrupt, except inside numba's compiler lock (a kernel's
    first call in a process, which compiles it or loads it from the cache through LLVM). LLVM
    calls back into Python there by ctypes, which ignores an exception raised in the callback,
    and LLVM goes on with a broken buffer: a segfault (exit -11, seen on a SIGTERM during a
    replay). There the signal is sent again once the lock is free."""
    lock = _numba_lock()
    if lock is None or not lock.is_locked():  # is_locked: held by this (the main) thread
        raise KeyboardInterrupt
    if _resending.is_set():
        return

    def resend():  # the lock is free once this thread can take it
        while not lock._lock.acquire(timeout=0.05):
            pass
        lock._lock.release()
        _resending.clear()
        os.kill(os.getpid(), signum)

    _resending.set()
    threading.Thread(target=resend, name="gyromag-signal", daemon=True).start()


class sigterm_as_sigint:
    """SIGTERM (kill, a service manager, timeout) raises KeyboardInterrupt as Ctrl-C does, so every
    command's Ctrl-C path (files closed, links removed, .rrd finalised) also runs on SIGTERM; both
    wait while numba compiles or loads a kernel (_interrupt)."""

    def __enter__(self):
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, _interrupt)
        return self

    def __exit__(self, *exc):
        for sig, h in self._old.items():
            signal.signal(sig, h)
        return False


class signals_ignored:
    """Ctrl-C and SIGTERM are ignored inside (a second Ctrl-C while shutting down must not cut the
    session log or the .rrd short); in the main thread only."""

    def __enter__(self):
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, signal.SIG_IGN)
        return self

    def __exit__(self, *exc):
        for sig, h in self._old.items():
            signal.signal(sig, h)
        return False


def run_handler(func, args) -> int:
    """Run one command's handler; every way it can end becomes an exit code and at most one line."""
    try:
        with sigterm_as_sigint():
            return int(func(args) or 0)
    except UserError as e:
        return _say(f"gyromag: error: {e}", EXIT_USER)
    except KeyboardInterrupt:
        return _say("gyromag: interrupted", EXIT_INTERRUPTED)
    except BrokenPipeError:  # the reader of our stdout went away (| head): not an error
        return 0
    except OSError as e:
        return _say(f"gyromag: error: {os_error_line(e)}", EXIT_USER)
    except Exception as e:
        path = save_traceback(e)
        where = f"traceback saved to {path}" if path else "the traceback could not be saved"
        return _say(f"gyromag: internal error: {type(e).__name__}: {_first_line(e)} ({where}; please report it)",
                    EXIT_INTERNAL)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0][:200] if text else ""


def _say(line: str, code: int) -> int:
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    return code
