"""Relative accuracy of two MIG points that share images, checked by Monte Carlo.

The testbed's linearized models are linear in their UTM frame everywhere, so a second ground
point 400 m away is measured by the same images through the same partials. One draw of every
image's parameter error moves both measurements; the estimates are solved here by dense
generalised least squares in UTM (not by the package), carried to ECEF by pyproj, and the
distance and height-difference errors compared with the package's first-order sigmas.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pyproj import Transformer

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.relative import mig_relative_accuracy
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets

OFFSET = np.array([300.0, -250.0, 40.0])  # the second point, UTM metres from the first
PIXEL_SIGMA = 0.5  # measurement noise of each point, independent between the points


def _second_point(observations):
    """The same images measuring truth + OFFSET (error-free measurements: G does not depend on them)."""
    out = []
    for o in observations:
        s = o.sensor
        out.append(dataclasses.replace(o, measurement=s.image_point + s.ground_partials @ (s.ground_point + OFFSET - s.ground_point)))
    return out


def test_two_points_sharing_ten_images_monte_carlo(testbed):
    noise = PIXEL_SIGMA**2 * np.eye(2)
    observations = [dataclasses.replace(o, measurement_covariance=noise)
                    for o in testbed.observations(datasets.balanced_subset(10).tolist())]
    truth = observations[0].sensor.ground_point  # every model is linearized at the truth point
    second = _second_point(observations)
    sets = ObservationSet(observations), ObservationSet(second)
    results = geoposition(sets[0]), geoposition(sets[1])
    rel = mig_relative_accuracy((sets[0], results[0]), (sets[1], results[1]))
    assert len(rel.shared_images) == 10
    # shared parameter errors cancel in the difference
    assert rel.distance_sigma < 0.5 * rel.independent_distance_sigma
    assert rel.height_difference_sigma < 0.5 * rel.independent_height_difference_sigma

    b = np.array([o.sensor.ground_partials for o in observations])
    a = np.array([o.sensor.sensor_partials for o in observations])
    cp = np.array([o.sensor.parameter_covariance for o in observations])
    w = np.linalg.inv(noise + a @ cp @ np.transpose(a, (0, 2, 1)))
    gain = np.linalg.solve(np.einsum("kji,kjl,klm->im", b, w, b), np.concatenate([b[k].T @ w[k] for k in range(10)], axis=1))
    rng = np.random.default_rng(8)
    trials = 4000
    lower = np.linalg.cholesky(cp)
    dp = np.einsum("kij,tkj->tki", lower, rng.normal(size=(trials, 10, cp.shape[1])))
    shared = np.einsum("kij,tkj->tki", a, dp).reshape(trials, 20)  # the same image errors for both points
    e1 = shared + rng.normal(0.0, PIXEL_SIGMA, (trials, 20))
    e2 = shared + rng.normal(0.0, PIXEL_SIGMA, (trials, 20))
    utm = observations[0].sensor.crs
    to_ecef = Transformer.from_crs(utm, "EPSG:4978", always_xy=True)
    to_geodetic = Transformer.from_crs(utm, "EPSG:4979", always_xy=True)
    x1, x2 = truth + e1 @ gain.T, truth + OFFSET + e2 @ gain.T
    ecef1, ecef2 = (np.column_stack(to_ecef.transform(*x.T)) for x in (x1, x2))
    distance = np.linalg.norm(ecef2 - ecef1, axis=1)
    height = to_geodetic.transform(*x2.T)[2] - np.asarray(to_geodetic.transform(*x1.T)[2])
    true_distance = np.linalg.norm(np.subtract(to_ecef.transform(*(truth + OFFSET)), to_ecef.transform(*truth)))
    true_height = to_geodetic.transform(*(truth + OFFSET))[2] - to_geodetic.transform(*truth)[2]
    assert np.std(distance) == pytest.approx(rel.distance_sigma, rel=0.05)
    assert np.std(height) == pytest.approx(rel.height_difference_sigma, rel=0.05)
    inside = np.abs(distance - true_distance) <= 1.6449 * rel.distance_sigma
    assert np.mean(inside) == pytest.approx(0.90, abs=0.02)
    inside = np.abs(height - true_height) <= 1.6449 * rel.height_difference_sigma
    assert np.mean(inside) == pytest.approx(0.90, abs=0.02)
