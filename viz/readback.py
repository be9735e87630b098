"""Reading an .rrd back into numpy with rerun's own reader (rerun.chunk.RrdReader, rerun-sdk 0.41).

Used by the tests and benchmarks to check what was logged, and by ``logged_digest`` to compare
two recordings' data independently of row ids, chunking and recording ids.
"""
from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader


@dataclass
class Column:
    """All rows of one component of one entity: ``times[timeline]`` in s per row, ``lengths``
    instances per row (points, scalars, strips), ``values`` the flattened floats (or strings)."""

    archetype: str
    component: str
    static: bool = False
    times: dict[str, list] = field(default_factory=dict)
    lengths: list = field(default_factory=list)
    values: list = field(default_factory=list)

    def rows(self) -> int:
        return int(sum(len(x) for x in self.lengths))

    def flat(self) -> np.ndarray:
        """Every value, concatenated (float64)."""
        return np.concatenate(self.values) if self.values else np.zeros(0)

    def time(self, timeline: str) -> np.ndarray:
        """Time of each row (s; NaN for a row not on that timeline)."""
        return np.concatenate(self.times[timeline]) if self.times.get(timeline) else np.zeros(0)

    def instance_time(self, timeline: str) -> np.ndarray:
        """Time of each instance (e.g. each point of a Points2D row) (s)."""
        lengths = np.concatenate(self.lengths) if self.lengths else np.zeros(0, np.int64)
        return np.repeat(self.time(timeline), lengths)


def _flatten(arr: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """A list<...> column -> (values per row count, flat values)."""
    arr = arr.combine_chunks() if isinstance(arr, pa.ChunkedArray) else arr
    counts = np.asarray(arr.value_lengths().fill_null(0), dtype=np.int64)
    v = arr.flatten()
    while pa.types.is_list(v.type) or pa.types.is_fixed_size_list(v.type) or pa.types.is_large_list(v.type):
        v = v.flatten()
    if pa.types.is_string(v.type) or pa.types.is_large_string(v.type):
        return counts, np.asarray(v.to_pylist(), dtype=object)
    return counts, np.asarray(v.to_numpy(zero_copy_only=False))


def read_rrd(path: str) -> dict[str, dict[str, Column]]:
    """entity path -> component ("Points2D:positions", ...) -> Column, for the first recording in ``path``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    out: dict[str, dict[str, Column]] = {}
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        ent = chunk.entity_path
        timelines = [f.name for f in rb.schema if (f.metadata or {}).get(b"rerun:kind") == b"index"]
        for f in rb.schema:
            md = f.metadata or {}
            if md.get(b"rerun:kind") != b"data":
                continue
            comp = md.get(b"rerun:component", f.name.encode()).decode()
            arch = md.get(b"rerun:archetype", b"").decode()
            col = out.setdefault(ent, {}).setdefault(comp, Column(arch, comp, static=chunk.is_static))
            counts, vals = _flatten(rb.column(f.name))
            before = int(sum(len(x) for x in col.lengths))  # rows of earlier chunks
            col.lengths.append(counts)
            col.values.append(vals)
            for t in timelines:
                ns = rb.column(t).cast(pa.int64()).to_numpy(zero_copy_only=False)
                # a timeline first seen in this chunk: NaN for the earlier chunks' rows
                col.times.setdefault(t, [np.full(before, np.nan)] if before else []).append(ns.astype(np.float64) * 1e-9)
            for t, parts in col.times.items():  # a timeline this chunk's rows are not on: NaN
                if t not in timelines:
                    parts.append(np.full(len(counts), np.nan))
    return out


def plane_points(data: dict[str, dict[str, Column]], sensor_id: int, plane: str,
                 timeline: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The points of ``viz.entities.plane(sensor_id, plane)`` split by class: class id ->
    ((k, 2) points, (k,) instance times on ``timeline`` in s). E.RAW_CLASS is the raw field,
    E.CORRECTED_CLASS the corrected one."""
    from . import entities as E

    comps = data.get(E.plane(sensor_id, plane), {})
    pos, ids = comps.get("Points2D:positions"), comps.get("Points2D:class_ids")
    if pos is None or ids is None:
        return {}
    xy, cls, t = pos.flat().reshape(-1, 2), ids.flat().astype(np.int64), pos.instance_time(timeline)
    if cls.shape[0] != xy.shape[0]:
        raise ValueError(f"{E.plane(sensor_id, plane)}: {xy.shape[0]} points but {cls.shape[0]} class ids")
    return {int(c): (xy[cls == c], t[cls == c]) for c in np.unique(cls)}


def named_series(data: dict[str, dict[str, Column]], entity: str,
                 timeline: str = "host_time") -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A Scalars entity with several named series (the health entities): series name -> ((k,)
    row times on ``timeline`` in s, (k,) values) for the rows that hold that series (a row written
    before a series appeared is shorter; entities.py)."""
    comps = data.get(entity, {})
    names, sc = comps.get("SeriesLines:names"), comps.get("Scalars:scalars")
    if names is None or sc is None:
        return {}
    lengths = np.concatenate(sc.lengths) if sc.lengths else np.zeros(0, np.int64)
    starts = np.concatenate(([0], np.cumsum(lengths)))[:-1]
    vals, t = sc.flat(), sc.time(timeline)
    out = {}
    every = names.flat()[-int(np.concatenate(names.lengths)[-1]):]  # the last static row names every series
    for j, name in enumerate(every):
        has = lengths > j
        out[str(name)] = (t[has], vals[starts[has] + j])
    return out


def logged_digest(path: str) -> dict[str, str]:
    """(entity:component) -> sha256 of its rows (times + values) in time order: equal digests
    mean equal logged data, whatever the chunking, row ids or recording id."""
    data = read_rrd(path)
    out = {}
    for ent, comps in data.items():
        if ent.startswith("/__properties"):
            continue
        for comp, col in comps.items():
            lengths = np.concatenate(col.lengths) if col.lengths else np.zeros(0, np.int64)
            vals = col.flat()
            keys = [col.time(t) for t in sorted(col.times)]
            order = np.lexsort(keys[::-1]) if keys else np.arange(lengths.shape[0])  # stable
            starts = np.concatenate(([0], np.cumsum(lengths)))[:-1]
            h = hashlib.sha256(repr(sorted(col.times)).encode())
            for k in keys:
                h.update(np.ascontiguousarray(k[order]).tobytes())
            h.update(np.ascontiguousarray(lengths[order]).tobytes())
            if vals.dtype == object:
                h.update(repr([tuple(vals[starts[i]:starts[i] + lengths[i]]) for i in order]).encode())
            elif lengths.size and (lengths == lengths[0]).all():
                h.update(np.ascontiguousarray(vals.reshape(lengths.shape[0], -1)[order]).tobytes())
            else:
                for i in order:
                    h.update(np.ascontiguousarray(vals[starts[i]:starts[i] + lengths[i]]).tobytes())
            out[f"{ent}:{comp}"] = h.hexdigest()
    return out


def blueprint_stores(path: str) -> int:
    """How many blueprint stores ``path`` holds (a live session sends a new one when a sensor appears)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return len(RrdReader(path).blueprints())


def blueprint_view_names(path: str, store: int = 0) -> list[str]:
    """The names of the views in blueprint store ``store`` of ``path`` (empty: no blueprint)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    stores = reader.blueprints()
    if not stores:
        return []
    names = []
    for chunk in reader.stream(store=stores[store]):
        if not chunk.entity_path.startswith("/view/"):
            continue
        rb = chunk.to_record_batch()
        for f in rb.schema:
            if (f.metadata or {}).get(b"rerun:component") == b"ViewBlueprint:display_name":
                names += [v for v in rb.column(f.name).flatten().to_pylist() if v is not None]
    return names
