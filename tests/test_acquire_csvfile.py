"""acquire/csvfile.py: every float64 reads back bit-exact, NaN as an empty cell; bad files are one-line errors."""
import numpy as np
import pytest
from gyromag.acquire.csvfile import read_csv, write_csv
from gyromag.acquire.errors import UserError
from hypothesis import given, settings
from hypothesis import strategies as st


def _round_trip(tmp_path, cols, names, ints=()):
    p = tmp_path / "x.csv"
    with open(p, "wb") as f:
        write_csv(f, names, cols, block_rows=7)  # several blocks
    return p, read_csv(str(p), names, ints)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=60),
       st.lists(st.integers(-2**62, 2**62), min_size=60, max_size=60))
def test_any_float64_and_int64_round_trip_bit_exact(tmp_path_factory, xs, ks):
    x = np.array(xs, dtype=np.float64)
    k = np.array(ks[:len(xs)], dtype=np.int64)
    p, back = _round_trip(tmp_path_factory.mktemp("rt"), [k, x], ["k", "x"], ("k",))
    assert np.array_equal(back["k"], k)
    finite = ~np.isnan(x)
    assert np.array_equal(back["x"][finite].view(np.int64), x[finite].view(np.int64))  # bits: -0.0 stays -0.0
    assert np.isnan(back["x"][~finite]).all()
    lines = p.read_text().split("\n")
    assert lines[0] == "k,x" and lines[-1] == ""
    assert [ln.split(",")[1] == "" for ln in lines[1:-1]] == (~finite).tolist()  # NaN <-> empty cell


def test_edge_values_and_quantised_sensor_columns(tmp_path):
    edge = np.array([0.0, -0.0, 1e-4, 9.9999e-5, 999999.999999999, 1e16, 5e-324, 2.2250738585072014e-308, 0.1,
                     1 / 3, -np.inf, np.inf, 1.7976931348623157e308])
    rng = np.random.default_rng(0)
    counts = rng.integers(-32768, 32768, 20_000)
    cols = [np.resize(edge, 20_000), counts * 0.15, counts / 2048, counts / 16.4, rng.integers(0, 10**12, 20_000) / 1e6]
    names = ["edge", "mag", "acc", "gyro", "t"]
    _, back = _round_trip(tmp_path, cols, names)
    for n, c in zip(names, cols):
        assert np.array_equal(back[n].view(np.int64), c.view(np.int64)), n


def test_text_file_with_a_buffer_and_no_rows(tmp_path):
    p = tmp_path / "t.csv"
    with open(p, "w", newline="") as f:
        write_csv(f, ["a", "b"], [np.array([1, 2]), np.array([0.5, np.nan])])
    assert p.read_text() == "a,b\n1,0.5\n2,\n"
    with open(p, "wb") as f:
        write_csv(f, ["a"], [np.zeros(0)])
    assert p.read_text() == "a\n" and len(read_csv(str(p), ["a"])["a"]) == 0


def test_bad_files_are_user_errors(tmp_path):
    p = tmp_path / "b.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(UserError, match="expected the columns a,c"):
        read_csv(str(p), ["a", "c"])
    p.write_text("a,b\n1,x\n")
    with pytest.raises(UserError, match="not a CSV of numbers"):
        read_csv(str(p), ["a", "b"])
    p.write_text("a,b\n,2\n")
    with pytest.raises(UserError, match="column a has empty cells"):
        read_csv(str(p), ["a", "b"], ("a",))
