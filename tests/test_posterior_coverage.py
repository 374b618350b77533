"""Monte Carlo: the bundle's posterior document gives new points honest CE90/LE90; the RPC files alone do not
(:mod:`gtsam_mig.experiments.posterior_coverage`; the full run: benchmarks/posterior_coverage.py)."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.experiments.posterior_coverage import PosteriorCoverage, posterior_coverage_trials
from gtsam_mig.plumbing.errors import InputError

TRIALS = 100


@pytest.fixture(scope="module")
def coverage() -> PosteriorCoverage:
    return posterior_coverage_trials(TRIALS, seed=3)


def _mean_and_sigma(values: np.ndarray) -> tuple[float, float]:
    """Mean over all check points and its sigma from the trials' spread (a trial's points share its datum error)."""
    per_trial = values.mean(axis=1)
    return float(per_trial.mean()), float(per_trial.std(ddof=1) / np.sqrt(len(per_trial)))


def test_posterior_document_gives_honest_ce90_and_le90(coverage):
    for figure in ("ce90", "le90"):
        low, high = coverage.interval(figure, 0, level=0.999)
        assert low <= 0.90 <= high, (figure, coverage.rate(figure, 0))
    # e' C^-1 e of the 3-D error averages 3 with the full posterior
    mean, sigma = _mean_and_sigma(coverage.mahalanobis[:, :, 0])
    assert abs(mean - 3.0) < 3.3 * sigma


def test_rpc_files_alone_are_over_optimistic(coverage):
    # independent images with scalar ERR_BIAS average the block's shared datum error down
    assert coverage.interval("ce90", 1, level=0.999)[1] < 0.90
    for figure in ("ce90", "le90"):
        assert coverage.rate(figure, 1) < coverage.rate(figure, 0)
    mean, sigma = _mean_and_sigma(coverage.mahalanobis[:, :, 1])
    assert mean - 3.3 * sigma > 3.0


def test_no_trials_is_refused():
    with pytest.raises(InputError, match="at least one trial"):
        posterior_coverage_trials(0)
