"""Screenshots of what a user sees: the real rerun viewer, headless, on the demo's recording.

Runs the demo (``gyromag demo``'s session, 60 s in real time) into a temporary directory, or
takes an existing demo recording (``--rrd``), opens it in rerun 0.41's own viewer started
headless (software Vulkan is enough: Debian's mesa-vulkan-drivers; about 3 minutes in all), and for each moment that
matters records the demo up to that moment (so every pane shows what it showed live then) and
saves a PNG of it:

    demo-calibrating.png   14 s: the sensors turned in their XY, then YZ planes (raw ellipses)
    demo-converged.png     22 s: after convergence, the ZX plane (corrected unit circles)
    demo-walking.png       45 s: mid-walk (the knee angle, the points on the unit circles)
    demo-opened.png        the first screen of the saved recording, as ``rerun demo.rrd`` shows it

    .venv/bin/python benchmarks/screenshots.py [--out docs/img] [--rrd out/demo/demo.rrd]

Regenerate them whenever the layout (viz/blueprint.py) or the logging changes; docs/viewer.md
and the README show them.
"""
from __future__ import annotations

import argparse
import io
import os
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))


#: (file stem, host time of the time cursor in s or None for the viewer's own first screen, what it shows)
MOMENTS = (
    ("demo-calibrating", 14.0, "calibrating: turned in the XY, then the YZ plane"),
    ("demo-converged", 22.0, "after convergence: the ZX plane, corrected points on the unit circle"),
    ("demo-walking", 45.0, "mid-walk: the knee angle"),
    ("demo-opened", None, "the saved recording as it opens"),
)
LOAD_WAIT_S = 4.0  # the headless viewer (software Vulkan) loads the file and paints before the shot


def record_demo(out_dir: str, duration_s: float) -> str:
    """The demo's live session (the pty, the serial reader, the pipeline) into out_dir/demo.rrd."""
    from gyromag.viz.commands import DEMO_SCENARIO, run_live
    from gyromag.viz.recording import SinkChoice

    rrd = os.path.join(out_dir, "demo.rrd")
    print(f"screenshots: recording the demo for {duration_s:g} s (real time) ...", flush=True)
    run_live(None, DEMO_SCENARIO, os.path.join(out_dir, "session.log"), SinkChoice("save", rrd), duration_s,
             out=io.StringIO())
    return rrd


def shoot_one(source: str, path: str) -> None:
    """Open ``source`` in a fresh headless viewer (nothing hovered or selected), wait, save ``path``."""
    from rerun.experimental import ViewerClient
    from rerun_server import free_port, native_rerun

    viewer = ViewerClient.spawn(headless=True, port=free_port(), hide_welcome_screen=True, detach_process=False,
                                executable_path=native_rerun())
    try:
        viewer.open([os.path.abspath(source)])
        time.sleep(LOAD_WAIT_S)
        viewer.save_screenshot(path)
    finally:
        viewer.quit()


def shoot(full_rrd: str, out_dir: str, work_dir: str) -> list[str]:
    """One PNG per moment, from rerun's own viewer run headless and driven by its ViewerClient.
    A moment's recording is the demo run for that long (the same seeded session, cut there: every
    pane shows what it showed live then; the stored blueprint follows the newest data, so the
    time cursor is at the end). ``rerun rrd split`` would cut a file too, but rerun 0.41 drops the
    static colours of the all-static entities (the unit circle and sphere) in its parts."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for stem, t_s, what in MOMENTS:
        rrd = full_rrd if t_s is None else record_demo(tempfile.mkdtemp(prefix=stem + "-", dir=work_dir), t_s)
        path = os.path.abspath(os.path.join(out_dir, stem + ".png"))
        shoot_one(rrd, path)
        print(f"screenshots: {path}  ({what})", flush=True)
        paths.append(path)
    return paths


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "..", "docs", "img"), help="directory for the PNGs")
    ap.add_argument("--rrd", default=None, help="an existing demo recording (default: record the demo first)")
    ap.add_argument("--duration", type=float, default=60.0, help="demo length when recording it (s; default 60)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    work = tempfile.mkdtemp(prefix="gyromag-screenshots-")
    try:
        rrd = args.rrd or record_demo(tempfile.mkdtemp(prefix="full-", dir=work), args.duration)
        shoot(rrd, args.out, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
