"""`gyromag reproduce exp2 --quick`: the table reproduces and shows what experiment 2 is about."""
from __future__ import annotations

from gyromag.viz.cli import main


def test_exp2_shows_the_calibration_in_the_seeds_pipeline_and_not_in_ours(tmp_path, capsys):
    assert main(["reproduce", "exp2", "--quick", "--out", str(tmp_path)]) == 0
    rows = [r.strip("|").split("|") for r in (tmp_path / "exp2.md").read_text().splitlines()
            if r.startswith("| walk-")]
    assert len(rows) == 18
    cell = {(r[0].strip(), r[1].strip().split(" ")[0]): [c.strip() for c in r[2:]] for r in rows}
    for (site, method), c in cell.items():
        assert float(c[3]) < 2.0, (site, method)  # ours: every method, the baselines included
    for site in ("walk-park", "walk-basement", "walk-floor28"):
        assert float(cell[(site, "true")][0]) < 2.0  # the seed's pipeline with the true calibration
        assert float(cell[(site, "raw")][0]) > 10.0  # ... and with the raw field: the calibration matters
    assert float(cell[("walk-park", "III")][2]) < 3.0  # III converged: applied from the start, as good
    assert "What the table shows" in (tmp_path / "exp2.md").read_text()
