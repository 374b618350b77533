"""The Landsat filter's outlier test where its threshold matters (public API only).

Levine (1981, sec I) rejects a control point whose statistic exceeds lambda^2 = chi-square(2) at
99%, 9.21. A test whose planted outlier fails any threshold cannot tell 9.21 from 5.99 (the 95%
quantile); here the outlier is scaled so that its statistic lands between the two.

The statistic of one planted displacement a u (all other displacements zero, so the true
deviations are zero) is c a^2 for a fixed c, whatever the exact form of the statistic: c is
found through the public threshold argument itself, by bisection at threshold 1.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.landsat.filter import ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import MSSGeometry


@pytest.fixture(scope="module")
def setting():
    geometry = MSSGeometry()
    rng = np.random.default_rng(11)
    locations = rng.uniform(-0.9, 0.9, (12, 2)) * geometry.half_size
    return ControlPointFilter(geometry, 10.0, 12.0), locations, 5


def _points(locations, planted, size):
    displacements = np.zeros((len(locations), 2))
    displacements[planted] = size * np.array([0.6, 0.8])
    return [ControlPoint(p, d, name=str(k)) for k, (p, d) in enumerate(zip(locations, displacements))]


def _scale_for_unit_statistic(filt, locations, planted):
    """The displacement size whose largest statistic is 1 (bisection on log size)."""
    low, high = 1e-2, 1e3
    for _ in range(40):
        middle = np.sqrt(low * high)
        rejected = filt.fit_rejecting_outliers(_points(locations, planted, middle), threshold=1.0).rejected
        low, high = (low, middle) if rejected else (middle, high)
    return np.sqrt(low * high)


def test_the_default_threshold_is_the_99_percent_quantile(setting):
    filt, locations, planted = setting
    unit = _scale_for_unit_statistic(filt, locations, planted)
    threshold = stats.chi2.ppf(0.99, 2)  # 9.2103
    between = np.sqrt(0.5 * (stats.chi2.ppf(0.95, 2) + threshold)) * unit  # statistic 7.6: > 5.99, < 9.21
    rejected = filt.fit_rejecting_outliers(_points(locations, planted, between)).rejected
    assert rejected == []
    above = np.sqrt(threshold * 1.01) * unit
    rejected = filt.fit_rejecting_outliers(_points(locations, planted, above)).rejected
    assert [cp.name for cp in rejected] == [str(planted)]
    below = np.sqrt(threshold * 0.99) * unit
    assert filt.fit_rejecting_outliers(_points(locations, planted, below)).rejected == []
    # an explicit threshold is honoured the same way
    assert filt.fit_rejecting_outliers(_points(locations, planted, between), threshold=5.99).rejected[0].name == str(planted)


def test_the_statistic_is_quadratic_in_the_outlier(setting):
    """The calibration's premise: doubling the displacement quadruples the statistic."""
    filt, locations, planted = setting
    unit = _scale_for_unit_statistic(filt, locations, planted)
    assert filt.fit_rejecting_outliers(_points(locations, planted, 2.0 * unit * 1.001), threshold=4.0).rejected
    assert not filt.fit_rejecting_outliers(_points(locations, planted, 2.0 * unit * 0.999), threshold=4.0).rejected
