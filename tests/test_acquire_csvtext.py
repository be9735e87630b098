"""acquire/csvtext.py writes exactly Python's repr() / str() of every number."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from acquire.csvtext import float_column, int_column, join_rows


def _lines(col) -> list[str]:
    return join_rows([col]).decode("ascii").split("\n")[:-1]


def _expect(x, empty_nan=False):
    return ["" if (empty_nan and v != v) else repr(v) for v in np.asarray(x, float).tolist()]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=60))
def test_any_float_is_written_as_repr(xs):
    x = np.array(xs, dtype=np.float64)
    assert _lines(float_column(x)) == _expect(x)
    assert _lines(float_column(x, empty_nan=True)) == _expect(x, True)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-2**40, 2**40), min_size=1, max_size=60), st.sampled_from([0, 3, 6, 9]))
def test_decimal_values_take_the_fast_path_and_equal_repr(ks, decimals):
    x = np.array(ks, dtype=np.int64) / 10.0 ** decimals  # device times in us, values rounded to 9 decimals
    assert _lines(float_column(x)) == _expect(x)


def test_edge_values_and_quantised_sensor_columns():
    edge = np.array([0.0, -0.0, 1e-4, 9.9999e-5, -1e-4, 999999.999999999, 1e6, 1e16, 5e-324, 0.1, 100.0, -5.0, 10.5])
    assert _lines(float_column(edge)) == _expect(edge)
    rng = np.random.default_rng(0)
    counts = rng.integers(-32768, 32768, 20_000)
    for lsb in (0.15, 1 / 2048, 10 / 164):  # mag uT, acc g, gyro dps
        assert _lines(float_column(counts * lsb)) == _expect(counts * lsb)
    t = rng.integers(0, 10**12, 20_000) / 1e6
    assert _lines(float_column(t)) == _expect(t)


@given(st.lists(st.integers(-2**62, 2**62), min_size=1, max_size=60))
def test_ints_are_written_as_str(vs):
    assert _lines(int_column(np.array(vs, dtype=np.int64))) == [str(v) for v in vs]


def test_rows_join_columns_and_keep_empty_fields():
    a = float_column(np.array([1.5, np.nan, 2.0]), empty_nan=True)
    b = int_column(np.array([7, -8, 9]))
    assert join_rows([b, a, b]) == b"7,1.5,7\n-8,,-8\n9,2.0,9\n"
