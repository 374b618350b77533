"""The paper's experiment in its quick form: outputs, figures and the facts they must show."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from gtsam_mig import datasets
from gtsam_mig.cli import main
from gtsam_mig.experiments.settergren2017 import PAPER_SIZES, ExperimentConfig, run, summarize, write_outputs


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
    again = run(ExperimentConfig.quick())
    assert again.subsets == quick.subsets


def test_outputs(quick, tmp_path):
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
