"""One name per option across commands, and gyromag's own outputs accepted as inputs."""
from __future__ import annotations

import subprocess
import sys

CLI = [sys.executable, "-c", "import sys; from gyromag.viz.cli import main; sys.exit(main())"]


def _run(*args, timeout=240):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=timeout)


def test_sample_rate_is_rate_in_simulate_and_live_and_fs_still_parses():
    from gyromag.viz.cli import build_parser

    p = build_parser()
    assert p.parse_args(["simulate", "walk", "--rate", "200"]).rate == 200
    assert p.parse_args(["live", "--simulate", "walk", "--rate", "200"]).rate == 200
    assert p.parse_args(["live", "--simulate", "walk", "--fs", "250"]).rate == 250  # hidden old name
    live_help = _run("live", "--help").stdout
    assert "--rate HZ" in live_help and "--fs" not in live_help


def test_rate_errors_name_the_option_in_one_line(tmp_path):
    for args, msg in ((["live", "--port", tmp_path / "nope", "--rate", "100"], "--rate only applies to --simulate"),
                      (["live", "--simulate", "walk", "--fs", "0"], "--rate must be between")):
        r = _run(*args)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and msg in r.stderr, r.stderr


def test_own_samples_csv_is_an_input_of_every_command(tmp_path):
    """export's samples.csv goes back into export, calibrate, process and replay, with the same
    results as the recording it came from."""
    from gyromag.acquire.importers import detect_kind
    from gyromag.acquire.sim import scenarios
    from gyromag.acquire.wire import encode_samples

    s = scenarios.generate("walk-park", seed=0, duration_s=20.0).samples
    walk = tmp_path / "walk.bin"
    walk.write_bytes(encode_samples(s["sensor_id"], s["seq"], s["device_time_us"], s["acc_g"], s["gyro_dps"],
                                    s["mag_uT"]).tobytes())
    csv1, csv2 = tmp_path / "samples.csv", tmp_path / "again.csv"
    assert _run("export", walk, "--out", csv1).returncode == 0
    assert detect_kind(str(csv1)) == "samples-csv"
    r = _run("export", csv1, "--out", csv2)
    assert r.returncode == 0 and "(samples-csv)" in r.stdout, r.stderr
    assert csv2.read_bytes() == csv1.read_bytes()
    cal_bin, cal_csv = _run("calibrate", walk, "--json"), _run("calibrate", csv1, "--json")
    assert cal_csv.returncode == 0 and cal_csv.stdout == cal_bin.stdout, cal_csv.stderr
    for src, d in ((walk, "p_bin"), (csv1, "p_csv")):
        r = _run("process", src, "--out", tmp_path / d)
        assert r.returncode == 0, r.stderr
    for name in ("orientation_1.csv", "orientation_2.csv", "knee.csv", "samples.csv"):
        assert (tmp_path / "p_csv" / name).read_bytes() == (tmp_path / "p_bin" / name).read_bytes(), name
    r = _run("replay", csv1, "--speed", "max", "--save", tmp_path / "r.rrd")
    assert r.returncode == 0 and (tmp_path / "r.rrd").stat().st_size > 1000, r.stderr


def test_a_damaged_samples_csv_is_one_line(tmp_path):
    from gyromag.acquire.samples import CSV_COLUMNS

    p = tmp_path / "bad.csv"
    p.write_text(",".join(CSV_COLUMNS) + "\n1,0,0.0,,1,2,3,4,5,6,7,8,oops\n")
    r = _run("process", p, "--out", tmp_path / "o")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "not a CSV of numbers" in r.stderr, r.stderr
    p.write_text(",".join(CSV_COLUMNS) + "\n")
    r = _run("export", p, "--out", tmp_path / "o.csv")
    assert r.returncode == 2 and "no data rows" in r.stderr, r.stderr


def test_simulate_rate_zero_is_refused_not_the_default(tmp_path):
    r = _run("simulate", "walk", "--rate", "0", "--speed", "max", "--duration", "1", "--out", tmp_path / "x.bin")
    assert r.returncode == 2 and "out of range" in r.stderr and not (tmp_path / "x.bin").exists(), r.stderr
