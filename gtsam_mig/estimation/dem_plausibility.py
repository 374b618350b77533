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

A coarse DEM is often offset as a whole from the block (SRTM over the Pleiades triplet sits
16.8 m above the s2p DSM, the median over its tie points): with ``estimate_offset`` the common
vertical offset is estimated from the points themselves, robustly as the median of d (the mean
would follow the blunders), and each point is tested on d - offset; the offset's own variance,
(pi / 2) mean(s^2) / n for a median, replaces the DEM's ``offset_sigma`` term.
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
    offset : float
        The common vertical offset taken out of d (m; 0 unless estimated).
    """

    difference: NDArray[np.float64]
    sigma: NDArray[np.float64]
    statistic: NDArray[np.float64]
    p_value: NDArray[np.float64]
    implausible: NDArray[np.bool_]
    covered: NDArray[np.bool_]
    alpha: float
    offset: float = 0.0


def dem_plausibility(
    dem: DEM,
    frame: LocalFrame,
    points_enu: ArrayLike,
    covariances_enu: ArrayLike,
    alpha: float = DEFAULT_PLAUSIBILITY_ALPHA,
    estimate_offset: bool = False,
) -> DemPlausibility:
    """Test n points (ENU of `frame`, with their (n, 3, 3) covariances) against `dem`.

    A point without a covariance (NaN rows: not estimated) is tested with the DEM's variance
    alone and its horizontal position taken as exact. With `estimate_offset` the DEM's common
    vertical offset is estimated from the points (module docstring).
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
    variance = point_variance + dem.height_variance(gradient)
    difference = np.where(covered, lonlath[:, 2] - surface, np.nan)
    offset = 0.0
    if estimate_offset and covered.any():
        offset = float(np.median(difference[covered]))
        # the median's variance replaces the DEM's common offset term
        variance = variance - dem.offset_sigma**2 + 0.5 * np.pi * float(np.mean(variance[covered])) / int(covered.sum())
    sigma = np.sqrt(variance)
    statistic = np.where(covered, (difference - offset) / sigma, 0.0)
    p_value = np.where(covered, special.erfc(np.abs(statistic) / np.sqrt(2.0)), 1.0)
    return DemPlausibility(difference, sigma, statistic, p_value, covered & (p_value < alpha), covered, alpha, offset)
