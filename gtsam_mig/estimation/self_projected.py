"""Self-projected covariance (Settergren & Merickel 2017, sec 3.5-3.6, eq 18).

Locate the point from many random m-subsets of the n images; the sample covariance C_m of those
estimates, scaled by m/n for the 1/n law (sec 2.2) and by the finite population correction
(n - 1)/(n - m), predicts the covariance of the n-image estimate:

    C_n = C_m (m / n) (n - 1) / (n - m)                                     (18)

It needs no a priori covariance, which makes it the error estimate of Hourglassing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import InputError, TooFewImagesError
from gtsam_mig.plumbing.validation import finite_array


def projection_factor(m: int, n: int) -> float:
    """(m / n) (n - 1) / (n - m), the factor of eq (18)."""
    if not 1 <= m < n:
        raise InputError(f"self-projection needs 1 <= m < n, got m = {m}, n = {n}")
    return (m / n) * (n - 1) / (n - m)


def self_projected_covariance(subset_points: ArrayLike, m: int, n: int) -> NDArray[np.float64]:
    """Eq (18) from the (k, d) estimates of k random m-subsets of the n images (k >= 2)."""
    points = finite_array(subset_points, (None, None), "subset estimates")
    if len(points) < 2:
        raise TooFewImagesError(f"a sample covariance needs at least 2 subset estimates, got {len(points)}")
    return np.atleast_2d(np.cov(points, rowvar=False)) * projection_factor(m, n)


@dataclass(frozen=True)
class SelfProjectedCovariance:
    """Eq (18) and the subset estimates it came from.

    Attributes
    ----------
    covariance : (3, 3)
        C_n, in the frame of the estimates.
    subset_points : (k, 3)
    subsets : (k, m)
        Indices of the images of each subset.
    m, n : int
    """

    covariance: NDArray[np.float64]
    subset_points: NDArray[np.float64]
    subsets: NDArray[np.intp]
    m: int
    n: int


def self_project(
    locate: Callable[[NDArray[np.intp]], ArrayLike],
    n: int,
    m: int,
    k: int,
    rng: np.random.Generator,
    to_metric: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
) -> SelfProjectedCovariance:
    """Run `locate` on `k` random `m`-subsets of range(n) and project their spread by eq (18).

    Parameters
    ----------
    locate : callable
        Indices of a subset of the n images -> its point estimate (3,).
    to_metric : callable, optional
        Maps the (k, 3) estimates into a metric frame (e.g. local ENU) before the covariance.
    """
    if k < 2:
        raise InputError(f"k must be at least 2, got {k}")
    projection_factor(m, n)  # validates m, n
    subsets = np.array([np.sort(rng.choice(n, m, replace=False)) for _ in range(k)])
    points = np.array([np.asarray(locate(subset), dtype=float) for subset in subsets])
    metric = points if to_metric is None else to_metric(points)
    return SelfProjectedCovariance(self_projected_covariance(metric, m, n), metric, subsets, m, n)

