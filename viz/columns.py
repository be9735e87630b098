"""Columnar logging: many entities that share one time index go to rerun in ONE Arrow record batch.

Why by hand: ``rr.send_columns`` costs about 200 us of Python per entity per call whatever the row
count (measured on rerun-sdk 0.41); building the Arrow columns directly and sending them with
``RecordingStream.send_record_batch`` costs about 100 us per entity, which is what lets two 1 kHz
sensors stay within the live CPU budget. The component descriptors and Arrow types are taken from
rerun's own ``Archetype.columns`` (not typed in here), and tests/test_viz_sink.py checks that
both paths log the same data.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun_bindings import log_arrow_msg, send_arrow_chunk


@dataclass(frozen=True, eq=False)  # identity hash: a Kind keys dicts on every batch (hashing its Arrow type is slow)
class Kind:
    """One component column kind: per row, one (width,) element, (k, width) elements or, for
    scalars (width 0), k values in the list's own value type (float64 scalars, uint16 class ids)."""

    archetype: str
    component: str
    component_type: str
    list_type: pa.DataType
    width: int  # values per fixed-size element (2 for Position2D); 0 = scalars; -2 = one 2D strip per row
    descriptor: object = None  # rerun's ComponentDescriptor (for log_row)
    dtype: np.dtype = np.dtype(np.float32)  # numpy type of the values as sent
    elem_type: pa.DataType = None  # one instance: a fixed-size list of width leaf values, or the scalar
    leaf_type: pa.DataType = None  # the values' own Arrow type (float32, float64, uint16)


def _kind(cols, width: int) -> Kind:
    c = list(cols)[0]
    d = c.component_descriptor()
    t = c.as_arrow_array().type
    elem = leaf = t.value_type
    while hasattr(leaf, "value_type"):  # through the (fixed-size) lists down to the numbers
        leaf = leaf.value_type
    return Kind(d.archetype, d.component, d.component_type, t, width, d, np.dtype(leaf.to_pandas_dtype()), elem, leaf)


POINTS2D = _kind(rr.Points2D.columns(positions=np.zeros((1, 2))), 2)
POINTS3D = _kind(rr.Points3D.columns(positions=np.zeros((1, 3))), 3)
ARROWS3D = _kind(rr.Arrows3D.columns(vectors=np.zeros((1, 3))), 3)
QUATERNION = _kind(rr.Transform3D.columns(quaternion=np.zeros((1, 4))), 4)  # xyzw
SCALARS = _kind(rr.Scalars.columns(scalars=np.zeros(1)), 0)
CLASS_IDS2D = _kind(rr.Points2D.columns(class_ids=np.zeros(1, np.uint16)), 0)  # Points2D's class ids (uint16)
STRIPS2D = _kind(rr.LineStrips2D.columns(strips=[np.zeros((2, 2))]), -2)  # one (m,2) strip per row


def _index_field(name: str) -> pa.Field:
    return pa.field(name, pa.duration("ns"), metadata={b"rerun:kind": b"index", b"rerun:index_name": name.encode()})


def _data_field(entity: str, kind: Kind) -> pa.Field:
    meta = {
        b"rerun:kind": b"data",
        b"rerun:entity_path": entity.encode(),
        b"rerun:archetype": (kind.archetype or "").encode(),
        b"rerun:component": kind.component.encode(),
        b"rerun:component_type": (kind.component_type or "").encode(),
    }
    return pa.field(f"{entity}:{kind.component}", kind.list_type, metadata=meta)


_DURATION_NS = pa.duration("ns")


def duration_ns(t_s: np.ndarray) -> pa.Array:
    """Seconds (float) -> an Arrow duration[ns] column (rounded to the nearest ns)."""
    ns = np.rint(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)
    # the int64 buffer as it is (half the time of pa.array's conversion of timedelta64)
    return pa.Array.from_buffers(_DURATION_NS, len(ns), [None, pa.py_buffer(ns)])


def _leaf_array(values: np.ndarray, kind: Kind) -> pa.Array:
    """All values, flat, in the kind's Arrow type: the numpy buffer as it is (``pa.array``'s
    conversion costs about twice as much per call, and the sink makes hundreds a second)."""
    flat = np.ascontiguousarray(values, dtype=kind.dtype).ravel()
    return pa.Array.from_buffers(kind.leaf_type, flat.size, [None, pa.py_buffer(flat)])


def _lists(list_type: pa.DataType, n: int, k: int, child: pa.Array) -> pa.Array:
    """``n`` rows of ``k`` elements of ``child`` each, as a list column (its offsets built here)."""
    offsets = np.arange(0, (n + 1) * k, k, dtype=np.int32) if k else np.zeros(n + 1, np.int32)
    return pa.Array.from_buffers(list_type, n, [None, pa.py_buffer(offsets)], children=[child])


def _one_per_row(values: np.ndarray, kind: Kind) -> pa.Array:
    """(n, width) -> one element per row; (n, k, width) -> k elements per row; scalars (n, k) -> k
    values per row."""
    n = values.shape[0]
    if kind.width == -2:  # (n, m, 2): row i holds one strip of m points
        m = values.shape[1]
        strip_type = kind.list_type.value_type
        points = pa.Array.from_buffers(strip_type.value_type, n * m, [None], children=[_leaf_array(values, kind)])
        return _lists(kind.list_type, n, 1, _lists(strip_type, n, m, points))
    flat = _instances(values, kind)
    return _lists(kind.list_type, n, len(flat) // n if n else 0, flat)


def _instances(values: np.ndarray, kind: Kind) -> pa.Array:
    """Values as one flat array of instances: (..., width) points / vectors / quaternions, scalars
    or class ids in the list's value type, or one (m, 2) strip for LineStrips2D."""
    if kind.width == -2:
        return _one_per_row(np.asarray(values)[None], kind).flatten()
    leaf = _leaf_array(values, kind)
    if kind.width == 0:
        return leaf
    return pa.Array.from_buffers(kind.elem_type, len(leaf) // kind.width, [None], children=[leaf])


def log_row(rec: rr.RecordingStream, entity: str, kind: Kind, values: np.ndarray, *more: tuple) -> None:
    """One row of ``entity`` holding all of ``values`` as instances, at the stream's current time
    (``more``: further (kind, values) components of the same row): what ``rec.log(entity,
    Archetype(values))`` logs for these components, at about 35 us instead of 80 us (rerun-sdk
    0.41's archetype building and checks are skipped; the component descriptors and Arrow types
    are rerun's own, tests/test_viz_sink.py compares both)."""
    components = {kind.descriptor: _instances(values, kind)}
    for k, v in more:
        components[k.descriptor] = _instances(v, k)
    log_arrow_msg(entity, components=components, static_=False, recording=rec.to_native())


def send_chunk(rec: rr.RecordingStream, entity: str, times_s: dict[str, np.ndarray], kind: Kind,
               values: np.ndarray) -> None:
    """One entity's rows (one per time) as one chunk: what ``rec.send_columns(entity, indexes=[
    rr.TimeColumn(name, duration=t), ...], columns=Archetype.columns(...))`` sends, through the same
    binding (``send_arrow_chunk``), at about 90 us instead of 230 us for a ``ColumnBatch`` of one
    entity (rerun-sdk 0.41; the record batch's schema is not built and parsed back). The live
    viewer's per-batch time series go this way."""
    send_arrow_chunk(entity, timelines={name: duration_ns(t) for name, t in times_s.items()},
                     components={kind.descriptor: _one_per_row(np.asarray(values), kind)}, recording=rec.to_native())


class ColumnBatch:
    """Rows of several entities on the same time index, sent with one ``send_record_batch`` call.

    Built once per flush by the sink: ``add`` each entity's (n, ...) values, then ``send``.
    """

    _fields: dict[tuple[str, Kind], pa.Field] = {}
    _index_fields: dict[str, pa.Field] = {}

    def __init__(self, times_s: dict[str, np.ndarray]) -> None:
        lengths = {len(t) for t in times_s.values()}
        if len(lengths) != 1:
            raise ValueError("all time columns must have the same length")
        self.n = lengths.pop()
        self._n_index = len(times_s)
        self._fields_list = []
        self._arrays = []
        for name, t in times_s.items():
            f = self._index_fields.get(name)
            if f is None:
                f = self._index_fields[name] = _index_field(name)
            self._fields_list.append(f)
            self._arrays.append(duration_ns(t))

    def add(self, entity: str, kind: Kind, values: np.ndarray) -> None:
        """Add one entity's column: ``values`` has one row per time row."""
        values = np.asarray(values)
        if values.shape[0] != self.n:
            raise ValueError(f"{entity}: {values.shape[0]} rows, expected {self.n}")
        key = (entity, kind)
        f = self._fields.get(key)
        if f is None:
            f = self._fields[key] = _data_field(entity, kind)
        self._fields_list.append(f)
        self._arrays.append(_one_per_row(values, kind))

    def send(self, rec: rr.RecordingStream) -> None:
        """Log everything added (no-op when empty)."""
        if self.n == 0 or len(self._arrays) == self._n_index:
            return
        rec.send_record_batch(pa.RecordBatch.from_arrays(self._arrays, schema=pa.schema(self._fields_list)))
