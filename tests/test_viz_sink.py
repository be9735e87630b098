"""The sink's building blocks: Arrow batches vs rr.send_columns, geometry, decimation, sink choice."""
from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
from gyromag.acquire.errors import UserError
from gyromag.viz import geometry as geo
from gyromag.viz.columns import (
    ARROWS3D,
    POINTS2D,
    POINTS3D,
    QUATERNION,
    SCALARS,
    STRIPS2D,
    ColumnBatch,
    log_row,
    send_chunk,
)
from gyromag.viz.readback import logged_digest
from gyromag.viz.recording import choose_sink
from gyromag.viz.rerun_sink import _Decimator


def _write(path, mode: str):
    """The same columns through ColumnBatch ("batch"), columns.send_chunk ("chunk") or rr.send_columns."""
    rng = np.random.default_rng(1)
    rec = rr.RecordingStream("gyromag-test", recording_id="r" + mode)
    rec.save(str(path))
    for k in range(4):
        n = 7 + k
        t = np.arange(n) * 0.125 + 2.0 * k  # exact in binary: rerun truncates to ns, the sink rounds
        pts, sc, q = rng.normal(size=(n, 2)), rng.normal(size=(n, 3)), rng.normal(size=(n, 4))
        strips = rng.normal(size=(n, 5, 2))
        idx = [rr.TimeColumn("host_time", duration=t), rr.TimeColumn("device_time_1", duration=t + 5.0)]
        if mode == "chunk":
            times = {"host_time": t, "device_time_1": t + 5.0}
            for ent, kind, v in (("/p", POINTS2D, pts), ("/s", SCALARS, sc), ("/q", QUATERNION, q), ("/l", STRIPS2D, strips)):
                send_chunk(rec, ent, times, kind, v)
        elif mode == "batch":
            b = ColumnBatch({"host_time": t, "device_time_1": t + 5.0})
            b.add("/p", POINTS2D, pts)
            b.add("/s", SCALARS, sc)
            b.add("/q", QUATERNION, q)
            b.add("/l", STRIPS2D, strips)
            b.send(rec)
        else:
            rec.send_columns("/p", indexes=idx, columns=rr.Points2D.columns(positions=pts))
            rec.send_columns("/s", indexes=idx, columns=rr.Scalars.columns(scalars=sc))
            rec.send_columns("/q", indexes=idx, columns=rr.Transform3D.columns(quaternion=q))
            rec.send_columns("/l", indexes=idx, columns=rr.LineStrips2D.columns(strips=list(strips)).partition([1] * n))
    rec.flush()
    rec.disconnect()


@pytest.mark.parametrize("mode", ["batch", "chunk"])
def test_arrow_columns_log_the_same_data_as_send_columns(tmp_path, mode):
    _write(tmp_path / "a.rrd", mode)
    _write(tmp_path / "b.rrd", "send_columns")
    a, b = logged_digest(str(tmp_path / "a.rrd")), logged_digest(str(tmp_path / "b.rrd"))
    assert set(a) == {"/p:Points2D:positions", "/s:Scalars:scalars", "/q:Transform3D:quaternion", "/l:LineStrips2D:strips"}
    assert a == b


def _write_rows(path, fast: bool):
    """Rows of several instances each, with rr.log or with log_row (the live viewer's path)."""
    rng = np.random.default_rng(2)
    rec = rr.RecordingStream("gyromag-test", recording_id="rows" + str(fast))
    rec.set_log_time_enabled(False)  # as viz.recording.open_recording: data times only
    rec.set_log_tick_enabled(False)
    rec.save(str(path))
    for k in range(5):
        rec.set_time("host_time", duration=0.25 * k)
        rec.set_time("device_time_1", duration=3.0 + 0.25 * k)
        pts2, pts3, vec = rng.normal(size=(3 + k, 2)), rng.normal(size=(2 + k, 3)), rng.normal(size=(1, 3))
        sc, q, strip = rng.normal(size=3), rng.normal(size=(1, 4)), rng.normal(size=(9, 2))
        if fast:
            for ent, kind, v in (("/p2", POINTS2D, pts2), ("/p3", POINTS3D, pts3), ("/a", ARROWS3D, vec),
                                 ("/s", SCALARS, sc), ("/q", QUATERNION, q), ("/l", STRIPS2D, strip)):
                log_row(rec, ent, kind, v)
        else:
            rec.log("/p2", rr.Points2D(pts2))
            rec.log("/p3", rr.Points3D(pts3))
            rec.log("/a", rr.Arrows3D(vectors=vec))
            rec.log("/s", rr.Scalars(sc))
            rec.log("/q", rr.Transform3D.from_fields(quaternion=q[0]))
            rec.log("/l", rr.LineStrips2D([strip]))
    rec.flush()
    rec.disconnect()


def test_log_row_logs_the_same_data_as_rr_log(tmp_path):
    _write_rows(tmp_path / "a.rrd", True)
    _write_rows(tmp_path / "b.rrd", False)
    a, b = logged_digest(str(tmp_path / "a.rrd")), logged_digest(str(tmp_path / "b.rrd"))
    assert {"/p2:Points2D:positions", "/p3:Points3D:positions", "/a:Arrows3D:vectors", "/s:Scalars:scalars",
            "/q:Transform3D:quaternion", "/l:LineStrips2D:strips"} <= set(a)
    assert a == b


def test_ellipse_outline_bounds_the_projected_ellipsoid():
    rng = np.random.default_rng(0)
    A = np.diag([40.0, 55.0, 47.0]) + rng.normal(scale=4.0, size=(3, 3))
    off = np.array([12.0, -7.0, 30.0])
    u = rng.normal(size=(20000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    M = off + u @ A.T  # raw points on the ellipsoid
    for plane in ("xy", "yz", "zx"):
        outline = geo.ellipse_outline(off, np.linalg.inv(A), plane, n=721)
        P = geo.project(M, plane)
        c = geo.project(off[None], plane)[0]
        # distance to the centre along each direction never exceeds the outline's (the shadow)
        ang_o = np.arctan2(*(outline - c).T[::-1])
        r_o = np.linalg.norm(outline - c, axis=1)
        ang_p = np.arctan2(*(P - c).T[::-1])
        r_max = np.interp(ang_p, np.sort(ang_o), r_o[np.argsort(ang_o)], period=2 * np.pi)
        assert np.all(np.linalg.norm(P - c, axis=1) <= r_max * 1.002)
        assert np.max(np.linalg.norm(P - c, axis=1) / r_max) > 0.99  # and the outline is tight


def test_unit_calibration_gives_the_unit_circle():
    out = geo.ellipse_outline(np.zeros(3), np.eye(3), "zx")
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0)


def test_decimation_does_not_depend_on_batch_split():
    t = np.cumsum(np.full(5000, 0.001)) + 0.0003
    whole = _Decimator(200.0).mask(t)
    d = _Decimator(200.0)
    cuts = [0, 7, 100, 101, 2500, 4999, 5000]
    parts = np.concatenate([d.mask(t[a:b]) for a, b in zip(cuts[:-1], cuts[1:])])
    assert np.array_equal(whole, parts)
    assert whole.sum() == pytest.approx(5000 * 0.001 * 200, abs=2)  # ~200 Hz kept of 1 kHz


def test_default_sink_follows_the_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    c = choose_sink(None, False, None, "x.rrd")
    assert c.kind == "save" and c.target == "x.rrd" and c.defaulted
    assert "rerun x.rrd" in c.describe()
    with pytest.raises(UserError):
        choose_sink(None, True, None, "x.rrd")
    monkeypatch.setenv("DISPLAY", ":0")
    assert choose_sink(None, False, None, "x.rrd").kind == "spawn"
    assert choose_sink("y.rrd", False, None, "x.rrd").target == "y.rrd"


