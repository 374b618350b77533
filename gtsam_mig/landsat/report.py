"""Predicted residual errors of one corrected scene: per pixel, over all pixels, and at the worst
pixel (Levine 1981, sec III), with the errors the filter leaves in (unestimated deviations, rates).

After geodetic correction the residual at a frame point x is
epsilon(x) = D(x) Delta with Delta = z - z_hat over the twelve unknowns z = (delta, beta) (six
deviations, six rates) and D(x) = [mu(x), t(x) mu(x)] (eq 15 with eq 18). Unknowns the filter did
not estimate keep their initial uncertainty (Table 2) and leak into the estimated ones through the
control points (:func:`~gtsam_mig.landsat.maximal.error_covariance`); so the covariance of Delta
includes what the paper calls "neglected uncertainties in rates" (sec V: 8.6 m at 15 s from the
scene centre) and the fictitious P, R that absorb AT, CT (sec II).

Three 90% figures come out:

* **per pixel**: at each x, the 90% |epsilon_1|, |epsilon_2| (1.645 sigma) and radius (exact CE90
  of the 2x2 covariance);
* **over the scene** ("90% of pixels", Table 6's sense for one set of control points): the 90%
  quantile of the mixture over the grid;
* **worst pixel** (the scene maximum, the paper's gamma_1, gamma_2 and d_m, Table 4): the 90%
  quantile of max over the grid of |epsilon|, by Monte Carlo over Delta (the field is exactly
  Gaussian and linear in Delta, so this is a brute-force maximum, not a model). Sec III's analytic
  distributions (four corner deviations, no rates) are given next to it for comparison.

The map (:func:`plot_error_map`) needs matplotlib (``pip install gtsam-mig[plots]``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, special, stats

from gtsam_mig.estimation.accuracy import _probability_within, circular_error
from gtsam_mig.landsat.filter import FilterSolution, sigmas_for
from gtsam_mig.landsat.maximal import (
    CORNER_DEVIATIONS,
    DistanceError,
    corner_partials,
    error_covariance,
    maximal_errors,
)
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES
from gtsam_mig.plumbing.errors import InputError, MigError, ShapeError
from gtsam_mig.plumbing.validation import finite_number


@dataclass(frozen=True)
class SceneReport:
    """Predicted residual errors over one scene (module docstring).

    Attributes
    ----------
    points : (m, 2)
        The grid, local SOM metres (row-major, ``shape`` = (along, cross)).
    shape : (int, int)
    covariances : (m, 2, 2)
        Covariance of epsilon(x) at each grid point.
    ct90, at90, radial90 : (m,)
        Per-pixel 90% cross-track, along-track and radial errors (m).
    scene90 : dict
        ``ct``, ``at``, ``dist``: 90% of the pixels (m).
    worst90 : dict
        ``ct``, ``at``, ``dist``: 90% quantile of the scene maximum (m), Monte Carlo.
    levine90 : dict
        ``ct``, ``at``, ``dist``: sec III's analytic gamma_1, gamma_2, d_m (four deviations, no rates).
    probability : float
    include_rates : bool
    samples : int
    control_points : (N, 2)
    names : tuple of str
        The estimated deviations.
    """

    points: NDArray[np.float64]
    shape: tuple[int, int]
    covariances: NDArray[np.float64] = field(repr=False)
    ct90: NDArray[np.float64] = field(repr=False)
    at90: NDArray[np.float64] = field(repr=False)
    radial90: NDArray[np.float64] = field(repr=False)
    scene90: dict[str, float]
    worst90: dict[str, float]
    levine90: dict[str, float]
    probability: float
    include_rates: bool
    samples: int
    control_points: NDArray[np.float64] = field(repr=False)
    names: tuple[str, ...] = ()

    def to_dict(self, with_grid: bool = False) -> dict:
        out = {"probability": self.probability, "include_rates": self.include_rates, "samples": self.samples,
               "grid_shape": list(self.shape), "estimated": list(self.names),
               "per_pixel_max": {"ct": float(self.ct90.max()), "at": float(self.at90.max()), "dist": float(self.radial90.max())},
               "scene": self.scene90, "worst_pixel": self.worst90, "levine_sec3": self.levine90}
        if with_grid:
            out["grid"] = [{"x": float(p[0]), "y": float(p[1]), "ct": float(c), "at": float(a), "dist": float(r)}
                           for p, c, a, r in zip(self.points, self.ct90, self.at90, self.radial90)]
        return out


def _unknowns(solution: FilterSolution) -> tuple[NDArray[np.bool_], NDArray[np.float64] | None]:
    """Which of the 12 unknowns (6 deviations, 6 rates) are estimated, and their prior sigmas."""
    estimated = np.zeros(12, dtype=bool)
    index = [DEVIATIONS.index(n) for n in solution.names]
    estimated[index] = True
    if solution.rates:
        estimated[[6 + i for i in index]] = True
    if solution.prior is None and solution.rate_prior is None:
        return estimated, None
    prior = np.full(12, np.inf)  # an unprior-ed estimated unknown: zero prior weight
    if solution.prior is not None:
        prior[index] = solution.prior
    if solution.rate_prior is not None:
        prior[[6 + i for i in index]] = solution.rate_prior
    return estimated, prior[estimated]


def _design12(mu6: NDArray[np.float64], times: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate([mu6, times[:, None, None] * mu6], axis=2)


def error_covariance12(
    solution: FilterSolution,
    initial: Mapping[str, float] = TABLE2_DEVIATIONS,
    initial_rates: Mapping[str, float] = TABLE2_RATES,
    include_rates: bool = True,
) -> NDArray[np.float64]:
    """Covariance (12, 12) of Delta = z - z_hat over the six deviations and six rates."""
    truth = np.concatenate([sigmas_for(DEVIATIONS, initial),
                            sigmas_for(DEVIATIONS, initial_rates) if include_rates else np.zeros(6)])
    estimated, prior = _unknowns(solution)
    design = solution.design
    sigmas = design.sigmas * (np.sqrt(solution.variance_factor) if solution.variance_factor_applied else 1.0)
    # all six partials from the geometry: a solution from ControlPointFilter.solve knows only the estimated ones
    mu6 = solution.geometry.partials(design.locations, DEVIATIONS, design.heights)
    return error_covariance(_design12(mu6, solution.times), sigmas, estimated, truth, prior)


def _mixture_quantile(cdf, probability: float, high: float) -> float:
    """A with mean over pixels of cdf(A) = probability (`cdf` gives every pixel's probability)."""
    return float(optimize.brentq(lambda a: np.mean(cdf(a)) - probability, 0.0, high, xtol=1e-6))


def scene_report(
    solution: FilterSolution,
    *,
    grid: int = 15,
    heights: ArrayLike | None = None,
    probability: float = 0.9,
    include_rates: bool = True,
    initial: Mapping[str, float] = TABLE2_DEVIATIONS,
    initial_rates: Mapping[str, float] = TABLE2_RATES,
    samples: int = 4000,
    seed: int = 0,
) -> SceneReport:
    """The predicted residual errors of a filter solution over its scene (module docstring).

    Parameters
    ----------
    grid : int
        n x n frame points, corners included (15: the paper's).
    heights : (n^2,), optional
        Ellipsoidal heights of the grid points (default 0).
    include_rates : bool
        Add the errors of the unestimated rates (Table 2's rate uncertainties).
    samples : int
        Monte Carlo draws of Delta for the worst-pixel figure (its 90% quantile to ~1%).
    """
    if not isinstance(solution, FilterSolution):
        raise InputError(f"scene_report needs a FilterSolution (ControlPointFilter.fit), got {type(solution).__name__}")
    probability = finite_number(probability, "probability")
    if not 0 < probability < 1:
        raise InputError(f"probability must be in (0, 1), got {probability}")
    for value, name in ((grid, "grid"), (samples, "samples"), (seed, "seed")):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise InputError(f"{name} must be an integer, got {value!r}")
    if not isinstance(include_rates, (bool, np.bool_)):
        raise InputError(f"include_rates must be True or False, got {include_rates!r}")
    if grid < 2 or samples < 100:
        raise InputError(f"need grid >= 2 and samples >= 100, got {grid}, {samples}")
    geometry = solution.geometry
    points = geometry.grid(grid)
    if heights is not None and np.ndim(heights) > 0 and np.shape(heights) != (len(points),):
        raise ShapeError(f"heights must be one number or one per grid point ({grid} x {grid} = {len(points)}), "
                         f"got shape {np.shape(heights)}")
    mu6 = geometry.partials(points, DEVIATIONS, heights)
    times = geometry.time_and_angle(points, heights)[0]
    d = _design12(mu6, times)
    cov_delta = error_covariance12(solution, initial, initial_rates, include_rates)
    cov = d @ cov_delta @ np.transpose(d, (0, 2, 1))
    cov = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
    z = stats.norm.ppf(0.5 + probability / 2)
    ct, at = z * np.sqrt(cov[:, 0, 0]), z * np.sqrt(cov[:, 1, 1])
    radial = np.array([circular_error(c, probability) for c in cov])
    high = 3 * max(radial.max(), 1e-9)
    eigen = [np.linalg.eigvalsh(c) for c in cov]
    within = [_probability_within(max(l1, 1e-12), max(l2, 1e-12)) for l1, l2 in eigen]
    scene90 = {
        "ct": _mixture_quantile(lambda a: 2 * special.ndtr(a / np.sqrt(cov[:, 0, 0])) - 1, probability, high),
        "at": _mixture_quantile(lambda a: 2 * special.ndtr(a / np.sqrt(cov[:, 1, 1])) - 1, probability, high),
        "dist": _mixture_quantile(lambda a: np.array([f(a) for f in within]), probability, high),
    }

    # worst pixel: brute-force maximum of the Gaussian field over the grid
    values, vectors = np.linalg.eigh(0.5 * (cov_delta + cov_delta.T))
    root = vectors * np.sqrt(np.clip(values, 0.0, None))
    rng = np.random.default_rng(seed)
    maxima = []
    for start in range(0, samples, 500):
        draws = rng.standard_normal((min(500, samples - start), 12)) @ root.T
        eps = np.einsum("gij,sj->sgi", d, draws)
        maxima.append(np.column_stack([np.abs(eps[:, :, 0]).max(axis=1), np.abs(eps[:, :, 1]).max(axis=1),
                                       np.linalg.norm(eps, axis=2).max(axis=1)]))
    m = np.concatenate(maxima)
    worst90 = dict(zip(("ct", "at", "dist"), (float(v) for v in np.quantile(m, probability, axis=0))))

    # sec III: gamma_1, gamma_2, d_m from the four corner deviations alone (the paper's theory)
    sigmas = solution.design.sigmas * (np.sqrt(solution.variance_factor) if solution.variance_factor_applied else 1.0)
    prior = None
    if solution.prior is not None:
        prior = np.array([dict(zip(solution.names, solution.prior))[n] for n in CORNER_DEVIATIONS if n in solution.names])
    cov4 = error_covariance(geometry.partials(solution.design.locations, CORNER_DEVIATIONS, solution.design.heights), sigmas, [n in solution.names for n in CORNER_DEVIATIONS],
                            sigmas_for(CORNER_DEVIATIONS, initial), prior)
    g1, g2 = maximal_errors(cov4, corner_partials(geometry))
    levine90 = {"ct": g1.quantile(probability), "at": g2.quantile(probability), "dist": DistanceError(g1, g2).quantile(probability)}
    return SceneReport(points, (grid, grid), cov, ct, at, radial, scene90, worst90, levine90, probability,
                       include_rates, samples, solution.design.locations, solution.names)


def plot_error_map(report: SceneReport, path: str | Path, title: str | None = None) -> Path:
    """A PNG of the per-pixel 90% radial error over the scene, the control points marked.

    Raises
    ------
    MigError
        Without matplotlib (``pip install gtsam-mig[plots]``).
    """
    if not isinstance(report, SceneReport):
        raise InputError(f"plot_error_map needs a SceneReport (scene_report), got {type(report).__name__}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MigError("the error map needs matplotlib: pip install gtsam-mig[plots]") from exc
    path = Path(path)
    ny, nx = report.shape
    x = report.points[:, 0].reshape(ny, nx) / 1e3
    y = report.points[:, 1].reshape(ny, nx) / 1e3
    figure, axes = plt.subplots(figsize=(6.0, 5.6), constrained_layout=True)
    image = axes.pcolormesh(x, y, report.radial90.reshape(ny, nx), shading="gouraud", cmap="viridis")
    figure.colorbar(image, ax=axes, label=f"predicted {100 * report.probability:g}% radial error (m)")
    axes.plot(report.control_points[:, 0] / 1e3, report.control_points[:, 1] / 1e3, "r^", label="control points")
    axes.set_xlabel("cross-track X1 (km)")
    axes.set_ylabel("along-track X2 (km)")
    axes.set_aspect("equal")
    axes.legend(loc="lower right", fontsize=8)
    w = report.worst90
    axes.set_title(title or (f"estimated {', '.join(report.names)}; {100 * report.probability:g}% of pixels "
                             f"{report.scene90['dist']:.1f} m, worst pixel {w['dist']:.1f} m"
                             + (" (with rates)" if report.include_rates else "")), fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
