"""Closed-form 3x3 linear algebra over many points at once (numpy forms; compiled twins in :mod:`.kernels`).

The normal equations B' W B Delta = B' W f (eq 4) of every point are solved by one vectorised
Cholesky factorisation, and C^g = (B' W B)^-1 (eq 6) inverted the same way: LAPACK's per-matrix
calls cost ~10x more for matrices this small.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.batch import kernels
from gtsam_mig.plumbing import compiled


def _cholesky_3x3(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Lower Cholesky factors of symmetric 3x3 matrices (n, 3, 3) in closed form, and which are
    positive definite (the others get an identity factor)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        l11 = np.sqrt(a[:, 0, 0])
        l21 = a[:, 1, 0] / l11
        l31 = a[:, 2, 0] / l11
        l22 = np.sqrt(a[:, 1, 1] - l21**2)
        l32 = (a[:, 2, 1] - l31 * l21) / l22
        l33 = np.sqrt(a[:, 2, 2] - l31**2 - l32**2)
    lower = np.zeros_like(a)
    lower[:, 0, 0], lower[:, 1, 0], lower[:, 2, 0] = l11, l21, l31
    lower[:, 1, 1], lower[:, 2, 1], lower[:, 2, 2] = l22, l32, l33
    ok = np.all(np.isfinite(lower), axis=(1, 2)) & (l11 > 0) & (l22 > 0) & (l33 > 0)
    lower[~ok] = np.eye(3)
    return lower, ok


def solve_3x3(normal: NDArray[np.float64], rhs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Solve N Delta = rhs for n symmetric positive definite 3x3 systems by Cholesky (eq 4)."""
    if compiled.enabled():
        return kernels.solve_3x3(normal, rhs)
    lower, ok = _cholesky_3x3(normal)
    y = np.empty_like(rhs)
    y[:, 0] = rhs[:, 0] / lower[:, 0, 0]
    y[:, 1] = (rhs[:, 1] - lower[:, 1, 0] * y[:, 0]) / lower[:, 1, 1]
    y[:, 2] = (rhs[:, 2] - lower[:, 2, 0] * y[:, 0] - lower[:, 2, 1] * y[:, 1]) / lower[:, 2, 2]
    x = np.empty_like(rhs)
    x[:, 2] = y[:, 2] / lower[:, 2, 2]
    x[:, 1] = (y[:, 1] - lower[:, 2, 1] * x[:, 2]) / lower[:, 1, 1]
    x[:, 0] = (y[:, 0] - lower[:, 1, 0] * x[:, 1] - lower[:, 2, 0] * x[:, 2]) / lower[:, 0, 0]
    return x, ok


def point_covariances(inverse: NDArray[np.float64], gradient: NDArray[np.float64], normal: NDArray[np.float64],
                      to_solution: NDArray[np.float64], jacobian: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """From N^-1 in the start's ENU frame: C^g there (eq 6, symmetrised), the remaining step
    |Delta| = |C^g B'W f| and sqrt(Delta' N Delta), C^g = M' C M in the solution's ENU frame
    (M = `to_solution`) and J C^g J' in the result's CRS (J = `jacobian`, d(CRS)/d(ENU))."""
    covariance = 0.5 * (inverse + np.swapaxes(inverse, 1, 2))
    remaining = np.einsum("nij,nj->ni", covariance, gradient)
    step = np.linalg.norm(remaining, axis=1)
    in_sigmas = np.sqrt(np.maximum(0.0, np.einsum("ni,nij,nj->n", remaining, normal, remaining)))
    covariance_enu = np.swapaxes(to_solution, 1, 2) @ covariance @ to_solution
    covariance_enu = 0.5 * (covariance_enu + np.swapaxes(covariance_enu, 1, 2))
    return covariance, step, in_sigmas, covariance_enu, jacobian @ covariance_enu @ np.swapaxes(jacobian, 1, 2)


def _det_3x3(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Determinants of (n, 3, 3) matrices by cofactors (LAPACK's LU per matrix costs ~10x)."""
    return (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
            - a[:, 0, 1] * (a[:, 1, 0] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 0])
            + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))


def inverse_3x3(normal: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(B'WB)^-1 = L^-T L^-1 of n symmetric positive definite 3x3 matrices (eq 6)."""
    if compiled.enabled():
        return kernels.inverse_3x3(normal)
    lower, ok = _cholesky_3x3(normal)
    inv = np.zeros_like(lower)
    inv[:, 0, 0] = 1.0 / lower[:, 0, 0]
    inv[:, 1, 1] = 1.0 / lower[:, 1, 1]
    inv[:, 2, 2] = 1.0 / lower[:, 2, 2]
    inv[:, 1, 0] = -lower[:, 1, 0] * inv[:, 0, 0] * inv[:, 1, 1]
    inv[:, 2, 1] = -lower[:, 2, 1] * inv[:, 1, 1] * inv[:, 2, 2]
    inv[:, 2, 0] = -(lower[:, 2, 0] * inv[:, 0, 0] + lower[:, 2, 1] * inv[:, 1, 0]) * inv[:, 2, 2]
    return np.swapaxes(inv, 1, 2) @ inv, ok
