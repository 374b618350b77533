"""Blocks of batch observations that several batch test modules share."""

from __future__ import annotations

import warnings

import numpy as np

from gtsam_mig.estimation.batch import BatchObservations
from gtsam_mig.experiments.synthetic import rpc_block


def ragged_rpc_block(n_points: int, seed: int, keep_seed: int) -> BatchObservations:
    """`n_points` points x 5 RPC images (rpc_block(seed)) with about 30% of the rows dropped at random
    (keep_seed), leaving 2..5 images per point (points 0-2 keep all five), a NaN measurement
    (point 5), a measurement covariance that is not positive semidefinite (point 6) and a
    blunder of (40, -25) px (point 1)."""
    warnings.simplefilter("ignore")
    batch, _ = rpc_block(n_points, n_images=5, seed=seed)
    keep = np.random.default_rng(keep_seed).random(len(batch)) > 0.3
    keep[batch.point_index < 3] = True
    measurements = batch.measurements.copy()
    covariances = batch.measurement_covariances.copy()
    measurements[np.nonzero(batch.point_index == 5)[0][0]] = np.nan
    covariances[np.nonzero(batch.point_index == 6)[0][0]] = [[1.0, 2.0], [2.0, 1.0]]
    measurements[np.nonzero(batch.point_index == 1)[0][1]] += [40.0, -25.0]  # a blunder
    return BatchObservations(batch.sensors, batch.point_index[keep], batch.image_index[keep], measurements[keep],
                             covariances[keep], n_points=batch.n_points)


#: Images per point of :func:`subsets_of_testbed`.
SUBSET_SIZES = [2, 3, 4, 6, 9, 5]


def subsets_of_testbed(testbed, seed: int = 1) -> BatchObservations:
    """The authors' testbed (linearized sensors in UTM, zero C_m): each point of
    :data:`SUBSET_SIZES` a different random subset (`seed`) of its 1000 images."""
    rng = np.random.default_rng(seed)
    chosen = [rng.choice(1000, n, replace=False) for n in SUBSET_SIZES]
    used = np.unique(np.concatenate(chosen))
    observations = testbed.observations(used)
    position = {int(i): k for k, i in enumerate(used)}
    image = np.array([position[int(i)] for c in chosen for i in c])
    point = np.repeat(np.arange(len(SUBSET_SIZES)), SUBSET_SIZES)
    return BatchObservations([o.sensor for o in observations], point, image,
                             np.array([observations[j].measurement for j in image]), np.zeros((len(image), 2, 2)))
