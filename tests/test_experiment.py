"""The paper's experiment in its quick form: outputs, figures and the facts they must show."""

from __future__ import annotations

import csv
import sys
from dataclasses import replace

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.experiments.settergren2017 import (
    PAPER_SIZES,
    ExperimentConfig,
    figure5_limit,
    full_set_enu,
    run,
    summarize,
    write_csv,
    write_outputs,
)
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import MigError


def test_paper_sizes():
    assert len(PAPER_SIZES) == 276 and PAPER_SIZES[:2] == (4, 5) and PAPER_SIZES[-1] == 995
    assert len(PAPER_SIZES) * 100 == 27600


@pytest.fixture(scope="module")
def quick():
    return run(ExperimentConfig.quick())


def test_quick_run_facts(quick):
    assert len(quick.subsets) == 7 * 12
    np.testing.assert_allclose(quick.full.point - datasets.REFERENCE_TRUTH, datasets.PAPER_ERROR_N1000, atol=1e-3)
    s = summarize(quick.subsets)
    # predicted CE90 falls as 1/sqrt(n)
    scaled = s.predicted_ce90 * np.sqrt(s.n)
    np.testing.assert_allclose(scaled[s.n >= 20], scaled[-1], rtol=0.1)
    assert all(r.converged for r in quick.subsets)
    assert 0.85 < np.mean([r.refvar for r in quick.subsets]) < 1.2
    # Hourglass agrees with MIG to within the MIG error scale
    hg = np.array([[r.hg_dx, r.hg_dy, r.hg_dz] for r in quick.subsets if r.n >= 100])
    mig = np.array([[r.mig_dx, r.mig_dy, r.mig_dz] for r in quick.subsets if r.n >= 100])
    assert np.max(np.abs(hg - mig)) < 0.5
    assert all(r.hg_minima >= 1 for r in quick.subsets)


def test_same_seed_same_rows(quick):
    calls = []
    again = run(ExperimentConfig.quick(), lambda *a: calls.append(a))
    assert again.subsets == quick.subsets
    # the first line comes before any work (loading the testbed and starting workers take seconds)
    assert calls[0][0] == 0 and calls[-1][0] == calls[-1][1] == len(calls) - 1


def test_rotated_sweep_is_an_option(quick):
    rotated = run(replace(ExperimentConfig.quick(), rotate=True))
    moved = [np.hypot(a.hg_x - b.hg_x, a.hg_y - b.hg_y) for a, b in zip(quick.subsets, rotated.subsets)]
    assert max(moved) > 0.1  # the testbed's rays lean 14 deg: another waist
    mig = np.array([[r.mig_dx, r.mig_dy, r.mig_dz] for r in quick.subsets])
    np.testing.assert_allclose([[r.mig_dx, r.mig_dy, r.mig_dz] for r in rotated.subsets], mig, atol=1e-5)


def test_csv_keeps_full_precision(quick, tmp_path):
    write_csv(quick.subsets, tmp_path / "subsets.csv")
    with (tmp_path / "subsets.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [float(r["hg_x"]) for r in rows] == [r.hg_x for r in quick.subsets]
    assert [float(r["cov_uu"]) for r in rows] == [r.cov_uu for r in quick.subsets]


def test_upturn_near_1000_is_the_full_set_error(quick):
    """Against truth the FPC-corrected 90% error at n = 995 is the full-set error x 14; against the
    full-set estimate (what the correction is for) it is the predicted CE90/LE90."""
    s = summarize(quick.subsets, full_enu=full_set_enu(quick))
    last = s.n == 995
    assert s.measured_ce90[last][0] > 2 * s.predicted_ce90[last][0]
    assert s.measured_ce90_full[last][0] == pytest.approx(s.predicted_ce90[last][0], rel=0.3)
    assert s.measured_le90[last][0] > 2 * s.measured_le90_full[last][0]
    # far from N the two references agree
    first = s.n == 4
    assert s.measured_ce90_full[first][0] == pytest.approx(s.measured_ce90[first][0], rel=0.05)


def test_figure5_limit_ignores_far_outliers():
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1, 700), rng.normal(0, 1, 700)
    x[0], y[1] = 500.0, -300.0
    assert 2.5 < figure5_limit(x, y) < 5.0


def test_missing_matplotlib_names_the_extra_and_keeps_the_csvs(quick, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    with pytest.raises(MigError, match=r"gtsam-mig\[plots\]"):
        write_outputs(quick, tmp_path)
    assert (tmp_path / "subsets.csv").exists() and (tmp_path / "summary.md").exists()
    code = main(["experiment", "--quick", "--out", str(tmp_path / "cli")])
    captured = capsys.readouterr()
    assert code == 2 and "gtsam-mig[plots]" in captured.err and "--no-figures" in captured.err
    assert (tmp_path / "cli" / "self_projected.csv").exists() and "Calibration" in captured.out


def test_outputs(quick, tmp_path):
    pytest.importorskip("matplotlib")  # the figures need the 'plots' extra
    written = write_outputs(quick, tmp_path)
    names = {p.name for p in written}
    assert {"subsets.csv", "self_projected.csv", "summary.md"} <= names
    assert {f"figure{i}.png" for i in range(1, 7)} <= names
    with (tmp_path / "subsets.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(quick.subsets)
    assert {"n", "mig_dx", "cov_uu", "ce90", "le90", "refvar", "hg_x", "hg_minima", "hg_ambiguity"} <= set(rows[0])
    summary = (tmp_path / "summary.md").read_text()
    assert "within CE90" in summary and "degeneracies" in summary


def test_cli_quick(tmp_path, capsys):
    assert main(["experiment", "--quick", "--workers", "1", "--out", str(tmp_path), "--no-figures"]) == 0
    assert (tmp_path / "subsets.csv").exists()
    assert "Calibration" in capsys.readouterr().out
