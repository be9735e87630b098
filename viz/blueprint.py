"""The viewer layout, built in code next to the logging (docs/viewer.md shows it).

Left: one row per sensor with its XY, YZ and ZX planes (raw points, corrected points, fitted
ellipse, unit circle) and its 3D unit sphere. Spatial views show only the last ``window_s``
seconds before the time cursor, on every timeline, so a long live session stays fast.
Right: per-sensor calibration tabs (|M| vs |m|, G and B with 1 sigma, convergence and coverage),
the knee angle, stream health and the event log.
"""
from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from . import entities as E


def recent(timelines: Sequence[str], window_s: float) -> list[rrb.VisibleTimeRange]:
    """Visible range ``[cursor - window_s, cursor]`` on each of ``timelines``."""
    return [
        rrb.VisibleTimeRange(
            t,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
        for t in timelines
    ]


def _plane_view(sid: int, plane: str, ranges) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(
        origin="/",
        contents=[E.UNIT_CIRCLE, E.fit(sid, plane), E.plane_classes(sid), E.plane(sid, plane)],
        name=f"sensor {sid} {plane.upper()}",
        time_ranges=ranges,
        visual_bounds=rrb.VisualBounds2D(x_range=[-2.0, 2.0], y_range=[-2.0, 2.0]),
    )


def _sphere_view(sid: int, ranges) -> rrb.Spatial3DView:
    return rrb.Spatial3DView(
        origin="/",
        # not the field vector: its 5 Hz rows over the last window_s draw a fan of arrows
        contents=[E.UNIT_SPHERE, f"+ {E.sphere(sid)}/**", f"- {E.sphere(sid)}/vector"],
        name=f"sensor {sid} field on the unit sphere (sensor frame)",
        time_ranges=ranges,
    )


def _calib_tab(sid: int) -> rrb.Grid:
    c = E.calib(sid)
    no_legend = rrb.PlotLegend(visible=False)  # 9 series: the legend would hide the lines; the name says it
    return rrb.Grid(
        rrb.TimeSeriesView(origin=E.norm(sid), name=f"sensor {sid}: |M| raw / scale vs |m| corrected",
                           plot_legend=rrb.PlotLegend("RightTop")),
        rrb.TimeSeriesView(origin=f"{c}/state", name=f"sensor {sid}: converged, coverage",
                           plot_legend=rrb.PlotLegend("LeftTop")),
        rrb.TimeSeriesView(origin=f"{c}/G", name=f"sensor {sid}: G x, y, z (red, green, blue) +- 1 sigma (uT)",
                           plot_legend=no_legend),
        rrb.TimeSeriesView(origin=f"{c}/B", name=f"sensor {sid}: B x, y, z (red, green, blue) +- 1 sigma (uT)",
                           plot_legend=no_legend),
        grid_columns=2,
        name=f"sensor {sid} calibration",
    )


def build_blueprint(sensor_ids: Sequence[int], window_s: float = 10.0, knee: bool = True) -> rrb.Blueprint:
    """The gyromag layout for ``sensor_ids``; ``window_s``: seconds of points the spatial views keep.
    No sensor ids yet (live, before the first samples): the series and events only; the sensors'
    views are added when they appear (a new blueprint is sent)."""
    sensor_ids = [int(s) for s in sensor_ids]
    ranges = recent([E.HOST_TIME] + [E.device_time(s) for s in sensor_ids], window_s)
    rows = [
        rrb.Horizontal(*[_plane_view(s, p, ranges) for p in E.PLANES], _sphere_view(s, ranges), name=f"sensor {s}")
        for s in sensor_ids
    ]
    right = [rrb.Tabs(*[_calib_tab(s) for s in sensor_ids], name="calibration")] if sensor_ids else []
    shares = [4.0] if sensor_ids else []
    if knee:
        right.append(rrb.TimeSeriesView(origin="/knee", name="knee flexion (deg)", plot_legend=rrb.PlotLegend(visible=False)))
        shares.append(2.0)
    health = rrb.Tabs(
        rrb.TimeSeriesView(origin=f"{E.HEALTH}/rate_hz", name="sample rate (Hz)"),
        rrb.TimeSeriesView(origin=f"{E.HEALTH}/errors", name="errors (cumulative)"),
        rrb.TimeSeriesView(origin=E.LATENCY, name="latency (ms)"),
        name="stream health",
    )
    right.append(rrb.Horizontal(health, rrb.TextLogView(origin=E.EVENTS, name="events"), column_shares=[1, 2]))
    shares.append(2.0)
    series = rrb.Vertical(*right, name="series", row_shares=shares)
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*rows, name="spatial"), series, column_shares=[3, 2]) if rows else series,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # opened, a recording shows its end (the last window_s of points, every series whole);
        # a live viewer follows the newest data anyway
        rrb.TimePanel(timeline=E.HOST_TIME, state="collapsed", play_state="following"),
    )
