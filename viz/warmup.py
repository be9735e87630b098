"""Compiling the numerical kernels ahead: ``gyromag compile``, and every command's first run.

numba compiles a kernel on its first call and caches it (in gyromag.kernel_cache_dir()). Compiled
inside the command that first needs them, the kernels cost that command a minute and over 1 GB of
memory (1.1 GB for ``process`` on 20 min: numba holds every compiled function's LLVM module until
the process ends, and the calibrator's loop alone, compiled in one go, peaks at 560 MB), and the
command says nothing meanwhile. So a command whose kernels are not compiled yet says so, with
about how long it takes, and compiles them first in stages, each a process of its own (300-410 MB
each): the kernels of acquire/, the calibrator's coarse and EKF steps, the rest of calib/, our
orientation filter, the rest of fusion/. Each stage runs the real code paths on a short synthetic
walk, so the kernels are compiled with the types the commands use; the command then loads them
from the cache. ``gyromag compile`` (the README's set-up runs it) does the same for every command.

Whether a group of kernels is compiled is told by a stamp in the cache folder, written when its
stages succeed: the source files its kernels are made of (size and modification time), numba's
and Python's versions. A changed kernel source (a new cache folder), a new numba, or a removed
cache means compiling again. A stage that fails is a one-line warning: the command then compiles
as it goes. The stages themselves are in viz/warmup_stages.py.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

#: The kernel groups: the source files their compiled code is made of (relative to the package;
#: tests/test_import_layers.py checks that every module importing numba is in one), the stages
#: that compile them, and about how long those take on a 2-core machine (s).
GROUPS = {
    "acquire": (("acquire/crc.py", "acquire/decoder.py", "acquire/jitmath.py", "acquire/recwalk.py",
                 "acquire/samples.py"), ("acquire",), 7),
    "calib": (("calib/coarse.py", "calib/coverage.py", "calib/ekf_forms.py", "calib/epochs.py", "calib/latency.py",
               "calib/production.py", "calib/production_core.py", "calib/production_state.py", "calib/settings.py"),
              ("calib-coarse", "calib-ekf", "calib"), 40),
    "fusion": (("fusion/clock.py", "fusion/knee.py", "fusion/orientation.py", "fusion/segment.py"),
               ("fusion-ekf", "fusion"), 25),
}

#: The groups each command's kernels are in (a command not named here runs none).
COMMAND_GROUPS = {
    "simulate": ("acquire",), "export": ("acquire",), "record": ("acquire",),
    "calibrate": ("acquire", "calib"),
    "process": ("acquire", "calib", "fusion"), "replay": ("acquire", "calib", "fusion"),
    "live": ("acquire", "calib", "fusion"), "demo": ("acquire", "calib", "fusion"),
    "reproduce": ("acquire", "calib", "fusion"), "compile": ("acquire", "calib", "fusion"),
}

_IN_STAGE = "GYROMAG_COMPILE_STAGE"  # set in a stage's process: its commands do not start stages of their own
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the gyromag package


def stamp_path() -> str:
    """Where the stamps are kept: in numba's cache folder (NUMBA_CACHE_DIR, which importing gyromag
    sets to gyromag.kernel_cache_dir(), named by a digest of the kernels' sources), else beside the
    package's own ``__pycache__`` (an unwritable home)."""
    d = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(_ROOT, "__pycache__")
    return os.path.join(d, "gyromag-compiled.json")


def fingerprint(group: str) -> str:
    """The group's sources (size, modification time), numba's and Python's versions, as one string."""
    import numba

    parts = [numba.__version__, sys.version.split()[0]]
    for rel in GROUPS[group][0]:
        try:
            st = os.stat(os.path.join(_ROOT, rel))
            parts.append(f"{rel}:{st.st_size}:{st.st_mtime_ns}")
        except OSError:
            parts.append(f"{rel}:missing")
    return "|".join(parts)


def _stamps() -> dict:
    try:
        with open(stamp_path()) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def _key(group: str) -> str:
    """A group's stamp in this checkout: numba caches each source path's kernels apart (under the
    cache folder, by the file's path), so two checkouts of the same sources share the folder but
    not their compiled kernels, and one stamp per group made each say the other's were compiled
    or, their files' times differing, compile again at every command that followed the other's."""
    return f"{group} {_ROOT}"


def missing(groups) -> list[str]:
    """The groups among ``groups`` whose kernels are not compiled for the sources as they are now."""
    have = _stamps()
    return [g for g in groups if have.get(_key(g)) != fingerprint(g)]


def estimate_s(groups) -> float:
    """About how long compiling ``groups`` takes on a 2-core machine (s)."""
    return float(sum(GROUPS[g][2] for g in groups))


def ensure_compiled(command: str, err=None) -> None:
    """Called before ``command`` runs: compile the kernels it needs if they are not yet (saying
    so, and how long it takes, on ``err``, default stderr). Quick when they are (a few stats)."""
    if os.environ.get(_IN_STAGE):
        return
    todo = missing(COMMAND_GROUPS.get(command, ()))
    if todo:
        compile_groups(todo, err or sys.stderr)


def compile_groups(groups, err) -> bool:
    """Run the stages of ``groups`` (each in a process of its own) and stamp each group that
    compiled; returns whether all did."""
    t0 = time.monotonic()
    est = estimate_s(groups)
    err.write(f"gyromag: compiling the numerical kernels ({', '.join(groups)}): about {est:.0f} s on a "
              f"2-core machine, once (cached afterwards)\n")
    err.flush()
    with tempfile.TemporaryDirectory(prefix="gyromag-compile-") as work:
        for g in groups:
            for stage in GROUPS[g][1]:
                failure = _run_stage(stage, work)
                if failure:
                    err.write(f"gyromag: warning: compiling the kernels ahead failed at stage {stage} ({failure}); "
                              "they are compiled as they are needed\n")
                    return False
            _stamp(g)
    err.write(f"gyromag: compiled in {time.monotonic() - t0:.0f} s\n")
    err.flush()
    return True


def _run_stage(stage: str, work: str) -> str | None:
    """One stage in a process of its own; returns None, or why it failed (one line)."""
    env = dict(os.environ, **{_IN_STAGE: stage})
    p = subprocess.run([sys.executable, "-m", "gyromag.viz.warmup_stages", stage, work], env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if p.returncode == 0:
        return None
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else f"exit {p.returncode}"


def _stamp(group: str) -> None:
    path = stamp_path()
    have = _stamps()
    have[_key(group)] = fingerprint(group)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.partial"
    with open(tmp, "w") as f:
        json.dump(have, f, indent=1)
    os.replace(tmp, path)
