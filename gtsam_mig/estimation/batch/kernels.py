"""Compiled (numba) kernels: the per-row and per-point loops of batch geopositioning.

Each function here is one compiled pass over the rows of a chunk (a loop, or a few short ones the
processor overlaps better) doing what ``_ChunkSolver`` does with numpy passes; :mod:`.chunk` and
:mod:`.closed_form` call these when :func:`gtsam_mig.plumbing.compiled.enabled` and their numpy
forms otherwise (tests/test_batch_compiled.py holds each loop equal to its numpy form to rounding,
and the two routes' results to 1e-8; tests/test_batch_compiled_finish.py finish()'s fused records,
:func:`solution_records`, to the forms they replace).

A row's linearisation is packed in 20 numbers (``chunk._PACKED``): g(X) - x (2), B in ENU
(2 x 3, row major), W^-1 = C_m + A C_p A' (2 x 2), and the whitened residual L^-1 (g(X) - x)
(2) and partials L^-1 B (2 x 3) with L L' = W^-1 (Settergren & Merickel 2017, eq 3-5).
"""

from __future__ import annotations

import math

import numpy as np

from gtsam_mig.estimation.snooping import REDUNDANCY_FLOOR, block_2x2
from gtsam_mig.geodesy.frames import (
    ecef_to_geodetic_point,
    enu_rotation_point,
    geodetic_jacobian_point,
    geodetic_to_ecef_point,
)
from gtsam_mig.plumbing.compiled import jit


def store_rows(linearisation, rows, image, measurements, ground_partials, jacobian, which,
               sensor_partials, parameter_covariance, measurement_covariances):
    """Linearise rows of one sensor into `linearisation[rows]`; returns which rows have a
    positive definite W^-1 (the others get zero whitened terms and are failed by the caller).

    Row i: residual g(X) - x = image[i] - measurements[rows[i]]; B = ground_partials[i] @
    jacobian[which[i]] (d(image)/d(sensor frame) times d(sensor frame)/d(ENU));
    W^-1 = C_m + A C_p A' (eq 3) with A = sensor_partials[i]; L the lower Cholesky factor of W^-1.
    :func:`linearise_rows` with the sensor alone in a group, its arrays contiguous as in the
    batch's usual call: both share one compiled form (each form costs seconds to compile).
    """
    definite = np.empty(len(rows), dtype=np.bool_)
    sensor = (np.ascontiguousarray(rows, dtype=np.intp), np.ascontiguousarray(which, dtype=np.intp),
              *(np.ascontiguousarray(a, dtype=float) for a in (image, ground_partials, sensor_partials,
                                                               parameter_covariance, jacobian)), definite)
    *arrays, definite_rows = zip(sensor, *[ABSENT_SENSOR] * (GROUP - 1))
    linearise_rows(linearisation, *arrays, measurements, measurement_covariances, definite_rows,
                   np.empty((0, 3, 3)), np.empty((0, 3)), np.empty(0), np.empty(0, dtype=np.intp), False)
    return definite


@jit
def normal_equations(linearisation, rows, starts):
    """Per point (rows ``rows[starts[k]:starts[k + 1]]``): N = sum B'WB (eq 4), B'W f with
    f = x - g(X), and sum r'Wr, from the whitened columns."""
    return moved_normal_equations(linearisation, rows, starts, np.zeros((0, 3)))


@jit(inline=True)
def moved_normal_equations(linearisation, rows, starts, shift):
    """:func:`normal_equations` after moving the rows of each point by its `shift` (a row per
    point; none, (0, 3), to leave them) to first order, in the same pass over the rows:
    r <- r + B shift and L^-1 r <- L^-1 r + L^-1 B shift (the compiled form of chunk's _move)."""
    n = len(starts) - 1
    normal = np.empty((n, 3, 3))
    gradient = np.empty((n, 3))
    chi_square = np.empty(n)
    moving = len(shift) > 0
    w = linearisation  # entry by entry: a view per row costs ~10% of the loop
    for p in range(n):  # scalar sums, in registers; the same order of additions as entry by entry
        n00 = n01 = n02 = n11 = n12 = n22 = g0 = g1 = g2 = c = 0.0
        for q in range(starts[p], starts[p + 1]):
            row = rows[q]
            f0, f1, f2, s0, s1, s2 = w[row, 14], w[row, 15], w[row, 16], w[row, 17], w[row, 18], w[row, 19]
            r0, r1 = w[row, 12], w[row, 13]
            if moving:
                d0, d1, d2 = shift[p, 0], shift[p, 1], shift[p, 2]
                w[row, 0] += w[row, 2] * d0 + w[row, 3] * d1 + w[row, 4] * d2
                w[row, 1] += w[row, 5] * d0 + w[row, 6] * d1 + w[row, 7] * d2
                r0 += f0 * d0 + f1 * d1 + f2 * d2
                r1 += s0 * d0 + s1 * d1 + s2 * d2
                w[row, 12], w[row, 13] = r0, r1
            g0 -= f0 * r0 + s0 * r1
            g1 -= f1 * r0 + s1 * r1
            g2 -= f2 * r0 + s2 * r1
            n00 += f0 * f0 + s0 * s0
            n01 += f0 * f1 + s0 * s1
            n02 += f0 * f2 + s0 * s2
            n11 += f1 * f1 + s1 * s1
            n12 += f1 * f2 + s1 * s2
            n22 += f2 * f2 + s2 * s2
            c += r0 * r0 + r1 * r1
        normal[p, 0, 0], normal[p, 0, 1], normal[p, 0, 2] = n00, n01, n02
        normal[p, 1, 0], normal[p, 1, 1], normal[p, 1, 2] = n01, n11, n12
        normal[p, 2, 0], normal[p, 2, 1], normal[p, 2, 2] = n02, n12, n22
        gradient[p, 0], gradient[p, 1], gradient[p, 2] = g0, g1, g2
        chi_square[p] = c
    return normal, gradient, chi_square


@jit
def point_covariances(inverse, gradient, normal, to_solution, jacobian):
    """:func:`gtsam_mig.estimation.batch.closed_form.point_covariances` in one loop over the points."""
    n = len(inverse)
    covariance = np.empty((n, 3, 3))
    step = np.empty(n)
    in_sigmas = np.empty(n)
    covariance_enu = np.empty((n, 3, 3))
    covariance_crs = np.empty((n, 3, 3))
    remaining = np.empty(3)
    rotated = np.empty((3, 3))
    mapped = np.empty((3, 3))
    for k in range(n):
        step[k], in_sigmas[k] = _point_covariance(inverse[k], gradient[k], normal[k], to_solution[k], jacobian[k],
                                                  covariance[k], remaining, rotated, covariance_enu[k], mapped,
                                                  covariance_crs[k])
    return covariance, step, in_sigmas, covariance_enu, covariance_crs


@jit(inline=True, ieee_division=True)
def _row_diagnostics(linearisation, row, c00, c01, c02, c10, c11, c12, c20, c21, c22):
    """What finish() reports of one row from its linearisation and its point's C^g (by entries):
    whether its C_i = W_i^-1 is positive definite; the residual v = x - g(X), standardised by
    sqrt(diag(C_i - B_i C^g B_i')) (floored at 1e-15 diag(C_i); B_i C^g B_i' the explained
    covariance, eq 6); and the block's data-snooping statistic with Q_v = C_i - B_i C^g B_i'
    (:func:`gtsam_mig.estimation.snooping.block_statistics` of an in-fit 2x2 block, fused: T, its
    degrees of freedom, p-value and redundancy tr(Q~); 0 when C_i is not positive definite)."""
    w2, w3, w4 = linearisation[row, 2], linearisation[row, 3], linearisation[row, 4]
    w5, w6, w7 = linearisation[row, 5], linearisation[row, 6], linearisation[row, 7]
    w8, w9 = linearisation[row, 8], linearisation[row, 9]
    w10, w11 = linearisation[row, 10], linearisation[row, 11]
    # B_i C^g (2 x 3) once, then B_i C^g B_i', in scalars
    u0 = w2 * c00 + w3 * c10 + w4 * c20
    u1 = w2 * c01 + w3 * c11 + w4 * c21
    u2 = w2 * c02 + w3 * c12 + w4 * c22
    v0 = w5 * c00 + w6 * c10 + w7 * c20
    v1 = w5 * c01 + w6 * c11 + w7 * c21
    v2 = w5 * c02 + w6 * c12 + w7 * c22
    e00 = u0 * w2 + u1 * w3 + u2 * w4
    e01 = u0 * w5 + u1 * w6 + u2 * w7
    e10 = v0 * w2 + v1 * w3 + v2 * w4
    e11 = v0 * w5 + v1 * w6 + v2 * w7
    x0, x1 = -linearisation[row, 0], -linearisation[row, 1]
    standardized0 = x0 / np.sqrt(max(w8 - e00, 1e-15 * w8))  # C_i's diagonal: columns 8, 11
    standardized1 = x1 / np.sqrt(max(w11 - e11, 1e-15 * w11))
    ok, low, high, t, trace = block_2x2(w8, w9, w10, w11, w8 - e00, w9 - e01, w10 - e10, w11 - e11, x0, x1)
    k = (low > REDUNDANCY_FLOOR) + (high > REDUNDANCY_FLOOR)
    # snooping.chi_square_sf's closed forms for 2 and 1 degrees of freedom
    p_value = np.exp(-0.5 * t) if k == 2 else (math.erfc(np.sqrt(0.5 * t)) if k == 1 else 1.0)
    return ok, x0, x1, standardized0, standardized1, t, k, p_value, max(trace, 0.0)


@jit(inline=True)
def _point_covariance(inverse, gradient, normal, m, jk, c, remaining, rotated, e, mapped, crs):
    """:func:`point_covariances` of one point (its N^-1, B'W f, N, M and J) into its C^g `c`, C^g
    in the solution's ENU frame `e` and in the result's CRS `crs` (3 x 3 each; `remaining`,
    `rotated` and `mapped` scratch); returns the remaining step |Delta| and sqrt(Delta' N Delta)."""
    for i in range(3):
        for j in range(3):
            c[i, j] = 0.5 * (inverse[i, j] + inverse[j, i])
    for i in range(3):  # the remaining step C^g B'W f
        remaining[i] = c[i, 0] * gradient[0] + c[i, 1] * gradient[1] + c[i, 2] * gradient[2]
    step = np.sqrt(remaining[0] ** 2 + remaining[1] ** 2 + remaining[2] ** 2)
    quadratic = 0.0
    for i in range(3):
        for j in range(3):
            quadratic += remaining[i] * normal[i, j] * remaining[j]
    in_sigmas = np.sqrt(max(0.0, quadratic))
    for i in range(3):  # C M, then M' (C M)
        for j in range(3):
            rotated[i, j] = c[i, 0] * m[0, j] + c[i, 1] * m[1, j] + c[i, 2] * m[2, j]
    for i in range(3):
        for j in range(3):
            e[i, j] = m[0, i] * rotated[0, j] + m[1, i] * rotated[1, j] + m[2, i] * rotated[2, j]
    for i in range(3):
        for j in range(i + 1, 3):
            e[i, j] = e[j, i] = 0.5 * (e[i, j] + e[j, i])
    for i in range(3):  # J E, then (J E) J'
        for j in range(3):
            mapped[i, j] = jk[i, 0] * e[0, j] + jk[i, 1] * e[1, j] + jk[i, 2] * e[2, j]
    for i in range(3):
        for j in range(3):
            crs[i, j] = mapped[i, 0] * jk[j, 0] + mapped[i, 1] * jk[j, 1] + mapped[i, 2] * jk[j, 2]
    return step, in_sigmas


#: The point fields (POINT_DTYPE's names, in this order) :func:`solution_records` writes.
RECORD_POINT_FIELDS = ("point", "point_geodetic", "point_ecef", "covariance", "covariance_enu", "sigmas_enu", "ce90",
                       "ce90_circular", "le90", "chi_square", "dof", "reference_variance", "converged",
                       "remaining_correction", "worst_observation", "worst_statistic", "worst_p_value", "identifiable")


#: The row fields (OBSERVATION_DTYPE's names, in this order) :func:`solution_records` writes.
RECORD_ROW_FIELDS = ("residual", "standardized_residual", "statistic", "statistic_dof", "p_value", "redundancy")


@jit(inline=True, ieee_division=True)
def _ce90_argument(a, b01, b10, c):
    """:func:`gtsam_mig.estimation.accuracy.ce90_many`'s eigenvalues of one horizontal covariance
    [[a, b01], [b10, c]], in its operations (numpy's maximum and clip, NaN kept): the argument 2 s - 1
    of its Chebyshev series (s = sqrt(l1 / l2)) and the scale sqrt(l2)."""
    b = 0.5 * (b01 + b10)
    half_gap = np.hypot(0.5 * (a - c), b)
    low = 0.5 * (a + c) - half_gap
    l1 = low if (low >= 0.0 or np.isnan(low)) else 0.0
    l2 = 0.5 * (a + c) + half_gap
    ratio = l1 / l2
    if not np.isnan(ratio):
        ratio = min(max(ratio, 0.0), 1.0)
    return 2.0 * np.sqrt(ratio) - 1.0, np.sqrt(l2)


@jit(inline=True)
def _chebyshev_series(x, coefficients, out):
    """numpy's chebval of `coefficients` (3 or more) at every `x` into `out`, in its Clenshaw
    recursion's operations: for blocks of values at a time (the recursion is a chain of 2 per
    coefficient; over a block the processor runs the values' chains side by side)."""
    last = len(coefficients) - 1
    width = 64
    c0 = np.empty(width)
    c1 = np.empty(width)
    for first in range(0, len(x), width):
        m = min(width, len(x) - first)
        for j in range(m):
            c0[j], c1[j] = coefficients[last - 1], coefficients[last]
        for i in range(3, last + 2):
            c = coefficients[last + 1 - i]
            for j in range(m):
                previous = c0[j]
                c0[j] = c - c1[j]
                c1[j] = previous + c1[j] * (2.0 * x[first + j])
        for j in range(m):
            out[first + j] = c0[j] + c1[j] * x[first + j]


@jit(ieee_division=True)
def solution_records(linearisation, rows, starts, points, inverse, gradient, normal, chi_square, to_solution, jacobian,
                     point, geodetic, ecef, step_tolerance, sigma_tolerance, ce90_coefficients, circular_factor,
                     linear_factor, point_fields, row_fields):
    """What finish() reports of points ``points[k]`` (rows ``rows[starts[k]:starts[k + 1]]``) at
    their solutions, in one pass over the points and their rows, written straight into the
    records: `point_fields` the views ``out[name]`` of :data:`RECORD_POINT_FIELDS`, `row_fields`
    the views ``rows_out[name]`` of :data:`RECORD_ROW_FIELDS` (record ``points[k]``, ``rows[q]``).
    Per point: the solution `point`, `geodetic`, `ecef`; :func:`point_covariances`' C^g in the
    CRS and in ENU; the ENU sigmas; CE90 (accuracy.ce90_many's numbers, with its Chebyshev
    `ce90_coefficients`), CE90_circular = `circular_factor` sqrt(tr C_h / 2), LE90 =
    `linear_factor` sigma_up; chi^2, dof = 2 n - 3, the reference variance chi^2 / dof; converged
    (remaining step <= `step_tolerance` m or <= `sigma_tolerance` sigmas) and the remaining step;
    its row with the largest T (the first of equals; its chunk index), that T and its p-value;
    identifiable (dof > 2). Per row, :func:`_row_diagnostics`: the residual, standardized
    residual, T, its dof, p-value and redundancy. Returns whether every C_i is positive definite
    (if not, the records are partly written and the caller writes them in its general form)."""
    (o_point, o_geodetic, o_ecef, o_covariance, o_enu, o_sigmas, o_ce90, o_circular, o_linear, o_chi_square, o_dof,
     o_variance, o_converged, o_remaining, o_worst, o_worst_statistic, o_worst_p_value, o_identifiable) = point_fields
    r_residual, r_standardized, r_statistic, r_dof, r_p_value, r_redundancy = row_fields
    n = len(points)
    argument, scale = np.empty(n), np.empty(n)  # of each point's CE90 series, summed for all at the end
    c = np.empty((3, 3))
    remaining = np.empty(3)
    rotated = np.empty((3, 3))
    mapped = np.empty((3, 3))
    for p in range(n):
        k = points[p]
        for i in range(3):
            o_point[k, i], o_geodetic[k, i], o_ecef[k, i] = point[p, i], geodetic[p, i], ecef[p, i]
        e = o_enu[k]
        step, in_sigmas = _point_covariance(inverse[p], gradient[p], normal[p], to_solution[p], jacobian[p], c,
                                            remaining, rotated, e, mapped, o_covariance[k])
        for i in range(3):
            o_sigmas[k, i] = np.sqrt(e[i, i])
        argument[p], scale[p] = _ce90_argument(e[0, 0], e[0, 1], e[1, 0], e[1, 1])
        o_circular[k] = circular_factor * np.sqrt(0.5 * (e[0, 0] + e[1, 1]))
        o_linear[k] = linear_factor * np.sqrt(e[2, 2])
        dof = 2 * (starts[p + 1] - starts[p]) - 3
        o_chi_square[k], o_dof[k], o_variance[k] = chi_square[p], dof, chi_square[p] / dof
        o_converged[k] = (step <= step_tolerance) or (in_sigmas <= sigma_tolerance)
        o_remaining[k], o_identifiable[k] = step, dof > 2
        c00, c01, c02, c10, c11, c12, c20, c21, c22 = (c[0, 0], c[0, 1], c[0, 2], c[1, 0], c[1, 1], c[1, 2], c[2, 0],
                                                       c[2, 1], c[2, 2])
        largest, worst, worst_p_value = 0.0, starts[p], 0.0
        for q in range(starts[p], starts[p + 1]):
            row = rows[q]
            ok, x0, x1, s0, s1, t, t_dof, t_p_value, redundancy = _row_diagnostics(
                linearisation, row, c00, c01, c02, c10, c11, c12, c20, c21, c22)
            if not ok:
                return False
            r_residual[row, 0], r_residual[row, 1], r_standardized[row, 0], r_standardized[row, 1] = x0, x1, s0, s1
            r_statistic[row], r_dof[row], r_p_value[row], r_redundancy[row] = t, t_dof, t_p_value, redundancy
            if q == starts[p] or t > largest:  # the first of the largest (a NaN first stays)
                largest, worst, worst_p_value = t, q, t_p_value
        o_worst[k], o_worst_statistic[k], o_worst_p_value[k] = rows[worst], largest, worst_p_value
    series = np.empty(n)
    _chebyshev_series(argument, ce90_coefficients, series)
    for p in range(n):
        o_ce90[points[p]] = scale[p] * series[p]
    return True


@jit
def _cholesky_3x3(a, lower):
    """Lower Cholesky factor of the symmetric 3x3 `a` into `lower`; False (and an identity
    factor) unless positive definite, as :func:`gtsam_mig.estimation.batch.closed_form._cholesky_3x3`."""
    l11 = np.sqrt(a[0, 0]) if a[0, 0] > 0 else np.nan
    l21 = a[1, 0] / l11
    l31 = a[2, 0] / l11
    d2 = a[1, 1] - l21 * l21
    l22 = np.sqrt(d2) if d2 > 0 else np.nan
    l32 = (a[2, 1] - l31 * l21) / l22
    d3 = a[2, 2] - l31 * l31 - l32 * l32
    l33 = np.sqrt(d3) if d3 > 0 else np.nan
    lower[:] = 0.0
    ok = l11 > 0 and l22 > 0 and l33 > 0 and np.isfinite(l21) and np.isfinite(l31) and np.isfinite(l32)
    if not ok:
        lower[0, 0] = lower[1, 1] = lower[2, 2] = 1.0
        return False
    lower[0, 0], lower[1, 0], lower[2, 0] = l11, l21, l31
    lower[1, 1], lower[2, 1], lower[2, 2] = l22, l32, l33
    return True


@jit(inline=True)
def _cholesky_solve(lower, b0, b1, b2):
    """x with L L' x = b for the lower factor `lower` (:func:`_cholesky_3x3`): forward, then back substitution."""
    y0 = b0 / lower[0, 0]
    y1 = (b1 - lower[1, 0] * y0) / lower[1, 1]
    y2 = (b2 - lower[2, 0] * y0 - lower[2, 1] * y1) / lower[2, 2]
    x2 = y2 / lower[2, 2]
    x1 = (y1 - lower[2, 1] * x2) / lower[1, 1]
    x0 = (y0 - lower[1, 0] * x1 - lower[2, 0] * x2) / lower[0, 0]
    return x0, x1, x2


@jit
def solve_3x3(normal, rhs):
    """:func:`gtsam_mig.estimation.batch.closed_form.solve_3x3` (eq 4) in one loop."""
    n = len(normal)
    x = np.empty((n, 3))
    ok = np.empty(n, dtype=np.bool_)
    lower = np.empty((3, 3))
    for k in range(n):
        ok[k] = _cholesky_3x3(normal[k], lower)
        x[k, 0], x[k, 1], x[k, 2] = _cholesky_solve(lower, rhs[k, 0], rhs[k, 1], rhs[k, 2])
    return x, ok


@jit
def inverse_3x3(normal):
    """:func:`gtsam_mig.estimation.batch.closed_form.inverse_3x3` (eq 6) in one loop: L^-T L^-1."""
    n = len(normal)
    out = np.empty((n, 3, 3))
    ok = np.empty(n, dtype=np.bool_)
    lower = np.empty((3, 3))
    inv = np.zeros((3, 3))
    for k in range(n):
        ok[k] = _cholesky_3x3(normal[k], lower)
        inv[0, 0] = 1.0 / lower[0, 0]
        inv[1, 1] = 1.0 / lower[1, 1]
        inv[2, 2] = 1.0 / lower[2, 2]
        inv[1, 0] = -lower[1, 0] * inv[0, 0] * inv[1, 1]
        inv[2, 1] = -lower[2, 1] * inv[1, 1] * inv[2, 2]
        inv[2, 0] = -(lower[2, 0] * inv[0, 0] + lower[2, 1] * inv[1, 0]) * inv[2, 2]
        for i in range(3):
            for j in range(3):
                out[k, i, j] = inv[0, i] * inv[0, j] + inv[1, i] * inv[1, j] + inv[2, i] * inv[2, j]
    return out, ok


@jit
def condition_bounded(normal, largest):
    """Per symmetric 3x3 N: whether tr(N)^3 <= 4 det(N) `largest` (False for NaN), which settles
    lambda_max <= `largest` lambda_min without the eigenvalues (lambda_max <= tr, lambda_min >=
    4 det / tr^2; chunk's finish() and _parallel), in one loop: numpy's trace, cofactor determinant
    (closed_form._det_3x3, in its order) and power cost ~10x this. The test only decides where the
    eigenvalues are computed: a matrix it settles has a condition number <= tr^3 / (4 det) <=
    `largest` (to rounding), so the eigenvalues would not have failed it."""
    n = len(normal)
    settled = np.empty(n, dtype=np.bool_)
    for k in range(n):
        settled[k] = _condition_settled(normal[k], largest)
    return settled


@jit(inline=True)
def _condition_settled(a, largest):
    """:func:`condition_bounded` of one 3x3 matrix `a`."""
    trace = a[0, 0] + a[1, 1] + a[2, 2]
    det = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
           - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
           + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))
    return trace * trace * trace <= 4.0 * det * largest


@jit
def screen_inputs(measurements, covariances):
    """:func:`gtsam_mig.estimation.batch.chunk._screen_inputs` in one loop, as bit flags per row: 1 a non-finite
    measurement, 2 a non-finite covariance, 4 a finite covariance that may not be one."""
    flags = np.zeros(len(measurements), dtype=np.uint8)
    tiny = np.finfo(np.float64).tiny
    for i in range(len(measurements)):
        if not (np.isfinite(measurements[i, 0]) and np.isfinite(measurements[i, 1])):
            flags[i] |= 1
        c11, c12, c21, c22 = covariances[i, 0, 0], covariances[i, 0, 1], covariances[i, 1, 0], covariances[i, 1, 1]
        if not (np.isfinite(c11) and np.isfinite(c12) and np.isfinite(c21) and np.isfinite(c22)):
            flags[i] |= 2
            continue
        scale = max(max(abs(c11), abs(c22)), max(abs(c12), abs(c21)), tiny)
        if (abs(c12 - c21) > 1e-12 * scale or c11 < 0 or c22 < 0
                or (c12 != 0 and c12 * c21 >= (1 - 1e-9) * c11 * c22)):
            flags[i] |= 4
    return flags


@jit(inline=True)
def tangent_in_ecef(point, rate, semi_major, e2):
    """The geodetic point (lon, lat in degrees, h) and direction `rate` (degrees, degrees, m) on the
    ellipsoid (a, e^2) as body-fixed X, Y, Z and the unit direction dX/d(lon, lat, h) rate: the
    closed forms of ``chunk._ray_intersections``, inlined in :func:`ray_lines` (scalars: numba keeps
    them in registers)."""
    h = point[2]
    x, y, z, sl, cl, sp, cp = geodetic_to_ecef_point(point[0], point[1], h, semi_major, e2)
    w2 = 1.0 - e2 * sp * sp
    prime = semi_major / np.sqrt(w2)
    along_parallel = (prime + h) * cp * np.radians(rate[0])
    along_meridian = (semi_major * (1.0 - e2) / (w2 * np.sqrt(w2)) + h) * np.radians(rate[1])
    d0 = -along_parallel * sl - along_meridian * sp * cl + rate[2] * cp * cl
    d1 = along_parallel * cl - along_meridian * sp * sl + rate[2] * cp * sl
    d2 = along_meridian * cp + rate[2] * sp
    norm = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return x, y, z, d0 / norm, d1 / norm, d2 / norm


@jit(ieee_division=True)
def gauss_newton_steps(normal, gradient, chi_square, linearisation, rows, starts, step_tolerance, sigma_tolerance):
    """Per point (rows ``rows[starts[k]:starts[k + 1]]``): the Gauss-Newton step Delta = N^-1 B'W f
    (eq 4; :func:`solve_3x3`) and its kind: 0 a step to try, 1 negligible (length <= `step_tolerance`
    m, or the linearised error drop Delta' N Delta, from the cost before and after, <=
    `sigma_tolerance` squared), 2 N singular, 3 not finite. The steps first, then the costs
    after them from the rows (two short loops the processor overlaps better than one)."""
    n = len(starts) - 1
    delta = np.empty((n, 3))
    kind = np.empty(n, dtype=np.int8)
    length = np.empty(n)
    lower = np.empty((3, 3))
    for k in range(n):
        if not _cholesky_3x3(normal[k], lower):
            delta[k, 0] = delta[k, 1] = delta[k, 2] = 0.0
            kind[k] = 2
            continue
        d0, d1, d2 = _cholesky_solve(lower, gradient[k, 0], gradient[k, 1], gradient[k, 2])
        delta[k, 0], delta[k, 1], delta[k, 2] = d0, d1, d2
        length[k] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        kind[k] = 0 if np.isfinite(length[k]) else 3
    w = linearisation  # entry by entry: a view per row costs ~10% of the loop
    for k in range(n):
        if kind[k] != 0:
            continue
        d0, d1, d2 = delta[k, 0], delta[k, 1], delta[k, 2]
        total = 0.0
        for q in range(starts[k], starts[k + 1]):
            row = rows[q]
            e0 = w[row, 14] * d0 + w[row, 15] * d1 + w[row, 16] * d2 + w[row, 12]
            e1 = w[row, 17] * d0 + w[row, 18] * d1 + w[row, 19] * d2 + w[row, 13]
            total += e0 * e0 + e1 * e1
        drop = 0.5 * chi_square[k] - 0.5 * total
        in_sigmas = np.sqrt(max(0.0, 2.0 * drop))
        kind[k] = 1 if (length[k] <= step_tolerance or in_sigmas <= sigma_tolerance) else 0
    return delta, kind


@jit(ieee_division=True)  # tangent_in_ecef divides as in ray_intersections, which it replaces
def ray_lines(lines, local, point, partials, rate, half_separation, semi_major, e2):
    """The rays of the start's rows ``local[i]`` as their tangent lines in ECEF, ``lines[local[i]]``
    (point X, Y, Z and unit direction; :func:`tangent_in_ecef`): through geodetic `point[i]` along
    geodetic ``rate[i]`` (``chunk._ray_ends``' of a sensor in another frame) or, `rate` empty (a
    sensor in its body's geodetic coordinates), along the null vector of the ground partials
    ``partials[i]`` (sec 2.2) per `half_separation` m of height (``chunk._ray_ends``' in scalars).
    Returns the first row whose ray is horizontal (the caller refuses it), -1 if none."""
    given = len(rate) > 0
    for i in range(len(local)):
        if given:
            r0, r1, r2 = rate[i, 0], rate[i, 1], rate[i, 2]
        else:
            b = partials[i]
            d0 = b[0, 1] * b[1, 2] - b[0, 2] * b[1, 1]
            d1 = b[0, 2] * b[1, 0] - b[0, 0] * b[1, 2]
            d2 = b[0, 0] * b[1, 1] - b[0, 1] * b[1, 0]
            if not (abs(d2) > 1e-9 * max(abs(d0), abs(d1))):
                return i
            scale = half_separation / d2
            r0, r1, r2 = d0 * scale, d1 * scale, d2 * scale
        row = local[i]
        lines[row, 0], lines[row, 1], lines[row, 2], lines[row, 3], lines[row, 4], lines[row, 5] = tangent_in_ecef(
            (point[i, 0], point[i, 1], point[i, 2]), (r0, r1, r2), semi_major, e2)
    return -1


@jit(ieee_division=True)
def ray_starts(lines, rows, starts, largest, semi_major, e2):
    """Per bundle k of rays (rows ``rows[starts[k]:starts[k+1]]`` of `lines`, :func:`ray_lines`): the
    point (ECEF) least-squares closest to their tangent lines, the solution of
    sum_i (I - d_i d_i') (X - P_i) = 0 about the first ray's point, and the normal matrix
    sum_i (I - d_i d_i') (``chunk._ray_intersections``' sums and solve, in their order); whether
    :func:`condition_bounded` settles its condition below `largest`; and, fused, what the start
    makes of the point in the body's geodetic coordinates, each with the numbers of the
    conversions it replaces: the start p (``frames.from_geocentric``), its frame
    (``LocalFrames.at(p)``: the origin's geodetic coordinates, ECEF point and rotation) and the
    first evaluation's point at ENU zero of that frame with d(lon, lat, h)/d(ENU)
    (``LocalFrames.point_and_jacobian``). `converted[k]` and `evaluated[k]` are False where those
    conversions would have left the closed forms (within 1e-6 rad of a pole, or not finite: the
    caller then takes their route).

    Returns (X, N, settled, converted, p, origin geodetic, origin ECEF, rotation, evaluated,
    point, Jacobian).
    """
    n = len(starts) - 1
    points = np.empty((n, 3))
    normal = np.empty((n, 3, 3))
    settled = np.empty(n, dtype=np.bool_)
    converted = np.empty(n, dtype=np.bool_)
    start = np.empty((n, 3))
    origin_lonlath = np.empty((n, 3))
    origin_ecef = np.empty((n, 3))
    rotation = np.empty((n, 3, 3))
    evaluated = np.empty(n, dtype=np.bool_)
    ground = np.empty((n, 3))
    jacobian = np.empty((n, 3, 3))
    lower_factor = np.empty((3, 3))
    for k in range(n):
        a00 = a01 = a02 = a11 = a12 = a22 = r0 = r1 = r2 = 0.0
        first = starts[k]  # coordinates about the first ray's point (none: the origin)
        o0 = o1 = o2 = 0.0
        if first < starts[k + 1]:
            o0, o1, o2 = lines[rows[first], 0], lines[rows[first], 1], lines[rows[first], 2]
        for i in range(first, starts[k + 1]):
            row = rows[i]
            d0, d1, d2 = lines[row, 3], lines[row, 4], lines[row, 5]
            p0, p1, p2 = lines[row, 0] - o0, lines[row, 1] - o1, lines[row, 2] - o2
            along = d0 * p0 + d1 * p1 + d2 * p2
            r0 += p0 - d0 * along
            r1 += p1 - d1 * along
            r2 += p2 - d2 * along
            a00 += 1.0 - d0 * d0
            a01 -= d0 * d1
            a02 -= d0 * d2
            a11 += 1.0 - d1 * d1
            a12 -= d1 * d2
            a22 += 1.0 - d2 * d2
        a = normal[k]
        a[0, 0], a[0, 1], a[0, 2] = a00, a01, a02
        a[1, 0], a[1, 1], a[1, 2] = a01, a11, a12
        a[2, 0], a[2, 1], a[2, 2] = a02, a12, a22
        _cholesky_3x3(a, lower_factor)
        x0, x1, x2 = _cholesky_solve(lower_factor, r0, r1, r2)
        big_x, big_y, big_z = o0 + x0, o1 + x1, o2 + x2
        points[k, 0], points[k, 1], points[k, 2] = big_x, big_y, big_z
        settled[k] = _condition_settled(a, largest)
    # the conversions in short loops (one loop of them all costs ~1.4x: too few registers); the routes
    # replaced convert about the identity frame, whose rotation and zero origin leave finite
    # coordinates as they are (where not finite, or a zero's sign would matter -- at a pole -- the
    # point is not converted either way)
    for k in range(n):  # the start p: from_geocentric's _enu_to_geodetic
        ok, lon, lat, h, _, _ = ecef_to_geodetic_point(points[k, 0], points[k, 1], points[k, 2], semi_major, e2)
        converted[k] = ok
        start[k, 0], start[k, 1], start[k, 2] = np.degrees(lon), np.degrees(lat), h
    for k in range(n):  # its frame: LocalFrames.at's _geodetic_to_enu, then _frames_at
        x, y, z, _, _, _, _ = geodetic_to_ecef_point(start[k, 0], start[k, 1], start[k, 2], semi_major, e2)
        finite = np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
        ok, lon, lat, h, _, _ = ecef_to_geodetic_point(x, y, z, semi_major, e2)
        converted[k] = converted[k] and finite and ok
        origin_lonlath[k, 0], origin_lonlath[k, 1], origin_lonlath[k, 2] = np.degrees(lon), np.degrees(lat), h
    for k in range(n):
        origin_ecef[k, 0], origin_ecef[k, 1], origin_ecef[k, 2], sl, cl, sp, cp = geodetic_to_ecef_point(
            origin_lonlath[k, 0], origin_lonlath[k, 1], origin_lonlath[k, 2], semi_major, e2)
        enu_rotation_point(sl, cl, sp, cp, rotation[k])
    at = np.empty((n, 3))  # the first evaluation's lon (radians), sin lat, cos lat
    for k in range(n):  # the first evaluation, at ENU zero (the frame's origin): point_and_jacobian's _enu_to_geodetic
        ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(origin_ecef[k, 0], origin_ecef[k, 1],
                                                                   origin_ecef[k, 2], semi_major, e2)
        evaluated[k] = ok
        ground[k, 0], ground[k, 1], ground[k, 2] = np.degrees(lon), np.degrees(lat), h
        at[k, 0], at[k, 1], at[k, 2] = lon, sin_phi, cos_phi
    for k in range(n):
        geodetic_jacobian_point(at[k, 0], at[k, 1], at[k, 2], ground[k, 2], rotation[k], semi_major, e2, jacobian[k])
    return points, normal, settled, converted, start, origin_lonlath, origin_ecef, rotation, evaluated, ground, jacobian


@jit(ieee_division=True)
def gauss_newton_trials(normal, gradient, chi_square, linearisation, rows, starts, step_tolerance, sigma_tolerance,
                        x, points, frame, origin_ecef, rotation, semi_major, e2):
    """:func:`gauss_newton_steps` of `points` (chunk indices, ascending), and for the points with a
    step to try (kind 0), in their order, the candidate X + Delta (`x` by chunk index, ENU of frame
    ``frame[point]``) and its first evaluation's geodetic point with d(lon, lat, h)/d(ENU)
    (``frames._enu_to_geodetic``'s, in its two loops). Returns (Delta, kind, candidates, their
    points, Jacobians, whether some candidate is within 1e-6 rad of a pole: its points and
    Jacobians are then not set, the caller converts them its own way)."""
    delta, kind = gauss_newton_steps(normal, gradient, chi_square, linearisation, rows, starts, step_tolerance,
                                     sigma_tolerance)
    m = 0
    for k in range(len(kind)):
        m += kind[k] == 0
    candidate = np.empty((m, 3))
    ground = np.empty((m, 3))
    jacobian = np.empty((m, 3, 3))
    at = np.empty((m, 3))  # lon (radians), sin lat, cos lat of each candidate
    polar = False
    t = 0
    for k in range(len(kind)):
        if kind[k] != 0:
            continue
        p = points[k]
        f = frame[p]
        east, north, up = x[p, 0] + delta[k, 0], x[p, 1] + delta[k, 1], x[p, 2] + delta[k, 2]
        candidate[t, 0], candidate[t, 1], candidate[t, 2] = east, north, up
        ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(
            origin_ecef[f, 0] + rotation[f, 0, 0] * east + rotation[f, 1, 0] * north + rotation[f, 2, 0] * up,
            origin_ecef[f, 1] + rotation[f, 0, 1] * east + rotation[f, 1, 1] * north + rotation[f, 2, 1] * up,
            origin_ecef[f, 2] + rotation[f, 0, 2] * east + rotation[f, 1, 2] * north + rotation[f, 2, 2] * up,
            semi_major, e2)
        polar = polar or not ok
        ground[t, 0], ground[t, 1], ground[t, 2] = np.degrees(lon), np.degrees(lat), h
        at[t, 0], at[t, 1], at[t, 2] = lon, sin_phi, cos_phi
        t += 1
    if not polar:
        t = 0
        for k in range(len(kind)):
            if kind[k] == 0:
                geodetic_jacobian_point(at[t, 0], at[t, 1], at[t, 2], ground[t, 2], rotation[frame[points[k]]],
                                        semi_major, e2, jacobian[t])
                t += 1
    return delta, kind, candidate, ground, jacobian, polar


#: Sensors per call of :func:`linearise_rows` (its tuples always this long, padded with empty
#: entries: one compiled form for any number of sensors).
GROUP = 8


#: A group's entry for no sensor (:func:`linearise_rows`): empty arrays of each per-sensor
#: argument's type (rows, positions, projections, partials, C_p, Jacobians, definiteness).
ABSENT_SENSOR = (np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp), np.empty((0, 2)), np.empty((0, 2, 3)),
                 np.empty((0, 2, 0)), np.empty((0, 0)), np.empty((0, 3, 3)), np.empty(0, dtype=np.bool_))


@jit(ieee_division=True)
def linearise_rows(linearisation, sensor_rows, positions, images, sensor_ground_partials, sensor_sensor_partials,
                   parameter_covariances, jacobians, measurements, measurement_covariances, definite_rows,
                   normal, gradient, chi_square, slots, first):
    """:func:`store_rows` of sensor after sensor j (tuples, one entry per sensor: its rows, their
    points' positions, its projections, C_p, d(sensor frame)/d(ENU) by position and the rows'
    definiteness to fill); and, unless `slots` is empty, the points' :func:`normal_equations`
    summed while the rows are stored (in its order where each point's rows come in the order of
    their images) into ``normal[slots[p]]``, ``gradient[slots[p]]`` and ``chi_square[slots[p]]``
    for the point at position p (no temporaries: a fresh array's pages cost more than the sums),
    from zero where `first`, else on from the sums there (the sensors of a batch in groups of
    :data:`GROUP`). Returns whether every W^-1 is positive definite."""
    summing = len(slots) > 0
    for p in range(len(slots) if first else 0):
        at = slots[p]
        gradient[at, 0] = gradient[at, 1] = gradient[at, 2] = chi_square[at] = 0.0
        normal[at, 0, 0] = normal[at, 0, 1] = normal[at, 0, 2] = normal[at, 1, 1] = normal[at, 1, 2] = 0.0
        normal[at, 2, 2] = 0.0
    all_definite = True
    out = linearisation  # indexed entry by entry: a view per row (out[row], jacobian[p]) costs ~10% of the loop
    for j in range(len(sensor_rows)):  # each sensor's arrays taken once (a tuple item per row costs ~2x the loop)
        rows, which, image, ground_partials = sensor_rows[j], positions[j], images[j], sensor_ground_partials[j]
        sensor_partials, parameter_covariance = sensor_sensor_partials[j], parameter_covariances[j]
        jacobian, definite = jacobians[j], definite_rows[j]
        k = sensor_partials.shape[2]
        f11 = f21 = f22 = np.nan  # the factor's W^-1 entries (none yet: NaN equals nothing)
        ok, inv_a, inv_c, b21 = False, 0.0, 0.0, 0.0
        for i in range(len(rows)):
            row, p = rows[i], which[i]
            r0 = image[i, 0] - measurements[row, 0]
            r1 = image[i, 1] - measurements[row, 1]
            g00, g01, g02 = ground_partials[i, 0, 0], ground_partials[i, 0, 1], ground_partials[i, 0, 2]
            g10, g11, g12 = ground_partials[i, 1, 0], ground_partials[i, 1, 1], ground_partials[i, 1, 2]
            j00, j01, j02 = jacobian[p, 0, 0], jacobian[p, 0, 1], jacobian[p, 0, 2]
            j10, j11, j12 = jacobian[p, 1, 0], jacobian[p, 1, 1], jacobian[p, 1, 2]
            j20, j21, j22 = jacobian[p, 2, 0], jacobian[p, 2, 1], jacobian[p, 2, 2]
            b0 = g00 * j00 + g01 * j10 + g02 * j20  # B's rows, in scalars
            b1 = g00 * j01 + g01 * j11 + g02 * j21
            b2 = g00 * j02 + g01 * j12 + g02 * j22
            b3 = g10 * j00 + g11 * j10 + g12 * j20
            b4 = g10 * j01 + g11 * j11 + g12 * j21
            b5 = g10 * j02 + g11 * j12 + g12 * j22
            s11 = measurement_covariances[row, 0, 0]
            s12 = measurement_covariances[row, 0, 1]
            s21 = measurement_covariances[row, 1, 0]
            s22 = measurement_covariances[row, 1, 1]
            if k:
                p11 = p12 = p21 = p22 = 0.0
                for m in range(k):
                    ac0 = 0.0
                    ac1 = 0.0
                    for n in range(k):
                        ac0 += sensor_partials[i, 0, n] * parameter_covariance[n, m]
                        ac1 += sensor_partials[i, 1, n] * parameter_covariance[n, m]
                    p11 += ac0 * sensor_partials[i, 0, m]
                    p12 += ac0 * sensor_partials[i, 1, m]
                    p21 += ac1 * sensor_partials[i, 0, m]
                    p22 += ac1 * sensor_partials[i, 1, m]
                s11 += p11
                s12 += p12
                s21 += p21
                s22 += p22
            # W^-1's factor as the previous row's where it is of the same numbers (an image's rows share
            # their C_m: two square roots and three divisions are a third of the loop), the sign of a
            # zero s21 included (it signs L21, and so the terms it multiplies)
            if not (s11 == f11 and s21 == f21 and s22 == f22 and math.copysign(1.0, s21) == math.copysign(1.0, f21)):
                f11, f21, f22 = s11, s21, s22
                inv_a, inv_c, b21 = 0.0, 0.0, 0.0
                ok = s11 > 0.0
                if ok:
                    a11 = np.sqrt(s11)
                    b21 = s21 / a11
                    c2 = s22 - b21 * b21
                    ok = c2 > 1e-12 * abs(s22)
                    if ok:
                        inv_a = 1.0 / a11
                        inv_c = 1.0 / np.sqrt(c2)
                    else:
                        b21 = 0.0
            definite[i] = ok
            all_definite = all_definite and ok
            r0_ = r0 * inv_a  # the whitened residual L^-1 (g(X) - x) and partials L^-1 B
            r1_ = (r1 - b21 * r0_) * inv_c
            f0, f1, f2 = b0 * inv_a, b1 * inv_a, b2 * inv_a
            s0, s1, s2 = (b3 - b21 * f0) * inv_c, (b4 - b21 * f1) * inv_c, (b5 - b21 * f2) * inv_c
            out[row, 0], out[row, 1] = r0, r1
            out[row, 2], out[row, 3], out[row, 4], out[row, 5], out[row, 6], out[row, 7] = b0, b1, b2, b3, b4, b5
            out[row, 8], out[row, 9], out[row, 10], out[row, 11] = s11, s12, s21, s22
            out[row, 12], out[row, 13] = r0_, r1_
            out[row, 14], out[row, 15], out[row, 16] = f0, f1, f2
            out[row, 17], out[row, 18], out[row, 19] = s0, s1, s2
            if summing:  # normal_equations' sums, in its order (each point's rows in this order)
                r0, r1, at = r0_, r1_, slots[p]
                gradient[at, 0] -= f0 * r0 + s0 * r1
                gradient[at, 1] -= f1 * r0 + s1 * r1
                gradient[at, 2] -= f2 * r0 + s2 * r1
                normal[at, 0, 0] += f0 * f0 + s0 * s0
                normal[at, 0, 1] += f0 * f1 + s0 * s1
                normal[at, 0, 2] += f0 * f2 + s0 * s2
                normal[at, 1, 1] += f1 * f1 + s1 * s1
                normal[at, 1, 2] += f1 * f2 + s1 * s2
                normal[at, 2, 2] += f2 * f2 + s2 * s2
                chi_square[at] += r0 * r0 + r1 * r1
    for p in range(len(slots)):
        at = slots[p]
        normal[at, 1, 0], normal[at, 2, 0], normal[at, 2, 1] = normal[at, 0, 1], normal[at, 0, 2], normal[at, 1, 2]
    return all_definite


@jit(ieee_division=True)
def solution_frames(x, origin_ecef, rotation, start_index, linearised_at, semi_major, e2):
    """``_ChunkSolver.solution_frames`` where the result is in the body's geodetic coordinates, in
    three loops (each short enough for the processor to overlap successive points: one loop costs
    ~1.25x), with the numbers of its chain of compiled conversions (so, to rounding, the
    numpy form's): the solution `x[k]` (ENU of start frame ``start_index[k]``) to geodetic p1 and
    its ECEF point X1 (reported); the solution's frame at X1 (origin X2 after the round trip
    through geodetic p2, where mig.geoposition evaluates, and rotation R2); the shift R_start (X2 -
    X0) - ``linearised_at[k]``; R_start R2'; and the geodetic p3 of the frame's origin with d(p3)/d(ENU).
    Returns (p3, p2, X1, shift, R_start R2', d(p3)/d(ENU), away from the poles); the last is False
    when some point is within 1e-6 rad of a pole (the caller then takes pyproj's route)."""
    n = len(x)
    point = np.empty((n, 3))
    geodetic = np.empty((n, 3))
    ecef = np.empty((n, 3))
    shift = np.empty((n, 3))
    to_solution = np.empty((n, 3, 3))
    jacobian = np.empty((n, 3, 3))
    here = np.empty((3, 3))
    for k in range(n):  # pass 1: the solution to geodetic p1 and its ECEF point X1
        f = start_index[k]
        x0, x1, x2 = x[k, 0], x[k, 1], x[k, 2]
        ok, lon, lat, h, _, _ = ecef_to_geodetic_point(
            origin_ecef[f, 0] + rotation[f, 0, 0] * x0 + rotation[f, 1, 0] * x1 + rotation[f, 2, 0] * x2,
            origin_ecef[f, 1] + rotation[f, 0, 1] * x0 + rotation[f, 1, 1] * x1 + rotation[f, 2, 1] * x2,
            origin_ecef[f, 2] + rotation[f, 0, 2] * x0 + rotation[f, 1, 2] * x1 + rotation[f, 2, 2] * x2,
            semi_major, e2)
        if not ok:
            return point, geodetic, ecef, shift, to_solution, jacobian, False
        ecef[k, 0], ecef[k, 1], ecef[k, 2], _, _, _, _ = geodetic_to_ecef_point(np.degrees(lon), np.degrees(lat), h,
                                                                                semi_major, e2)
    for k in range(n):  # pass 2: X1 to geodetic p2
        ok, lon, lat, h, _, _ = ecef_to_geodetic_point(ecef[k, 0], ecef[k, 1], ecef[k, 2], semi_major, e2)
        if not ok:
            return point, geodetic, ecef, shift, to_solution, jacobian, False
        geodetic[k, 0], geodetic[k, 1], geodetic[k, 2] = np.degrees(lon), np.degrees(lat), h
    for k in range(n):  # pass 3: the frame at p2 (origin X2, rows R2), p3 and d(p3)/d(ENU)
        f = start_index[k]
        o0, o1, o2, sl, cl, sp, cp = geodetic_to_ecef_point(geodetic[k, 0], geodetic[k, 1], geodetic[k, 2],
                                                            semi_major, e2)
        enu_rotation_point(sl, cl, sp, cp, here)
        for i in range(3):
            shift[k, i] = (rotation[f, i, 0] * (o0 - origin_ecef[f, 0]) + rotation[f, i, 1] * (o1 - origin_ecef[f, 1])
                           + rotation[f, i, 2] * (o2 - origin_ecef[f, 2]) - linearised_at[k, i])
            for j in range(3):
                to_solution[k, i, j] = (rotation[f, i, 0] * here[j, 0] + rotation[f, i, 1] * here[j, 1]
                                        + rotation[f, i, 2] * here[j, 2])
        ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(o0, o1, o2, semi_major, e2)
        if not ok:
            return point, geodetic, ecef, shift, to_solution, jacobian, False
        point[k, 0], point[k, 1], point[k, 2] = np.degrees(lon), np.degrees(lat), h
        geodetic_jacobian_point(lon, sin_phi, cos_phi, h, here, semi_major, e2, jacobian[k])
    return point, geodetic, ecef, shift, to_solution, jacobian, True
