"""Self-projected covariance (eq 18) against its closed form and against MIG's own covariance."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation.hourglass import hourglass
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.self_projected import projection_factor, self_project, self_projected_covariance
from gtsam_mig.plumbing.errors import InputError, TooFewImagesError


def test_projection_factor():
    assert projection_factor(25, 100) == pytest.approx(0.25 * 99 / 75)
    for m, n in ((0, 10), (10, 10), (11, 10)):
        with pytest.raises(InputError):
            projection_factor(m, n)


def test_eq18_is_exact_for_subset_means():
    """For sample means, E[C_m] = S^2 (n - m) / (m n) exactly, so eq (18) gives sigma_pop^2 / n."""
    rng = np.random.default_rng(0)
    n, m = 40, 10
    values = rng.normal(size=(n, 3)) * [1.0, 2.0, 0.5]
    result = self_project(lambda idx: values[idx].mean(axis=0), n, m, 20000, rng)
    population = np.cov(values, rowvar=False, bias=True)
    np.testing.assert_allclose(result.covariance, population / n, rtol=0.05, atol=0.02 * np.abs(population).max() / n)


def test_bad_subset_counts():
    with pytest.raises(TooFewImagesError):
        self_projected_covariance(np.zeros((1, 3)), 5, 10)
    with pytest.raises(InputError):
        self_project(lambda idx: np.zeros(3), 10, 5, 1, np.random.default_rng(0))


@pytest.mark.parametrize("method", ["hourglass", "mig"])
def test_self_projected_matches_mig_covariance(testbed, method):
    """Sec 3.6 / Fig. 6: self-projected variances cluster around MIG's for an n = 400 set."""
    rng = np.random.default_rng(1)
    n, m = 400, 100
    images = np.sort(rng.choice(1000, n, replace=False))
    full = geoposition(testbed.observations(images))

    def locate(subset):
        chosen = images[subset]
        if method == "hourglass":
            return hourglass(testbed.ray_bundle(chosen)).point
        return geoposition(testbed.observations(chosen), full.point).point

    result = self_project(locate, n, m, 100, rng, to_metric=lambda p: full.frame.from_crs(p, full.crs))
    ratio = np.diag(result.covariance) / np.diag(full.covariance_enu)
    # 100 subsets: each variance is known to ~+/-15%; Hourglass runs a little higher (Fig. 6)
    assert np.all((ratio > 0.6) & (ratio < 1.8)), ratio
