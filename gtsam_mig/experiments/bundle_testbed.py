"""A bundle-adjustment testbed of RPC images, for tests and the scale benchmark.

Images are RPCs fitted (:func:`~gtsam_mig.sensors.rpc_fit.fit_rpc`, ~0.005 px) to the physical
WorldView-1-like models of :mod:`gtsam_mig.experiments.synthetic` (ten base geometries, each perturbed), with
RPC00B accuracies ERR_BIAS / ERR_RAND. Each image gets a true image-space bias drawn from its
ERR_BIAS prior; tie points are scattered over +/- 2 km around 36 N 117.5 W 1700 m; each image sees
each point with a given probability; measurements are the biased projections plus ERR_RAND and
matching noise; a few points are control points with 0.1 m priors.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.bundle import BundleProblem
from gtsam_mig.experiments.synthetic import PERTURBATION_SIGMAS, TRUTH_LATLONH, _geometries
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.sensors.pushbroom import PushbroomModel
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_error import BiasedRPCModel
from gtsam_mig.sensors.rpc_fit import fit_rpc

#: The fitting box of the RPCs: +/- 0.03 deg longitude, +/- 0.025 deg latitude, 1500..1900 m.
BOX = ((TRUTH_LATLONH[1] - 0.03, TRUTH_LATLONH[1] + 0.03), (TRUTH_LATLONH[0] - 0.025, TRUTH_LATLONH[0] + 0.025), (1500.0, 1900.0))


@dataclass(frozen=True)
class BundleTruth:
    """What the testbed knows and the adjustment must find."""

    points: NDArray[np.float64]         # (P, 3) ENU
    biases: NDArray[np.float64]         # (N, 2) true image-space biases, pixels
    rpc_fit_error: float                # worst RPC fit error over all images, pixels


@lru_cache(maxsize=8)
def _fitted_rpcs(n_images: int, seed: int, err_bias: float, err_rand: float) -> tuple[tuple[RPCModel, ...], float]:
    """The RPC fits (~0.3 s an image), kept for the next call with the same arguments."""
    rng = np.random.default_rng([seed, 1])
    geometries = _geometries()
    rpcs, worst = [], 0.0
    for i in range(n_images):
        truth = rng.normal(0.0, PERTURBATION_SIGMAS) * (0.0 if i < len(geometries) else 1.0)
        physical = PushbroomModel(geometries[i % len(geometries)], truth)
        fit = fit_rpc(physical, *BOX, grid=9, layers=4, err_bias=err_bias, err_rand=err_rand)
        worst = max(worst, fit.max_error)
        rpcs.append(RPCModel(fit.coefficients, validity="ignore", name=f"image{i:03d}"))
    return tuple(rpcs), worst


def rpc_images(n_images: int, seed: int = 0, err_bias: float = 2.0, err_rand: float = 0.2) -> tuple[list[BiasedRPCModel], float]:
    """n RPC images fitted to perturbed synthetic WorldView-1 geometries, and the worst fit error."""
    rpcs, worst = _fitted_rpcs(n_images, seed, err_bias, err_rand)
    return [BiasedRPCModel(rpc) for rpc in rpcs], worst


def rpc_bundle_testbed(
    n_images: int = 10,
    n_points: int = 100,
    visibility: float = 0.6,
    n_control: int = 4,
    seed: int = 0,
    matching_sigma: float = 0.1,
    initial_error: float = 3.0,
    image_seed: int | None = None,
) -> tuple[BundleProblem, BundleTruth]:
    """The problem and its truth (module docstring); `image_seed` (default `seed`) draws the
    image geometries, so several blocks can share one set of (cached) RPC fits."""
    images, worst = rpc_images(n_images, seed if image_seed is None else image_seed)
    rng = np.random.default_rng([seed, 2])
    lat, lon, h = TRUTH_LATLONH
    frame = LocalFrame.at([lon, lat, h], GEODETIC)
    points = np.column_stack([rng.uniform(-2000, 2000, (n_points, 2)), rng.uniform(-60, 60, n_points)])
    biases = np.array([rng.multivariate_normal(np.zeros(2), img.parameter_covariance) for img in images])
    seen = rng.random((n_images, n_points)) < visibility
    for j in np.flatnonzero(seen.sum(axis=0) < 2):  # every tie point gets two views
        seen[rng.choice(n_images, 2, replace=False), j] = True
    image_index, point_index = np.nonzero(seen)
    geodetic = frame.to_crs(points, GEODETIC)
    measurements = np.empty((len(image_index), 2))
    covariances = np.empty((len(image_index), 2, 2))
    for i, img in enumerate(images):
        rows = np.flatnonzero(image_index == i)
        cov = img.random_covariance + matching_sigma**2 * np.eye(2)
        noise = rng.multivariate_normal(np.zeros(2), cov, size=len(rows))
        measurements[rows] = img.rpc.ground_to_image(geodetic[point_index[rows]]) + biases[i] + noise
        covariances[rows] = cov
    control = {j: (points[j] + rng.normal(0, 0.1, 3), 0.01 * np.eye(3)) for j in range(n_control)}
    initial = points + rng.normal(0.0, initial_error, points.shape)
    problem = BundleProblem(images, frame, image_index, point_index, measurements, covariances, initial, control)
    return problem, BundleTruth(points, biases, worst)


def sparse_bundle_testbed(
    n_images: int = 2000,
    n_points: int = 200_000,
    views: tuple[int, int] = (3, 8),
    n_control: int = 20,
    seed: int = 0,
    distinct_geometries: int = 40,
    matching_sigma: float = 0.1,
    initial_error: float = 3.0,
) -> tuple[BundleProblem, BundleTruth]:
    """A sparse block: images along a strip, each point seen by 3-8 consecutive images.

    The images are numbered along a strip and point j is seen by `n_j` (uniform in `views`)
    consecutive images starting at a random one, so an image shares points only with its
    neighbours within 7 places and the reduced camera system is banded. RPC fitting costs
    ~0.3 s an image, so `distinct_geometries` fitted RPCs are cycled through the images (each
    image keeps its own bias parameters and their prior); consecutive images still differ in
    geometry. Points, biases, noise and control as in :func:`rpc_bundle_testbed`.
    """
    distinct, worst = rpc_images(min(distinct_geometries, n_images), seed)
    images = [distinct[i % len(distinct)] if i < len(distinct) else BiasedRPCModel(distinct[i % len(distinct)].rpc)
              for i in range(n_images)]
    rng = np.random.default_rng([seed, 3])
    lat, lon, h = TRUTH_LATLONH
    frame = LocalFrame.at([lon, lat, h], GEODETIC)
    points = np.column_stack([rng.uniform(-2000, 2000, (n_points, 2)), rng.uniform(-60, 60, n_points)])
    biases = np.array([rng.multivariate_normal(np.zeros(2), img.parameter_covariance) for img in images])
    counts = rng.integers(views[0], views[1] + 1, n_points)
    first = rng.integers(0, n_images - views[1] + 1, n_points)
    point_index = np.repeat(np.arange(n_points), counts)
    image_index = np.repeat(first, counts) + np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    geodetic = frame.to_crs(points, GEODETIC)
    measurements = np.empty((len(image_index), 2))
    covariances = np.empty((len(image_index), 2, 2))
    order = np.argsort(image_index, kind="stable")
    bounds = np.searchsorted(image_index[order], np.arange(n_images + 1))
    for i, img in enumerate(images):
        rows = order[bounds[i] : bounds[i + 1]]
        cov = img.random_covariance + matching_sigma**2 * np.eye(2)
        lower = np.linalg.cholesky(cov)
        noise = rng.standard_normal((len(rows), 2)) @ lower.T
        measurements[rows] = img.rpc.ground_to_image(geodetic[point_index[rows]]) + biases[i] + noise
        covariances[rows] = cov
    control = {j: (points[j] + rng.normal(0, 0.1, 3), 0.01 * np.eye(3)) for j in range(n_control)}
    initial = points + rng.normal(0.0, initial_error, points.shape)
    problem = BundleProblem(images, frame, image_index, point_index, measurements, covariances, initial, control)
    return problem, BundleTruth(points, biases, worst)


def with_blunders(
    problem: BundleProblem, fraction: float = 0.02, pixels: tuple[float, float] = (5.0, 100.0), seed: int = 0
) -> tuple[BundleProblem, NDArray[np.intp]]:
    """The problem with `fraction` of its measurements moved by |b| ~ U(`pixels`) in a random
    direction (mismatched tie points), and the (sorted) indices of the moved measurements."""
    rng = np.random.default_rng([seed, 4])
    m = problem.n_observations
    moved = np.sort(rng.choice(m, max(1, int(round(fraction * m))), replace=False))
    angle = rng.uniform(0.0, 2.0 * np.pi, len(moved))
    size = rng.uniform(*pixels, len(moved))
    measurements = problem.measurements.copy()
    measurements[moved] += size[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    bad = BundleProblem(problem.images, problem.frame, problem.image_index, problem.point_index, measurements,
                        problem.measurement_covariances, problem.initial_points, problem.control,
                        problem.parameter_correlation)
    return bad, moved
