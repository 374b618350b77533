"""Relative accuracy of two ground points: their joint covariance, distance and height difference.

Settergren & Merickel (2017, sec 1): MIG "can determine the locations and joint covariance of
many ground points". Two points measured in the same images share those images' sensor-parameter
errors, so their errors correlate and largely cancel in a difference: a distance or a height
difference (mensuration) is known far better than either point.

For MIG, point k's error is to first order X_k - X_k,true = G_k e_k with G_k = C_k B_k' W_k (eq 6
and the normal equations; ENU of the point's own frame) and e_k the stacked image errors of its
images, e_k,i = m_k,i + A_k,i dp_i (measurement noise and the image's parameter error). The
measurement noise of different points is independent; an image seen by both points carries the
same dp_i, so

    Cov(X_1, X_2) = G_1 K G_2',      K_ij = A_1,i Cov(dp_i, dp_j) A_2,j',

with Cov(dp_i, dp_i) = C_p,i for an image both see (and zero between different images unless a
joint covariance says otherwise, :class:`~gtsam_mig.geometry.correlation.JointParameterCovariance`).
Both points are carried into body-fixed Cartesian coordinates (each frame's Jacobian from
pyproj), where the difference D = X_2 - X_1 has covariance C_1 + C_2 - C_12 - C_21. The distance
|D| has sigma (u' C_D u)^1/2 with u = D / |D|, the ellipsoidal height difference h_2 - h_1 has
gradient (-n_1, n_2) (the ellipsoid normals), and their 90% intervals are +- 1.6449 sigma (first
order: the sigma must be small against the distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.accuracy import LE90_FACTOR
from gtsam_mig.estimation.mig import GeopositionResult
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.plumbing.errors import InputError


@dataclass(frozen=True)
class RelativeAccuracy:
    """The joint accuracy of two points and of their distance and height difference (module docstring).

    Attributes
    ----------
    joint_covariance : (6, 6)
        Of (X_1, X_2) in body-fixed Cartesian metres (ECEF on Earth).
    difference : (3,)
        D = X_2 - X_1 (body-fixed, m).
    difference_covariance : (3, 3)
    distance, distance_sigma : float
        |D| and its standard deviation (m).
    height_difference, height_difference_sigma : float
        h_2 - h_1 (ellipsoidal, m) and its standard deviation.
    distance_interval90, height_difference_interval90 : (2,)
        The 90% intervals, value +- 1.6449 sigma.
    independent_distance_sigma, independent_height_difference_sigma : float
        The same sigmas if the two points' errors were independent (C_12 = 0): what sharing the
        images saves.
    shared_images : tuple of str
    """

    joint_covariance: NDArray[np.float64]
    difference: NDArray[np.float64]
    difference_covariance: NDArray[np.float64]
    distance: float
    distance_sigma: float
    height_difference: float
    height_difference_sigma: float
    independent_distance_sigma: float
    independent_height_difference_sigma: float
    shared_images: tuple[str, ...]

    @property
    def distance_interval90(self) -> NDArray[np.float64]:
        return self.distance + LE90_FACTOR * self.distance_sigma * np.array([-1.0, 1.0])

    @property
    def height_difference_interval90(self) -> NDArray[np.float64]:
        return self.height_difference + LE90_FACTOR * self.height_difference_sigma * np.array([-1.0, 1.0])

    def to_dict(self) -> dict:
        return {
            "distance_m": self.distance, "distance_sigma_m": self.distance_sigma,
            "distance_interval90_m": self.distance_interval90.tolist(),
            "height_difference_m": self.height_difference, "height_difference_sigma_m": self.height_difference_sigma,
            "height_difference_interval90_m": self.height_difference_interval90.tolist(),
            "independent_distance_sigma_m": self.independent_distance_sigma,
            "independent_height_difference_sigma_m": self.independent_height_difference_sigma,
            "shared_images": list(self.shared_images),
        }


def relative_accuracy(
    points: tuple[NDArray[np.float64], NDArray[np.float64]],
    normals: tuple[NDArray[np.float64], NDArray[np.float64]],
    heights: tuple[float, float],
    joint_covariance: NDArray[np.float64],
    shared_images: tuple[str, ...] = (),
) -> RelativeAccuracy:
    """Distance and height difference of two points from their joint body-fixed covariance (6, 6)
    (module docstring); `normals` are the ellipsoid normals at the points, `heights` their
    ellipsoidal heights."""
    x1, x2 = (np.asarray(p, dtype=float) for p in points)
    joint = 0.5 * (joint_covariance + joint_covariance.T)
    difference = x2 - x1
    distance = float(np.linalg.norm(difference))
    if distance == 0.0:
        raise InputError("the two points coincide: their distance has no direction")
    u = difference / distance
    g_distance = np.concatenate([-u, u])
    g_height = np.concatenate([-normals[0], normals[1]])
    independent = joint.copy()
    independent[:3, 3:] = independent[3:, :3] = 0.0
    select = np.hstack([-np.eye(3), np.eye(3)])
    return RelativeAccuracy(
        joint_covariance=joint,
        difference=difference,
        difference_covariance=select @ joint @ select.T,
        distance=distance,
        distance_sigma=float(np.sqrt(max(g_distance @ joint @ g_distance, 0.0))),
        height_difference=float(heights[1] - heights[0]),
        height_difference_sigma=float(np.sqrt(max(g_height @ joint @ g_height, 0.0))),
        independent_distance_sigma=float(np.sqrt(g_distance @ independent @ g_distance)),
        independent_height_difference_sigma=float(np.sqrt(g_height @ independent @ g_height)),
        shared_images=tuple(shared_images),
    )


def _gain(observations: ObservationSet, result: GeopositionResult) -> tuple[NDArray[np.float64], tuple]:
    """G = C B' W (3 x 2n, the point's ENU) and the images' A_i at the fitted point."""
    lin = observations.linearize(result.frame, np.zeros(3))
    if lin.sensor_partials is None:
        raise InputError("the sensors of these observations do not provide their parameter partials A_i")
    weights = np.linalg.inv(lin.image_covariance)
    bw = np.concatenate([lin.ground_partials[i].T @ weights[i] for i in range(len(weights))], axis=1)
    return result.covariance_enu @ bw, lin.sensor_partials


def mig_relative_accuracy(
    first: tuple[ObservationSet, GeopositionResult], second: tuple[ObservationSet, GeopositionResult]
) -> RelativeAccuracy:
    """The relative accuracy of two MIG points (module docstring) from their observations and results.

    Images are matched by ``image_id``; an image both points see must be the same sensor model
    in both (its C_p is the shared parameter error). Images of independent errors are assumed
    otherwise.

    Raises
    ------
    InputError
        The two results are on different bodies, a shared image id has another parameter
        covariance in the other set, or a sensor gives no parameter partials.
    """
    (obs1, res1), (obs2, res2) = first, second
    if not res1.frame.body.same_as(res2.frame.body):
        raise InputError("the two points are on different bodies")
    g1, a1 = _gain(obs1, res1)
    g2, a2 = _gain(obs2, res2)
    ids2 = {image_id: j for j, image_id in enumerate(obs2.image_ids)}
    cross = np.zeros((2 * len(obs1), 2 * len(obs2)))
    shared = []
    for i, image_id in enumerate(obs1.image_ids):
        j = ids2.get(image_id)
        if j is None or not image_id:
            continue
        c1, c2 = obs1.observations[i].sensor.parameter_covariance, obs2.observations[j].sensor.parameter_covariance
        if np.shape(c1) != np.shape(c2) or not np.allclose(c1, c2, rtol=1e-12, atol=0.0):
            raise InputError(f"image {image_id!r} has different parameter covariances in the two observation sets")
        cross[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] = a1[i] @ c1 @ a2[j].T
        shared.append(image_id)
    geocentric = res1.frame.body.geocentric
    r1 = res1.frame.jacobian_to_crs(np.zeros(3), geocentric)  # d(body-fixed)/d(ENU)
    r2 = res2.frame.jacobian_to_crs(np.zeros(3), geocentric)
    joint = np.zeros((6, 6))
    joint[:3, :3] = r1 @ res1.covariance_enu @ r1.T
    joint[3:, 3:] = r2 @ res2.covariance_enu @ r2.T
    joint[:3, 3:] = r1 @ g1 @ cross @ g2.T @ r2.T
    joint[3:, :3] = joint[:3, 3:].T
    normals = (r1[:, 2] / np.linalg.norm(r1[:, 2]), r2[:, 2] / np.linalg.norm(r2[:, 2]))
    return relative_accuracy((res1.point_ecef, res2.point_ecef), normals, (res1.point_geodetic[2], res2.point_geodetic[2]),
                             joint, tuple(shared))
