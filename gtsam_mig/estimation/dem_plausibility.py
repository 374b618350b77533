"""A coarse DEM as a plausibility test of adjusted ground points.

A tie point seen in two images has one degree of freedom of redundancy, across the epipolar
line; a mismatch along the epipolar line moves its height and leaves no residual, so no test of
residuals finds it (:mod:`gtsam_mig.estimation.reliability` flags such points as untestable). An
independent height -- SRTM, Copernicus GLO-30, any DEM with a stated sigma -- can: for a point X
with covariance C_X (ENU), the difference d = h(X) - D(E(X), N(X)) from the DEM surface D has
variance

    s^2 = g' C_X g + sigma_d^2 + sigma_z^2 + |grad D|^2 sigma_xy^2,     g = (-dD/dE, -dD/dN, 1),

the point's own uncertainty carried through the slope, plus the DEM's random error, its common
vertical offset and its horizontal registration through the slope (:meth:`DEM.height_variance`,
the terms :class:`~gtsam_mig.geometry.dem_height.DemHeightModel` uses). The test z = d / s is
standard normal for a point that lies on the surface the DEM describes; |z| above the two-sided
critical value at `alpha` marks the point implausible. A DEM's errors are not Gaussian (a tens
of metres hillside error in SRTM, buildings and trees in a DSM), so its sigma is what the user
states for this terrain and the test is a gate for gross blunders, not an accuracy check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from gtsam_mig.estimation.snooping import check_alpha
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.plumbing.errors import ShapeError
from gtsam_mig.plumbing.validation import finite_array

#: The level of the plausibility test unless another is given: 1 in 1000 points on the surface
#: flagged (|z| > 3.29).
DEFAULT_PLAUSIBILITY_ALPHA = 0.001


@dataclass(frozen=True)
class DemPlausibility:
    """The plausibility test of n points against a DEM (module docstring).

    Attributes
    ----------
    difference : (n,)
        d = h - D(lon, lat) (m); NaN where the DEM has no height (off the grid, a hole).
    sigma : (n,)
        s, the combined standard deviation (m).
    statistic : (n,)
        z = d / s.
    p_value : (n,)
        Two-sided, P(|Z| >= |z|); 1 where the DEM says nothing.
    implausible : (n,) bool
        p below `alpha`.
    covered : (n,) bool
        The DEM has a height there.
    alpha : float
    """

    difference: NDArray[np.float64]
    sigma: NDArray[np.float64]
    statistic: NDArray[np.float64]
    p_value: NDArray[np.float64]
    implausible: NDArray[np.bool_]
    covered: NDArray[np.bool_]
    alpha: float


def dem_plausibility(
    dem: DEM,
    frame: LocalFrame,
    points_enu: ArrayLike,
    covariances_enu: ArrayLike,
    alpha: float = DEFAULT_PLAUSIBILITY_ALPHA,
) -> DemPlausibility:
    """Test n points (ENU of `frame`, with their (n, 3, 3) covariances) against `dem`.

    A point without a covariance (NaN rows: not estimated) is tested with the DEM's variance
    alone and its horizontal position taken as exact.
    """
    alpha = check_alpha(alpha)
    points = finite_array(points_enu, (None, 3), "points")
    covariances = np.asarray(covariances_enu, dtype=float)
    if covariances.shape != (len(points), 3, 3):
        raise ShapeError(f"covariances must be ({len(points)}, 3, 3), got {covariances.shape}")
    lonlath = frame.to_crs(points, GEODETIC)
    surface = dem.height_at(lonlath[:, :2])
    covered = np.isfinite(surface)
    gradient = np.zeros((len(points), 2))
    if covered.any():
        gradient[covered] = dem.gradient_enu(frame, points[covered])
    gradient = np.nan_to_num(gradient)
    g = np.column_stack([-gradient, np.ones(len(points))])
    point_variance = np.einsum("ni,nij,nj->n", g, np.nan_to_num(covariances), g)
    sigma = np.sqrt(point_variance + dem.height_variance(gradient))
    difference = np.where(covered, lonlath[:, 2] - surface, np.nan)
    statistic = np.where(covered, difference / sigma, 0.0)
    p_value = np.where(covered, special.erfc(np.abs(statistic) / np.sqrt(2.0)), 1.0)
    return DemPlausibility(difference, sigma, statistic, p_value, covered & (p_value < alpha), covered, alpha)
