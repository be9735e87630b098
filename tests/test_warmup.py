"""The kernels compiled ahead (viz/warmup.py): every kernel's source is in a group, a group is
compiled again when its sources change, a command whose kernels are compiled says nothing, and a
first run says that it compiles and about how long (the compile itself: benchmarks/bench_first_run.py)."""
from __future__ import annotations

import io
import os
from pathlib import Path

from gyromag.viz import warmup

ROOT = Path(__file__).resolve().parents[1]


def test_every_module_with_kernels_is_in_a_group():
    grouped = {f for files, _, _ in warmup.GROUPS.values() for f in files}
    with_numba = {str(f.relative_to(ROOT)) for pkg in ("acquire", "calib", "fusion") for f in (ROOT / pkg).rglob("*.py")
                  if "import numba" in f.read_text() or "from numba" in f.read_text()}
    assert with_numba <= grouped, sorted(with_numba - grouped)
    assert all(set(g) <= set(warmup.GROUPS) for g in warmup.COMMAND_GROUPS.values())


def test_a_changed_source_is_compiled_again(tmp_path, monkeypatch):
    src = tmp_path / "kernel.py"
    src.write_text("x = 1\n")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(warmup, "_ROOT", str(tmp_path))
    monkeypatch.setattr(warmup, "GROUPS", {"k": (("kernel.py",), ("acquire",), 3)})
    monkeypatch.setattr(warmup, "COMMAND_GROUPS", {"process": ("k",)})
    ran = []
    monkeypatch.setattr(warmup, "_run_stage", lambda stage, work: ran.append(stage))
    err = io.StringIO()
    warmup.ensure_compiled("process", err)
    assert ran == ["acquire"] and warmup.missing(["k"]) == []
    assert err.getvalue().startswith("gyromag: compiling the numerical kernels (k): about 3 s on a 2-core machine")
    warmup.ensure_compiled("process", err)  # compiled: nothing to do
    assert ran == ["acquire"]
    src.write_text("x = 22\n")
    os.utime(src, ns=(1, 1))
    assert warmup.missing(["k"]) == ["k"]


def test_two_checkouts_of_the_same_sources_keep_their_own_stamps(tmp_path, monkeypatch):
    """Two clones of one commit share the kernel cache folder (it is named by the sources'
    digest), but numba caches each source path's kernels apart: each checkout's stamp is its own,
    so neither takes the other's kernels for compiled, nor recompiles after the other did (two
    clones' test runs at once printed "compiling" in one-line error tests)."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(warmup, "GROUPS", {"k": (("kernel.py",), ("acquire",), 3)})
    monkeypatch.setattr(warmup, "COMMAND_GROUPS", {"process": ("k",)})
    ran = []
    monkeypatch.setattr(warmup, "_run_stage", lambda stage, work: ran.append(stage))
    roots = []
    for name, t_ns in (("a", 1), ("b", 2)):  # the same file, cloned at another time
        (tmp_path / name).mkdir()
        (tmp_path / name / "kernel.py").write_text("x = 1\n")
        os.utime(tmp_path / name / "kernel.py", ns=(t_ns, t_ns))
        roots.append(str(tmp_path / name))
    for root in roots:
        monkeypatch.setattr(warmup, "_ROOT", root)
        assert warmup.missing(["k"]) == ["k"]  # b's kernels are not a's
        warmup.ensure_compiled("process", io.StringIO())
    for root in roots:
        monkeypatch.setattr(warmup, "_ROOT", root)
        assert warmup.missing(["k"]) == []  # a's stamp outlived b's compile
    assert ran == ["acquire", "acquire"]


def test_a_compiled_command_says_nothing():
    err = io.StringIO()  # tests/conftest.py compiled them before the first test
    for command in ("process", "export", "ports"):
        warmup.ensure_compiled(command, err)
    assert err.getvalue() == ""


def test_making_a_calibrator_compiles_nothing():
    """gyromag compile's calib stages compile the calibrator's two steps one per process (each
    alone under ~410 MB); making a calibrator (for its argument types) must not compile its whole
    loop at once (598 MB, when its kernels were picked in __init__)."""
    import subprocess
    import sys

    code = ("from gyromag.calib import make_calibrator\n"
            "from gyromag.calib import production_core as core\n"
            "cal = make_calibrator('ekf', 100.0)\n"
            "print(len(core.update.signatures), len(core._coarse_step.signatures), len(core._ekf_step.signatures))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["0", "0", "0"], out
