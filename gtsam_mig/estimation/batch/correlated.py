"""Batch geopositioning of images that share their errors: every point with its full 2n x 2n weight.

With a joint sensor-parameter covariance across images (:class:`~gtsam_mig.geometry.correlation.
JointParameterCovariance`), a point's n image errors are correlated: the folded covariance of
its stacked measurements is

    Sigma = C_m + A C_p A'   (2n x 2n; block (a, b) = C_m,a delta_ab + A_a C_p,ij A_b'),

with C_p,ij the joint's block of the point's a-th and b-th images (Settergren & Merickel 2017,
eq 5 and 7 with the off-diagonal blocks kept). Each point is solved by Gauss-Newton on
r' Sigma^-1 r from the independent batch's solution (a few steps: the weights change, the
geometry does not), vectorised over the points of equal view count: one batched Cholesky of
Sigma per group and step. The covariance is (B' Sigma^-1 B)^-1 (eq 6), chi-square
r' Sigma^-1 r on 2n - 3 dof, and each row's data-snooping statistic takes its 2 x 2 block of the
correlated residual covariance Q_v = Sigma - B C B' (as :mod:`gtsam_mig.estimation.robust`
does for one point). Equal per point to MIG's correlated route (``geoposition(...,
correlation=...)``; ``tests/test_batch_correlated.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray
from scipy import special

from gtsam_mig.estimation import accuracy, snooping
from gtsam_mig.estimation.batch.inputs import BatchObservations
from gtsam_mig.estimation.batch.results import BatchResult
from gtsam_mig.geodesy.bodies import body_of
from gtsam_mig.geodesy.frames import LocalFrames
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.plumbing.errors import ShapeError

#: Gauss-Newton steps at most from the independent solution (the weights change, not the geometry).
MAX_STEPS = 20


def _linearize(observations: BatchObservations, rows: NDArray[np.intp], ecef: NDArray[np.float64], body):
    """Residuals x - g (m, 2), ENU partials B (m, 2, 3) and sensor partials A (list per row) of `rows`
    at the body-fixed points `ecef` (one per row)."""
    frames = LocalFrames(ecef, body)
    residual = np.empty((len(rows), 2))
    b = np.empty((len(rows), 2, 3))
    a: list[NDArray[np.float64] | None] = [None] * len(rows)
    for i in np.unique(observations.image_index[rows]):
        sensor = observations.sensors[int(i)]
        at = np.flatnonzero(observations.image_index[rows] == i)
        ground, jacobian = frames.point_and_jacobian(np.zeros((len(at), 3)), sensor.crs, at)
        projection = sensor.project(ground)
        residual[at] = observations.measurements[rows[at]] - projection.image
        b[at] = projection.ground_partials @ jacobian
        for k, m in enumerate(at):
            a[m] = projection.sensor_partials[k]
    return residual, b, a, frames


def refine_correlated(observations: BatchObservations, result: BatchResult, correlation: JointParameterCovariance,
                      step_tolerance: float = 1e-6) -> BatchResult:
    """`result` (the independent batch) re-solved with the images' joint covariance (module docstring).

    Raises
    ------
    ShapeError
        `correlation` does not have one block per sensor of `observations`.
    """
    if len(correlation) != len(observations.sensors):
        raise ShapeError(f"the joint parameter covariance has {len(correlation)} images, the batch {len(observations.sensors)}")
    points, rows_out = result.points.copy(), result.observations.copy()
    ok = np.flatnonzero(points["status"] == "ok")
    order = np.argsort(observations.point_index, kind="stable")
    bounds = np.searchsorted(observations.point_index[order], np.arange(len(points) + 1))
    views = np.diff(bounds)
    body = body_of(observations.sensors[0].crs)
    for n in np.unique(views[ok]):
        group = ok[views[ok] == n]
        rows = np.stack([order[bounds[j] : bounds[j + 1]] for j in group])  # (P, n)
        images = observations.image_index[rows]
        ecef = points["point_ecef"][group].copy()
        for step in range(MAX_STEPS):  # at the converged point the last linearisation is the one reported
            flat = rows.reshape(-1)
            residual, b, a, frames = _linearize(observations, flat, np.repeat(ecef, n, axis=0), body)
            sigma = np.zeros((len(group), 2 * n, 2 * n))
            for p_a in range(n):
                for p_b in range(n):
                    sigma[:, 2 * p_a : 2 * p_a + 2, 2 * p_b : 2 * p_b + 2] = [
                        a[q * n + p_a] @ correlation.block(int(images[q, p_a]), int(images[q, p_b])) @ a[q * n + p_b].T
                        for q in range(len(group))
                    ]
                sigma[:, 2 * p_a : 2 * p_a + 2, 2 * p_a : 2 * p_a + 2] += observations.measurement_covariances[rows[:, p_a]]
            lower = np.linalg.cholesky(sigma)
            bb = b.reshape(len(group), 2 * n, 3)
            wb = np.linalg.solve(lower, bb)
            wr = np.linalg.solve(lower, residual.reshape(len(group), 2 * n, 1))[:, :, 0]
            covariance = np.linalg.inv(np.swapaxes(wb, 1, 2) @ wb)
            dx = np.einsum("pij,pj->pi", covariance, np.einsum("pji,pj->pi", wb, wr))
            moving = np.linalg.norm(dx, axis=1) >= step_tolerance
            if not moving.any():
                break
            ecef = frames.to_ecef(np.repeat(dx, n, axis=0), np.arange(len(flat)))[::n]
        chi_square = np.sum(wr**2, axis=1)
        dof = 2 * n - 3
        # each row's 2x2 block of the correlated residual covariance Q_v = Sigma - B C B'
        q = sigma - bb @ covariance @ np.swapaxes(bb, 1, 2)
        c_rows = np.stack([sigma[:, 2 * k : 2 * k + 2, 2 * k : 2 * k + 2] for k in range(n)], axis=1).reshape(-1, 2, 2)
        q_rows = np.stack([q[:, 2 * k : 2 * k + 2, 2 * k : 2 * k + 2] for k in range(n)], axis=1).reshape(-1, 2, 2)
        statistics = snooping.block_statistics(residual, c_rows, c_rows - q_rows)
        single = LocalFrames(ecef, body)
        crs = result.crs
        point, jacobian = single.point_and_jacobian(np.zeros((len(group), 3)), crs)
        o = points[group]
        o["point"], o["point_ecef"] = point, ecef
        o["point_geodetic"] = single.origin_lonlath
        o["covariance_enu"] = covariance
        o["covariance"] = jacobian @ covariance @ np.swapaxes(jacobian, 1, 2)
        o["sigmas_enu"] = np.sqrt(np.diagonal(covariance, axis1=1, axis2=2))
        o["ce90"] = accuracy.ce90_many(covariance[:, :2, :2])
        o["ce90_circular"] = accuracy.CE90_CIRCULAR_FACTOR * np.sqrt(0.5 * np.trace(covariance[:, :2, :2], axis1=1, axis2=2))
        o["le90"] = accuracy.LE90_FACTOR * np.sqrt(covariance[:, 2, 2])
        o["chi_square"], o["dof"] = chi_square, dof
        o["reference_variance"] = chi_square / dof
        o["reference_variance_p_value"] = special.gammaincc(0.5 * dof, 0.5 * chi_square)
        o["converged"] = ~moving
        o["iterations"] = o["iterations"] + step + 1
        worst = np.argmax(statistics.statistic.reshape(len(group), n), axis=1)
        o["worst_observation"] = rows[np.arange(len(group)), worst]
        o["worst_statistic"] = statistics.statistic.reshape(len(group), n)[np.arange(len(group)), worst]
        o["worst_p_value"] = statistics.p_value.reshape(len(group), n)[np.arange(len(group)), worst]
        points[group] = o
        flat = rows.reshape(-1)
        rows_out["residual"][flat] = residual
        rows_out["standardized_residual"][flat] = residual / np.sqrt(np.maximum(np.diagonal(q_rows, axis1=1, axis2=2), 1e-300))
        rows_out["statistic"][flat] = statistics.statistic
        rows_out["statistic_dof"][flat] = statistics.dof
        rows_out["p_value"][flat] = statistics.p_value
        rows_out["redundancy"][flat] = statistics.redundancy
    return dataclasses.replace(result, points=points, observations=rows_out)
