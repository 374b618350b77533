"""Closed-form 3x3 linear algebra over many points at once (numpy forms; compiled twins in :mod:`.kernels`).

The normal equations B' W B Delta = B' W f (eq 4) of every point are solved by one vectorised
Cholesky factorisation, and C^g = (B' W B)^-1 (eq 6) inverted the same way: LAPACK's per-matrix
calls cost ~10x more for matrices this small.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.batch import kernels
from gtsam_mig.plumbing import compiled, stacked


def _cholesky_3x3(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Lower Cholesky factors of symmetric 3x3 matrices (n, 3, 3) in closed form, and which are
    positive definite (the others get an identity factor); the factors laid out by entry (each
    entry's n numbers contiguous: written and read entry by entry)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        l11 = np.sqrt(a[:, 0, 0])
        l21 = a[:, 1, 0] / l11
        l31 = a[:, 2, 0] / l11
        l22 = np.sqrt(a[:, 1, 1] - l21**2)
        l32 = (a[:, 2, 1] - l31 * l21) / l22
        l33 = np.sqrt(a[:, 2, 2] - l31**2 - l32**2)
    lower = np.zeros((9, len(a))).T.reshape(-1, 3, 3)
    lower[:, 0, 0], lower[:, 1, 0], lower[:, 2, 0] = l11, l21, l31
    lower[:, 1, 1], lower[:, 2, 1], lower[:, 2, 2] = l22, l32, l33
    ok = (l11 > 0) & (l22 > 0) & (l33 > 0)  # and all finite, entry by entry (np.all over 9 entries costs ~3x)
    for entry in (l11, l21, l31, l22, l32, l33):
        ok &= np.isfinite(entry)
    if not ok.all():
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
    (M = `to_solution`) and J C^g J' in the result's CRS (J = `jacobian`, d(CRS)/d(ENU)).

    Entry by entry over the points' matrices by column, in the order of the compiled twin
    (kernels.point_covariances): numpy's matmul calls BLAS once per 3x3 matrix (~6x the time).
    The matrices returned are views of (9, n) columns (entry (i, j) of each contiguous).
    """
    n = len(inverse)
    inv, g, big_n, m, jac = (_by_column(a) for a in (inverse, gradient[:, :, None], normal, to_solution, jacobian))
    covariance = np.empty((9, n))
    for i in range(3):
        for j in range(3):
            np.multiply(0.5, inv[3 * i + j] + inv[3 * j + i], out=covariance[3 * i + j])
    remaining = _products_by_column(covariance, g, 3, 1)  # the remaining step C^g B'W f
    step = np.sqrt(remaining[0] ** 2 + remaining[1] ** 2 + remaining[2] ** 2)
    quadratic = np.zeros(n)
    for i in range(3):
        for j in range(3):
            quadratic += remaining[i] * big_n[3 * i + j] * remaining[j]
    in_sigmas = np.sqrt(np.maximum(0.0, quadratic))
    rotated = _products_by_column(covariance, m, 3, 3)  # C M, then M' (C M)
    enu = _products_by_column(m[_TRANSPOSED], rotated, 3, 3)
    for i in range(3):
        for j in range(i + 1, 3):
            enu[3 * i + j] = enu[3 * j + i] = 0.5 * (enu[3 * i + j] + enu[3 * j + i])
    mapped = _products_by_column(jac, enu, 3, 3)  # J E, then (J E) J'
    crs = _products_by_column(mapped, jac[_TRANSPOSED], 3, 3)
    return (*(c.T.reshape(n, 3, 3) for c in (covariance, )), step, in_sigmas,
            *(c.T.reshape(n, 3, 3) for c in (enu, crs)))


#: Entry (j, i) of a 3x3 matrix for each entry (i, j), row major: a transposed matrix by column.
_TRANSPOSED = np.array([0, 3, 6, 1, 4, 7, 2, 5, 8])


def _by_column(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Matrices (n, r, c) as r*c contiguous columns (n,), row major."""
    return np.ascontiguousarray(a.reshape(len(a), -1).T)


def _products_by_column(left: NDArray[np.float64], right: NDArray[np.float64], rows: int, columns: int,
                        out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """left @ right of (rows x 3) by (3 x columns) matrices given by column (:func:`_by_column`:
    entry (i, k) of left is ``left[3 i + k]``, entry (k, j) of right ``right[columns k + j]``; either
    may be a sequence of such columns; entries may be arrays of any shape, right's broadcast against
    left's), summed over the inner index in order; into `out` (rows * columns, ...) if given, which
    must not overlap them."""
    shape = left.shape[1:] if isinstance(left, np.ndarray) else np.shape(left[0])
    out = np.empty((rows * columns, *shape)) if out is None else out
    term = np.empty(shape)
    for i in range(rows):
        for j in range(columns):
            entry = np.multiply(left[3 * i], right[j], out=out[columns * i + j])
            entry += np.multiply(left[3 * i + 1], right[columns + j], out=term)
            entry += np.multiply(left[3 * i + 2], right[2 * columns + j], out=term)
    return out


def _det_3x3(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Determinants of (n, 3, 3) matrices by cofactors (LAPACK's LU per matrix costs ~10x)."""
    return (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
            - a[:, 0, 1] * (a[:, 1, 0] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 0])
            + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))


def condition_bounded(normal: NDArray[np.float64], largest: float) -> NDArray[np.bool_]:
    """Per symmetric 3x3 N (n, 3, 3): whether tr(N)^3 <= 4 det(N) `largest` (False for NaN), which
    settles lambda_max <= `largest` lambda_min without the eigenvalues (lambda_max <= tr,
    lambda_min >= 4 det / tr^2); the callers compute eigenvalues only where it does not."""
    if compiled.enabled():
        return kernels.condition_bounded(normal, largest)
    return np.trace(normal, axis1=1, axis2=2) ** 3 <= 4.0 * _det_3x3(normal) * largest


def inverse_3x3(normal: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(B'WB)^-1 = L^-T L^-1 of n symmetric positive definite 3x3 matrices (eq 6), entry by entry
    (inv' inv summed as kernels.inverse_3x3 sums it, its zeros left out: numpy's matmul calls BLAS
    per 3x3 matrix)."""
    if compiled.enabled():
        return kernels.inverse_3x3(normal)
    lower, ok = _cholesky_3x3(normal)
    inv = stacked.inverse_lower_3x3(lower)
    i00, i11, i22, i10, i21, i20 = inv[:, 0, 0], inv[:, 1, 1], inv[:, 2, 2], inv[:, 1, 0], inv[:, 2, 1], inv[:, 2, 0]
    out = np.empty((9, len(normal)))
    out[0] = i00 * i00 + i10 * i10 + i20 * i20
    out[1] = out[3] = i10 * i11 + i20 * i21
    out[2] = out[6] = i20 * i22
    out[4] = i11 * i11 + i21 * i21
    out[5] = out[7] = i21 * i22
    out[8] = i22 * i22
    return out.T.reshape(-1, 3, 3), ok
