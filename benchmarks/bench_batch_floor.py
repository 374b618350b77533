"""A floor for batch geopositioning: the least a fused compiled loop must do, against its RPC evaluations alone.

bench_batch.py puts geoposition_many() at ~3.3x (compiled loops) and ~8.8x (numpy) the time of
its RPC evaluations replayed alone. This script asks how low a ratio any fused design can reach:
it geopositions the same simulated block (:func:`gtsam_mig.experiments.synthetic.rpc_block`,
bench_batch's call) with one compiled (numba) loop over the points and their rows that does only
the arithmetic the answer needs, and times, in one process (CPU seconds of this process, and wall):

  floor          per point, in registers and a few scalars of scratch (no arrays of size N but the
                 inputs and outputs): the batch's start -- per row, image-to-ground at the images'
                 reference height by Newton's method (the first evaluation, at the RPC's offsets,
                 shared per image, as ``RPCModel.image_to_ground_many_with_partials`` shares it),
                 the ray's tangent (the null vector of its ground partials) and the least-squares
                 intersection of the tangents in ECEF (``kernels.ray_starts``), with the
                 batch's round trips through geodetic coordinates to the frame's origin --; then
                 the damped Gauss-Newton iteration in the ENU frame of the start, as
                 ``_ChunkSolver.iterate`` with the compiled kernels does it, operation for
                 operation (every evaluation converts its ENU point to geodetic coordinates with
                 d(lon, lat, h)/d(ENU), :func:`~gtsam_mig.geodesy.frames.ecef_to_geodetic_point`
                 and :func:`~gtsam_mig.geodesy.frames.geodetic_jacobian_point`; B = (RPC partials)
                 times that; the residual and B whitened by the Cholesky factor of the combined
                 W^-1 = C_m + A C_p A', eq 3, here C_m + C_p: A = I for BiasedRPCModel's offsets,
                 so W is formed once per row; the normal equations, eq 4; the convergence test
                 and the step halving); and C^g = (B'WB)^-1 (eq 6) rotated to the ENU frame at
                 the solution. No input checks, failure handling, snooping statistics, CE90/LE90
                 or result records;
  compiled evals the same inline RPC function (RPC00B value and 2x3 ground partials, plus the
                 image bias) in a compiled loop over exactly the evaluation points the floor
                 evaluates (recorded in one untimed run of the floor), their 8 numbers summed;
  numpy evals    ``RPCModel.project`` (what bench_batch replays) over the same recorded points, per
                 image in calls of --chunk-size rows (the batch's calls are at most that long);
  batch          geoposition_many() with the compiled loops (and, with --numpy, the numpy forms),
                 as bench_batch times it;

and, with --breakdown, what the floor's bookkeeping costs without the RPC: the floor with the RPC
replaced by a trivially cheap stand-in (its first-order Taylor form at the image's offsets, 12
flops), and the floor's ENU -> geodetic conversions with their Jacobians replayed alone over the
recorded ENU points.

With --numpy-floor (and always, alone, when numba is not installed) the same questions for a
numpy-only design:

  numpy floor    the compiled floor's algorithm -- the same start, iteration, convergence test and
                 C^g -- as vectorised numpy over the (images, points) arrays of each chunk of
                 --chunk-size points (:func:`geoposition_numpy_floor`): ``RPCModel.project`` for
                 exactly the batch's calls (per image the rows still moving), W's factors once per
                 row, the chain rule and whitening as in-place passes, the normal equations of all
                 rows as one einsum, closed-form 3x3 Cholesky over arrays, points that still
                 iterate only; ENU <-> geodetic as numpy forms of frames.py's compiled closed forms
                 (PROJ's formulas: pyproj's numbers to rounding). Rows must be a grid (every point
                 seen by every image, grouped by point), rpc_block's layout;
  ... frames.py  the same converting through frames.py's numpy functions, as the numpy batch
                 does (to_geocentric, from_geocentric, LocalFrames.at, LocalFrames.point_and_jacobian:
                 once pyproj and a batched matmul, now numpy twins of the compiled closed forms);
  numpy evals    the numpy floor's ``RPCModel.project`` calls, recorded in an untimed run and
                 replayed alone call by call (as bench_batch replays the batch's);
  batch, numpy   geoposition_many() with GTSAM_MIG_NUMBA=0;

with a breakdown of the numpy floor's CPU time by stage (timed inside it).

Every time is the fastest of --repeats; every ratio says what it divides by. The floors' points
and covariances are compared with the batch's. Run:

    python benchmarks/bench_batch_floor.py [--points 100000] [--repeats 2] [--breakdown] [--numpy] [--numpy-floor]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.estimation.batch.kernels import tangent_in_ecef
from gtsam_mig.estimation.mig import ERROR_NOISE, MAX_HALVINGS, SIGMA_TOLERANCE
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geodesy.bodies import WGS84
from gtsam_mig.geodesy.frames import (
    GEODETIC,
    LocalFrames,
    ecef_to_geodetic_arrays,
    ecef_to_geodetic_point,
    enu_rotation_point,
    from_geocentric,
    geodetic_jacobian_point,
    geodetic_to_ecef_point,
    to_geocentric,
)
from gtsam_mig.geometry.rays import DEFAULT_HALF_SEPARATION_M
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import ProgressBar
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

jit = compiled.jit

#: The normalisation columns of :class:`RPCTables` (offsets and scales, in this order).
LON_OFF, LON_SCALE, LAT_OFF, LAT_SCALE, H_OFF, H_SCALE, SAMP_OFF, SAMP_SCALE, LINE_OFF, LINE_SCALE = range(10)

#: Floor status per point: solved; image-to-ground of some row not within 1e-6 px in 30 Newton
#: iterations; B'WB (or the start's normal matrix) not positive definite; a point at a pole.
OK, START_FAILED, SINGULAR, POLAR = 0, 1, 2, 3


@dataclass(frozen=True)
class RPCTables:
    """The numbers of a block's RPC images as arrays for the compiled loops.

    Attributes
    ----------
    coefficients : (J, 4, 20)
        Per image the RPC00B sample numerator, sample denominator, line numerator and line
        denominator (:attr:`RPCModel._polynomials`' order).
    normalisation : (J, 10)
        Offsets and scales (columns LON_OFF .. LINE_SCALE).
    bias : (J, 2)
        BiasedRPCModel's nominal image offsets (pixels; zero for a bare RPCModel).
    parameter_covariance : (J, 2, 2)
        A C_p A' = C_p of the offsets (A = I, eq 3); zero for a bare RPCModel.
    first : (J, 8)
        The RPC at its offsets and the reference height: image (2) and ground partials (2 x 3,
        row major), where every row's Newton iteration starts.
    reference_height : float
        The images' common reference height (m), the start's height.
    """

    coefficients: NDArray[np.float64]
    normalisation: NDArray[np.float64]
    bias: NDArray[np.float64]
    parameter_covariance: NDArray[np.float64]
    first: NDArray[np.float64]
    reference_height: float


def rpc_tables(sensors) -> RPCTables:
    """:class:`RPCTables` of `sensors` (RPCModel, or BiasedRPCModel with offsets only).

    Raises
    ------
    InputError
        Another sensor model, affine parameters, or images whose reference heights differ (the
        batch then starts at their median per point, which the floor does not do).
    """
    coefficients, normalisation, bias, covariance = [], [], [], []
    for sensor in sensors:
        if isinstance(sensor, BiasedRPCModel) and not sensor.affine:
            rpc, p, c_p = sensor.rpc, sensor.parameters, sensor.parameter_covariance
        elif isinstance(sensor, RPCModel):
            rpc, p, c_p = sensor, np.zeros(2), np.zeros((2, 2))
        else:
            raise InputError(f"the floor evaluates RPC images (with image offsets), got {type(sensor).__name__}")
        c = rpc.coefficients
        coefficients.append(np.stack([c.samp_num, c.samp_den, c.line_num, c.line_den]))
        normalisation.append([c.lon_offset, c.lon_scale, c.lat_offset, c.lat_scale, c.height_offset, c.height_scale,
                              c.samp_offset, c.samp_scale, c.line_offset, c.line_scale])
        bias.append(p[:2])
        covariance.append(c_p)
    heights = {float(s.reference_height) for s in sensors}
    if len(heights) != 1:
        raise InputError(f"the floor needs images of one reference height, got {sorted(heights)}")
    height = heights.pop()
    normalisation = np.array(normalisation)
    first = np.empty((len(sensors), 8))
    for j, sensor in enumerate(sensors):
        rpc = sensor.rpc if isinstance(sensor, BiasedRPCModel) else sensor
        projection = rpc.project([[normalisation[j, LON_OFF], normalisation[j, LAT_OFF], height]])
        first[j, :2], first[j, 2:] = projection.image[0], projection.ground_partials[0].ravel()
    return RPCTables(np.array(coefficients), normalisation, np.array(bias), np.array(covariance), first, height)


@jit(inline=True)
def _polynomial(c, l, p, h, lp, lh, ph, ll, pp, hh):
    """One RPC00B cubic (coefficients `c`, 20) at normalised (L, P, H) and its gradient
    d/d(L, P, H), from the degree-2 monomials (``rpc._derivative_maps``, written out)."""
    value = (c[0] + c[1] * l + c[2] * p + c[3] * h + c[4] * lp + c[5] * lh + c[6] * ph + c[7] * ll + c[8] * pp
             + c[9] * hh + c[10] * lp * h + c[11] * ll * l + c[12] * l * pp + c[13] * l * hh + c[14] * ll * p
             + c[15] * pp * p + c[16] * p * hh + c[17] * ll * h + c[18] * pp * h + c[19] * hh * h)
    d_l = (c[1] + c[4] * p + c[5] * h + 2.0 * c[7] * l + c[10] * ph + 3.0 * c[11] * ll + c[12] * pp + c[13] * hh
           + 2.0 * c[14] * lp + 2.0 * c[17] * lh)
    d_p = (c[2] + c[4] * l + c[6] * h + 2.0 * c[8] * p + c[10] * lh + 2.0 * c[12] * lp + c[14] * ll
           + 3.0 * c[15] * pp + c[16] * hh + 2.0 * c[18] * ph)
    d_h = (c[3] + c[5] * l + c[6] * p + 2.0 * c[9] * h + c[10] * lp + 2.0 * c[13] * lh + 2.0 * c[16] * ph
           + c[17] * ll + c[18] * pp + 3.0 * c[19] * hh)
    return value, d_l, d_p, d_h


@jit(inline=True)
def rpc_point(coefficients, normalisation, bias, j, lon, lat, height):
    """Image j's RPC00B at one ground point (lon, lat in degrees, h): (x, y) = (sample, line)
    plus the image offsets, and the ground partials d(x, y)/d(lon, lat, h), row major -- 8 numbers,
    :meth:`RPCModel.project` (and BiasedRPCModel's) for one point, without its checks."""
    s = normalisation[j]
    l = (lon - s[0]) / s[1]
    p = (lat - s[2]) / s[3]
    h = (height - s[4]) / s[5]
    lp, lh, ph, ll, pp, hh = l * p, l * h, p * h, l * l, p * p, h * h
    c = coefficients[j]
    sn, sn_l, sn_p, sn_h = _polynomial(c[0], l, p, h, lp, lh, ph, ll, pp, hh)
    sd, sd_l, sd_p, sd_h = _polynomial(c[1], l, p, h, lp, lh, ph, ll, pp, hh)
    ln, ln_l, ln_p, ln_h = _polynomial(c[2], l, p, h, lp, lh, ph, ll, pp, hh)
    ld, ld_l, ld_p, ld_h = _polynomial(c[3], l, p, h, lp, lh, ph, ll, pp, hh)
    x = sn / sd * s[7] + s[6] + bias[j, 0]
    y = ln / ld * s[9] + s[8] + bias[j, 1]
    qs = s[7] / (sd * sd)  # the quotient rule, scaled to pixels per degree (per metre in h)
    ql = s[9] / (ld * ld)
    return (x, y,
            (sn_l * sd - sn * sd_l) * qs / s[1], (sn_p * sd - sn * sd_p) * qs / s[3], (sn_h * sd - sn * sd_h) * qs / s[5],
            (ln_l * ld - ln * ld_l) * ql / s[1], (ln_p * ld - ln * ld_p) * ql / s[3], (ln_h * ld - ln * ld_h) * ql / s[5])


@jit(inline=True)
def stand_in_point(first, normalisation, bias, j, lon, lat, height, reference_height):
    """A trivially cheap stand-in for :func:`rpc_point` (--breakdown): its first-order Taylor form
    at the image's offsets and the reference height, with constant partials."""
    f = first[j]
    dl, dp, dh = lon - normalisation[j, 0], lat - normalisation[j, 2], height - reference_height
    return (f[0] + f[2] * dl + f[3] * dp + f[4] * dh + bias[j, 0], f[1] + f[5] * dl + f[6] * dp + f[7] * dh + bias[j, 1],
            f[2], f[3], f[4], f[5], f[6], f[7])


@jit(inline=True)
def _cholesky(n00, n01, n02, n11, n12, n22):
    """(ok, L) of the symmetric 3x3 N: ``kernels._cholesky_3x3`` in scalars (the same operations)."""
    l00 = np.sqrt(n00) if n00 > 0 else np.nan
    l10 = n01 / l00
    l20 = n02 / l00
    d2 = n11 - l10 * l10
    l11 = np.sqrt(d2) if d2 > 0 else np.nan
    l21 = (n12 - l20 * l10) / l11
    d3 = n22 - l20 * l20 - l21 * l21
    l22 = np.sqrt(d3) if d3 > 0 else np.nan
    ok = l00 > 0 and l11 > 0 and l22 > 0 and np.isfinite(l10) and np.isfinite(l20) and np.isfinite(l21)
    return ok, l00, l10, l20, l11, l21, l22


@jit(inline=True)
def _cholesky_solve(l00, l10, l20, l11, l21, l22, b0, b1, b2):
    """x with L L' x = b: ``kernels._cholesky_solve`` in scalars."""
    y0 = b0 / l00
    y1 = (b1 - l10 * y0) / l11
    y2 = (b2 - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return x0, x1, x2


@jit(inline=True)
def _linearise(x0, x1, x2, origin, rotation, q0, q1, image_index, measurements, whitening, lin, jacobian,
               coefficients, normalisation, bias, first, reference_height, stand_in, semi_major, e2,
               record, rpc_image, rpc_ground, enu_frame, enu_point, counts, phase, k):
    """Linearise the rows q0..q1 of one point at ENU `x` of its start frame (`origin`, `rotation`):
    the ground point and d(lon, lat, h)/d(ENU) (``frames._enu_to_geodetic``), each row's RPC and
    B, its whitened residual and B into `lin` (``kernels.store_rows``, L from `whitening`), and the
    sums of the normal equations (``kernels.normal_equations``): (ok, N (6), B'W f (3), r'Wr)."""
    r = rotation
    ex = origin[0] + r[0, 0] * x0 + r[1, 0] * x1 + r[2, 0] * x2
    ey = origin[1] + r[0, 1] * x0 + r[1, 1] * x1 + r[2, 1] * x2
    ez = origin[2] + r[0, 2] * x0 + r[1, 2] * x1 + r[2, 2] * x2
    ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(ex, ey, ez, semi_major, e2)
    if record:
        at = counts[2]
        enu_frame[at] = k
        enu_point[at, 0], enu_point[at, 1], enu_point[at, 2] = x0, x1, x2
    counts[2] += 1
    n00 = n01 = n02 = n11 = n12 = n22 = g0 = g1 = g2 = c = 0.0
    if not ok:
        return False, n00, n01, n02, n11, n12, n22, g0, g1, g2, c
    geodetic_jacobian_point(lon, sin_phi, cos_phi, h, r, semi_major, e2, jacobian)
    lon_deg, lat_deg = np.degrees(lon), np.degrees(lat)
    j = jacobian
    for q in range(q0, q1):
        i = image_index[q]
        if record:
            at = counts[0] + counts[1]
            rpc_image[at] = i
            rpc_ground[at, 0], rpc_ground[at, 1], rpc_ground[at, 2] = lon_deg, lat_deg, h
        counts[phase] += 1
        if stand_in:
            im0, im1, g00, g01, g02, g10, g11, g12 = stand_in_point(first, normalisation, bias, i, lon_deg, lat_deg, h,
                                                                    reference_height)
        else:
            im0, im1, g00, g01, g02, g10, g11, g12 = rpc_point(coefficients, normalisation, bias, i, lon_deg, lat_deg, h)
        r0 = im0 - measurements[q, 0]
        r1 = im1 - measurements[q, 1]
        b0 = g00 * j[0, 0] + g01 * j[1, 0] + g02 * j[2, 0]
        b1 = g00 * j[0, 1] + g01 * j[1, 1] + g02 * j[2, 1]
        b2 = g00 * j[0, 2] + g01 * j[1, 2] + g02 * j[2, 2]
        b3 = g10 * j[0, 0] + g11 * j[1, 0] + g12 * j[2, 0]
        b4 = g10 * j[0, 1] + g11 * j[1, 1] + g12 * j[2, 1]
        b5 = g10 * j[0, 2] + g11 * j[1, 2] + g12 * j[2, 2]
        w = whitening[q - q0]
        inv_a, b21, inv_c = w[0], w[1], w[2]
        first_r = r0 * inv_a
        wr1 = (r1 - b21 * first_r) * inv_c
        t0, t1, t2 = b0 * inv_a, b1 * inv_a, b2 * inv_a
        s0, s1, s2 = (b3 - b21 * t0) * inv_c, (b4 - b21 * t1) * inv_c, (b5 - b21 * t2) * inv_c
        out = lin[q - q0]
        out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = first_r, wr1, t0, t1, t2, s0, s1, s2
        g0 -= t0 * first_r + s0 * wr1
        g1 -= t1 * first_r + s1 * wr1
        g2 -= t2 * first_r + s2 * wr1
        n00 += t0 * t0 + s0 * s0
        n01 += t0 * t1 + s0 * s1
        n02 += t0 * t2 + s0 * s2
        n11 += t1 * t1 + s1 * s1
        n12 += t1 * t2 + s1 * s2
        n22 += t2 * t2 + s2 * s2
        c += first_r * first_r + wr1 * wr1
    return True, n00, n01, n02, n11, n12, n22, g0, g1, g2, c


@jit
def floor_points(first_point, last_point, starts, image_index, measurements, measurement_covariances,
                 coefficients, normalisation, bias, parameter_covariance, first, reference_height, stand_in, start_only,
                 semi_major, e2, max_iterations, step_tolerance, sigma_tolerance, error_noise, max_halvings,
                 half_separation, out_ecef, out_covariance, out_iterations, out_status,
                 record, rpc_image, rpc_ground, enu_frame, enu_point, frame_origin, frame_rotation, counts):
    """Geoposition points first_point .. last_point - 1 (rows ``starts[k]:starts[k + 1]``): the
    start, the iteration and C^g in the ENU frame at the solution (see the module docstring),
    into `out_ecef` (the solution, ECEF), `out_covariance`, `out_iterations`, `out_status`.

    `counts` adds up the RPC evaluations of the start (0) and of the iteration (1), the ENU ->
    geodetic conversions (2) and the 3x3 Cholesky factorisations (3); with `record` each RPC evaluation's image and ground point go to
    `rpc_image`, `rpc_ground`, and each conversion's point and ENU to `enu_frame`, `enu_point`,
    at those counts, and each point's start frame to `frame_origin`,
    `frame_rotation`. `stand_in` evaluates :func:`stand_in_point` instead of the RPC; `start_only`
    stops after the start (its ECEF point the output, --breakdown).
    """
    most = 0
    for k in range(first_point, last_point):
        most = max(most, starts[k + 1] - starts[k])
    whitening = np.empty((most, 3))  # per row of the point: 1/a, b21, 1/c of L L' = W^-1
    lin = np.empty((most, 8))  # per row: the whitened residual (2) and B (2 x 3) of the current linearisation
    jacobian = np.empty((3, 3))
    rotation = np.empty((3, 3))
    here = np.empty((3, 3))
    origin = np.empty(3)
    tolerance = 1e-6  # pixels: RPCModel.image_to_ground_many's
    for k in range(first_point, last_point):
        q0, q1 = starts[k], starts[k + 1]
        out_status[k] = OK
        out_iterations[k] = 0
        # -- the start: per row image-to-ground at the reference height, its tangent, their intersection
        a00 = a01 = a02 = a11 = a12 = a22 = s0 = s1 = s2 = o0 = o1 = o2 = 0.0
        for q in range(q0, q1):
            i = image_index[q]
            t0, t1 = measurements[q, 0] - bias[i, 0], measurements[q, 1] - bias[i, 1]
            lon, lat = normalisation[i, 0], normalisation[i, 2]
            f = first[i]
            im0, im1, b00, b01, b02, b10, b11, b12 = f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7]
            converged = False
            for iteration in range(30):
                if iteration:
                    if record:
                        at = counts[0] + counts[1]
                        rpc_image[at] = i
                        rpc_ground[at, 0], rpc_ground[at, 1], rpc_ground[at, 2] = lon, lat, reference_height
                    counts[0] += 1
                    if stand_in:
                        im0, im1, b00, b01, b02, b10, b11, b12 = stand_in_point(
                            first, normalisation, bias, i, lon, lat, reference_height, reference_height)
                    else:
                        im0, im1, b00, b01, b02, b10, b11, b12 = rpc_point(
                            coefficients, normalisation, bias, i, lon, lat, reference_height)
                    im0, im1 = im0 - bias[i, 0], im1 - bias[i, 1]  # the RPC's own image, as the Newton steps see it
                r0, r1 = t0 - im0, t1 - im1
                if not (abs(r0) >= tolerance or abs(r1) >= tolerance):
                    converged = True
                    break
                det = b00 * b11 - b01 * b10
                lon += (b11 * r0 - b01 * r1) / det
                lat += (b00 * r1 - b10 * r0) / det
            if not converged:
                out_status[k] = START_FAILED
                break
            d0 = b01 * b12 - b02 * b11  # the ray's direction: the null vector of B (kernels.ray_lines)
            d1 = b02 * b10 - b00 * b12
            d2 = b00 * b11 - b01 * b10
            scale = half_separation / d2
            x, y, z, u0, u1, u2 = tangent_in_ecef((lon, lat, reference_height), (d0 * scale, d1 * scale, d2 * scale),
                                                   semi_major, e2)
            if q == q0:  # coordinates about the first ray's point (kernels.ray_starts)
                o0, o1, o2 = x, y, z
            p0, p1, p2 = x - o0, y - o1, z - o2
            along = u0 * p0 + u1 * p1 + u2 * p2
            s0 += p0 - u0 * along
            s1 += p1 - u1 * along
            s2 += p2 - u2 * along
            a00 += 1.0 - u0 * u0
            a01 -= u0 * u1
            a02 -= u0 * u2
            a11 += 1.0 - u1 * u1
            a12 -= u1 * u2
            a22 += 1.0 - u2 * u2
            # W^-1 = C_m + A C_p A' with A = I, and its lower Cholesky factor (kernels.store_rows)
            c11 = measurement_covariances[q, 0, 0] + parameter_covariance[i, 0, 0]
            c21 = measurement_covariances[q, 1, 0] + parameter_covariance[i, 1, 0]
            c22 = measurement_covariances[q, 1, 1] + parameter_covariance[i, 1, 1]
            l11 = np.sqrt(c11)
            l21 = c21 / l11
            w = whitening[q - q0]
            w[0], w[1], w[2] = 1.0 / l11, l21, 1.0 / np.sqrt(c22 - l21 * l21)
        if out_status[k] != OK:
            continue
        ok, l00, l10, l20, l11, l21, l22 = _cholesky(a00, a01, a02, a11, a12, a22)
        counts[3] += 1
        x0, x1, x2 = _cholesky_solve(l00, l10, l20, l11, l21, l22, s0, s1, s2)
        # The start's frame: the intersection to geodetic (from_geocentric), back to ECEF
        # (LocalFrames.at) and once more (LocalFrames' construction): the batch's round trips.
        ok1, lon, lat, h, _, _ = ecef_to_geodetic_point(o0 + x0, o1 + x1, o2 + x2, semi_major, e2)
        ex, ey, ez, _, _, _, _ = geodetic_to_ecef_point(np.degrees(lon), np.degrees(lat), h, semi_major, e2)
        ok2, lon, lat, h, _, _ = ecef_to_geodetic_point(ex, ey, ez, semi_major, e2)
        origin[0], origin[1], origin[2], sl, cl, sp, cp = geodetic_to_ecef_point(np.degrees(lon), np.degrees(lat), h,
                                                                               semi_major, e2)
        enu_rotation_point(sl, cl, sp, cp, rotation)
        if record:
            frame_origin[k] = origin
            frame_rotation[k] = rotation
        if not (ok and ok1 and ok2):
            out_status[k] = SINGULAR if not ok else POLAR
            continue
        if start_only:
            out_ecef[k, 0], out_ecef[k, 1], out_ecef[k, 2] = origin[0], origin[1], origin[2]
            continue
        # -- the damped Gauss-Newton iteration (_ChunkSolver.iterate, kernels.gauss_newton_steps)
        x0 = x1 = x2 = 0.0
        ok, n00, n01, n02, n11, n12, n22, g0, g1, g2, chi = _linearise(
            x0, x1, x2, origin, rotation, q0, q1, image_index, measurements, whitening, lin, jacobian, coefficients,
            normalisation, bias, first, reference_height, stand_in, semi_major, e2, record, rpc_image, rpc_ground,
            enu_frame, enu_point, counts, 1, k)
        if not ok:
            out_status[k] = POLAR
            continue
        error = 0.5 * chi
        for iteration in range(max_iterations):
            out_iterations[k] = iteration + 1
            ok, l00, l10, l20, l11, l21, l22 = _cholesky(n00, n01, n02, n11, n12, n22)
            counts[3] += 1
            if not ok:
                out_status[k] = SINGULAR
                break
            d0, d1, d2 = _cholesky_solve(l00, l10, l20, l11, l21, l22, g0, g1, g2)
            length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            total = 0.0
            for q in range(q1 - q0):
                w = lin[q]
                e0 = w[2] * d0 + w[3] * d1 + w[4] * d2 + w[0]
                e1 = w[5] * d0 + w[6] * d1 + w[7] * d2 + w[1]
                total += e0 * e0 + e1 * e1
            in_sigmas = np.sqrt(max(0.0, 2.0 * (0.5 * chi - 0.5 * total)))
            if length <= step_tolerance or in_sigmas <= sigma_tolerance:
                x0, x1, x2 = x0 + d0, x1 + d1, x2 + d2  # not evaluated there: C^g is from the last linearisation
                break
            accepted = False
            for _ in range(max_halvings):
                c0, c1, c2 = x0 + d0, x1 + d1, x2 + d2
                ok, m00, m01, m02, m11, m12, m22, h0, h1, h2, trial = _linearise(
                    c0, c1, c2, origin, rotation, q0, q1, image_index, measurements, whitening, lin, jacobian,
                    coefficients, normalisation, bias, first, reference_height, stand_in, semi_major, e2, record,
                    rpc_image, rpc_ground, enu_frame, enu_point, counts, 1, k)
                if ok and 0.5 * trial <= error * (1.0 + error_noise) + error_noise:
                    accepted = True
                    x0, x1, x2 = c0, c1, c2
                    n00, n01, n02, n11, n12, n22, g0, g1, g2, chi = m00, m01, m02, m11, m12, m22, h0, h1, h2, trial
                    error = 0.5 * trial
                    break
                d0, d1, d2 = 0.5 * d0, 0.5 * d1, 0.5 * d2
            if not accepted:  # stalled: `lin` holds a rejected trial, N and B'W f are still those at x
                break
        if out_status[k] != OK:
            continue
        # -- C^g = (B'WB)^-1 (eq 6) as L^-T L^-1 (kernels.inverse_3x3), to the ENU frame at the solution
        ok, l00, l10, l20, l11, l21, l22 = _cholesky(n00, n01, n02, n11, n12, n22)
        counts[3] += 1
        if not ok:
            out_status[k] = SINGULAR
            continue
        i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
        i10 = -l10 * i00 * i11
        i21 = -l21 * i11 * i22
        i20 = -(l20 * i00 + l21 * i10) * i22
        c00 = i00 * i00 + i10 * i10 + i20 * i20
        c01 = i10 * i11 + i20 * i21
        c02 = i20 * i22
        c11 = i11 * i11 + i21 * i21
        c12 = i21 * i22
        c22 = i22 * i22
        r = rotation
        ex = origin[0] + r[0, 0] * x0 + r[1, 0] * x1 + r[2, 0] * x2
        ey = origin[1] + r[0, 1] * x0 + r[1, 1] * x1 + r[2, 1] * x2
        ez = origin[2] + r[0, 2] * x0 + r[1, 2] * x1 + r[2, 2] * x2
        out_ecef[k, 0], out_ecef[k, 1], out_ecef[k, 2] = ex, ey, ez
        ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(ex, ey, ez, semi_major, e2)
        if not ok:
            out_status[k] = POLAR
            continue
        enu_rotation_point(np.sin(lon), np.cos(lon), sin_phi, cos_phi, here)
        # M = R_start R_solution' (d(start ENU)/d(solution ENU)); C_solution = M' C^g M
        cov = out_covariance[k]
        for a in range(3):
            m0 = r[0, 0] * here[a, 0] + r[0, 1] * here[a, 1] + r[0, 2] * here[a, 2]  # M[:, a]
            m1 = r[1, 0] * here[a, 0] + r[1, 1] * here[a, 1] + r[1, 2] * here[a, 2]
            m2 = r[2, 0] * here[a, 0] + r[2, 1] * here[a, 1] + r[2, 2] * here[a, 2]
            v0 = c00 * m0 + c01 * m1 + c02 * m2  # C^g M[:, a]
            v1 = c01 * m0 + c11 * m1 + c12 * m2
            v2 = c02 * m0 + c12 * m1 + c22 * m2
            for b in range(a + 1):
                n0 = r[0, 0] * here[b, 0] + r[0, 1] * here[b, 1] + r[0, 2] * here[b, 2]
                n1 = r[1, 0] * here[b, 0] + r[1, 1] * here[b, 1] + r[1, 2] * here[b, 2]
                n2 = r[2, 0] * here[b, 0] + r[2, 1] * here[b, 1] + r[2, 2] * here[b, 2]
                cov[a, b] = cov[b, a] = n0 * v0 + n1 * v1 + n2 * v2


@jit
def replay_rpc(j, ground, coefficients, normalisation, bias, start, stop):
    """Image j's RPC at the recorded ground points ``ground[start:stop]`` through :func:`rpc_point`;
    the sum of their 8 numbers (so that none is optimised away)."""
    total = 0.0
    for e in range(start, stop):
        v = rpc_point(coefficients, normalisation, bias, j, ground[e, 0], ground[e, 1], ground[e, 2])
        total += v[0] + v[1] + v[2] + v[3] + v[4] + v[5] + v[6] + v[7]
    return total


@jit
def replay_conversions(enu_frame, enu_point, origins, rotations, semi_major, e2, start, stop):
    """The floor's recorded ENU -> geodetic conversions start .. stop - 1 with d(lon, lat, h)/d(ENU)
    (the first lines of :func:`_linearise`), alone; the sum of their numbers."""
    jacobian = np.empty((3, 3))
    total = 0.0
    for e in range(start, stop):
        f = enu_frame[e]
        r, o = rotations[f], origins[f]
        x0, x1, x2 = enu_point[e, 0], enu_point[e, 1], enu_point[e, 2]
        _, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(o[0] + r[0, 0] * x0 + r[1, 0] * x1 + r[2, 0] * x2,
                                                                   o[1] + r[0, 1] * x0 + r[1, 1] * x1 + r[2, 1] * x2,
                                                                   o[2] + r[0, 2] * x0 + r[1, 2] * x1 + r[2, 2] * x2,
                                                                   semi_major, e2)
        geodetic_jacobian_point(lon, sin_phi, cos_phi, h, r, semi_major, e2, jacobian)
        total += np.degrees(lon) + np.degrees(lat) + h + jacobian.sum()
    return total


@jit
def replay_solves(matrices, count):
    """`count` 3x3 Cholesky factorisations with one solve each (:func:`_cholesky`,
    :func:`_cholesky_solve`), cycling over the symmetric positive definite `matrices`; a sum."""
    total = 0.0
    n = len(matrices)
    for e in range(count):
        a = matrices[e % n]
        _, l00, l10, l20, l11, l21, l22 = _cholesky(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2])
        x0, x1, x2 = _cholesky_solve(l00, l10, l20, l11, l21, l22, a[0, 0], a[1, 0], a[2, 0])
        total += x0 + x1 + x2
    return total


@dataclass
class FloorResult:
    """The floor's answer: per point the solution (ECEF, m), C^g in the ENU frame at it, the
    Gauss-Newton iterations and a status (OK, ...); the evaluation counts (RPC evaluations of the
    start and of the iteration, ENU -> geodetic conversions); the recordings, when asked for."""

    ecef: NDArray[np.float64]
    covariance_enu: NDArray[np.float64]
    iterations: NDArray[np.intp]
    status: NDArray[np.int8]
    counts: NDArray[np.int64]
    rpc_image: NDArray[np.intp] | None = None
    rpc_ground: NDArray[np.float64] | None = None
    enu_frame: NDArray[np.intp] | None = None
    enu_point: NDArray[np.float64] | None = None
    frame_origin: NDArray[np.float64] | None = None
    frame_rotation: NDArray[np.float64] | None = None


def point_starts(batch: BatchObservations) -> NDArray[np.intp]:
    """Row offsets of each point; the floor reads a point's rows as one run.

    Raises
    ------
    InputError
        Rows not grouped by point in ascending order.
    """
    point = batch.point_index
    if np.any(point[1:] < point[:-1]):
        raise InputError("the floor needs rows grouped by point in ascending order")
    return np.concatenate([[0], np.cumsum(np.bincount(point, minlength=batch.n_points))]).astype(np.intp)


def geoposition_floor(batch: BatchObservations, tables: RPCTables, *, stand_in: bool = False, start_only: bool = False,
                      counts: NDArray[np.int64] | None = None, chunk: int = 20_000, progress=None,
                      max_iterations: int = 50, step_tolerance: float = 1e-6) -> FloorResult:
    """The floor over every point of `batch` (in compiled calls of `chunk` points, between which
    `progress` is told); with `counts` (from an earlier run of the same inputs) the evaluation
    points are recorded."""
    starts = point_starts(batch)
    n = batch.n_points
    ecef, covariance = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    iterations, status = np.zeros(n, dtype=np.intp), np.zeros(n, dtype=np.int8)
    record = counts is not None
    rpc_image = np.empty(int(counts[0] + counts[1]) if record else 0, dtype=np.intp)
    rpc_ground = np.empty((len(rpc_image), 3))
    enu_frame = np.empty(int(counts[2]) if record else 0, dtype=np.intp)
    enu_point = np.empty((len(enu_frame), 3))
    frame_origin, frame_rotation = np.empty((n if record else 0, 3)), np.empty((n if record else 0, 3, 3))
    found = np.zeros(4, dtype=np.int64)
    image_index = np.ascontiguousarray(batch.image_index, dtype=np.intp)
    measurements = np.ascontiguousarray(batch.measurements, dtype=float)
    covariances = np.ascontiguousarray(batch.measurement_covariances, dtype=float)
    for first in range(0, n, chunk):
        last = min(first + chunk, n)
        floor_points(first, last, starts, image_index, measurements, covariances, tables.coefficients,
                     tables.normalisation, tables.bias, tables.parameter_covariance, tables.first,
                     tables.reference_height, stand_in, start_only, WGS84.semi_major_m, WGS84.eccentricity_squared,
                     max_iterations, step_tolerance, SIGMA_TOLERANCE, ERROR_NOISE, MAX_HALVINGS,
                     DEFAULT_HALF_SEPARATION_M, ecef, covariance, iterations, status, record, rpc_image, rpc_ground,
                     enu_frame, enu_point, frame_origin, frame_rotation, found)
        if progress:
            progress(last, n, "floor" + (" (stand-in)" if stand_in else " (start)" if start_only else ""))
    if record:
        return FloorResult(ecef, covariance, iterations, status, found, rpc_image, rpc_ground, enu_frame, enu_point,
                           frame_origin, frame_rotation)
    return FloorResult(ecef, covariance, iterations, status, found)


# -- the numpy floor (--numpy-floor) ----------------------------------------------------------------


class StageClock(dict):
    """CPU seconds of the numpy floor's stages, added up over its calls (``with clock("name"):``)."""

    def __call__(self, name: str) -> _Stage:
        return _Stage(self, name)


class _Stage:
    def __init__(self, clock: StageClock, name: str) -> None:
        self.clock, self.name = clock, name

    def __enter__(self) -> None:
        self.started = time.process_time()

    def __exit__(self, *_) -> None:
        self.clock[self.name] = self.clock.get(self.name, 0.0) + time.process_time() - self.started


@dataclass(frozen=True)
class GridLayout:
    """A batch whose rows are a point-major grid: point k's rows are ``k * J .. k * J + J - 1``,
    images 0 .. J - 1 in order (every point seen by every image once), as :func:`rpc_block` makes them.

    The numpy floor's arrays are then (J, points) without gathers: a numpy design could take this
    fast path for such input and the general one otherwise; the floor only has the fast one."""

    n_images: int


def grid_layout(batch: BatchObservations) -> GridLayout:
    """The :class:`GridLayout` of `batch`.

    Raises
    ------
    InputError
        Rows not a point-major grid of every image.
    """
    j, n = len(batch.sensors), batch.n_points
    if len(batch) != j * n or not (np.array_equal(batch.point_index, np.repeat(np.arange(n), j))
                                   and np.array_equal(batch.image_index, np.tile(np.arange(j), n))):
        raise InputError("the numpy floor needs every point seen by every image, rows grouped by point, images in order")
    return GridLayout(j)


def _ecef_numpy(lon, lat, h, semi_major: float, e2: float):
    """Geodetic (lon, lat in degrees, h; arrays) -> ECEF and the sines and cosines of lon, lat:
    :func:`geodetic_to_ecef_point` (PROJ's closed form) as numpy passes."""
    lon, lat = np.radians(lon), np.radians(lat)
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    prime = semi_major / np.sqrt(1.0 - e2 * sp * sp)
    ph = (prime + h) * cp
    return ph * cl, ph * sl, (prime * (1.0 - e2) + h) * sp, sl, cl, sp, cp


def _rotation_numpy(sl, cl, sp, cp) -> NDArray[np.float64]:
    """ENU rows in ECEF (3, 3, n): :func:`enu_rotation_point` as arrays, entry [i, j] over the points."""
    r = np.empty((3, 3, len(sl)))
    r[0, 0], r[0, 1], r[0, 2] = -sl, cl, 0.0
    r[1, 0], r[1, 1], r[1, 2] = -sp * cl, -sp * sl, cp
    r[2, 0], r[2, 1], r[2, 2] = cp * cl, cp * sl, sp
    return r


def _cholesky_numpy(n00, n01, n02, n11, n12, n22):
    """The lower Cholesky factor (l00, l10, l20, l11, l21, l22) of symmetric 3x3 matrices given by
    their six entries (arrays): ``closed_form._cholesky_3x3`` without the (n, 3, 3) arrays and tests."""
    l00 = np.sqrt(n00)
    l10 = n01 / l00
    l20 = n02 / l00
    l11 = np.sqrt(n11 - l10 * l10)
    l21 = (n12 - l20 * l10) / l11
    l22 = np.sqrt(n22 - l20 * l20 - l21 * l21)
    return l00, l10, l20, l11, l21, l22


def _cholesky_solve_numpy(lower, b0, b1, b2):
    """x with L L' x = b (arrays): ``closed_form.solve_3x3``'s substitutions."""
    l00, l10, l20, l11, l21, l22 = lower
    y0 = b0 / l00
    y1 = (b1 - l10 * y0) / l11
    y2 = (b2 - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return x0, x1, x2


class _NumpyFloorChunk:
    """The numpy floor of one chunk of a :class:`GridLayout` batch (see :func:`geoposition_numpy_floor`)."""

    def __init__(self, rpcs, tables: RPCTables, measurements, covariances, geodesy: str, clock: StageClock,
                 calls: list | None, counts: NDArray[np.int64]):
        self.rpcs, self.tables, self.geodesy, self.clock, self.calls, self.counts = (
            rpcs, tables, geodesy, clock, calls, counts)
        self.a, self.e2 = WGS84.semi_major_m, WGS84.eccentricity_squared
        with clock("setup: rows as (J, n), W's factors"):
            self._rows(measurements, covariances)

    def _rows(self, measurements, covariances) -> None:
        tables, n_images = self.tables, len(self.rpcs)
        # (J, n) views of the grid's rows: image j of every point
        self.measurements = np.ascontiguousarray(measurements.reshape(-1, n_images, 2).transpose(1, 2, 0))  # (J, 2, n)
        self.measurements -= tables.bias[:, :, None]  # x - bias: what the RPC's own image is compared with
        self.n = self.measurements.shape[2]
        c = covariances.reshape(-1, n_images, 2, 2)
        # W^-1 = C_m + A C_p A' with A = I (eq 3), and its lower Cholesky factor, once per row
        c11 = c[:, :, 0, 0].T + tables.parameter_covariance[:, 0, 0, None]
        c21 = c[:, :, 1, 0].T + tables.parameter_covariance[:, 1, 0, None]
        c22 = c[:, :, 1, 1].T + tables.parameter_covariance[:, 1, 1, None]
        l11 = np.sqrt(c11)
        self.l21 = c21 / l11
        self.inv_a = 1.0 / l11
        self.inv_c = 1.0 / np.sqrt(c22 - self.l21 * self.l21)

    def project(self, j: int, ground: NDArray[np.float64], phase: int):
        """``RPCModel.project`` of image j (recorded for the replay when asked)."""
        with self.clock(("start" if phase == 0 else "iteration") + ": RPC evaluations"):
            projection = self.rpcs[j].project(ground)
        if self.calls is not None:
            self.calls.append((self.rpcs[j], ground.copy()))
        self.counts[phase] += len(ground)
        return projection

    # -- the start ----------------------------------------------------------------------------------
    def newton(self, j: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Image-to-ground of image j's rows at the reference height by Newton's method from the
        RPC's offsets (``RPCModel.image_to_ground_many_with_partials``: the first evaluation shared,
        then only the rows still moving): lon, lat (degrees) and the ground partials (n, 2, 3) there."""
        t = self.tables
        h = t.reference_height
        tolerance = 1e-6
        first = self.project(j, np.array([[t.normalisation[j, LON_OFF], t.normalisation[j, LAT_OFF], h]]), 0)
        lon_out, lat_out, partials = np.empty(self.n), np.empty(self.n), np.empty((self.n, 2, 3))
        target0, target1 = self.measurements[j, 0], self.measurements[j, 1]
        image, b = first.image, first.ground_partials
        lon = np.full(self.n, t.normalisation[j, LON_OFF])
        lat = np.full(self.n, t.normalisation[j, LAT_OFF])
        rows = None  # all rows, in order, until some stop
        ground = np.empty((self.n, 3))
        for iteration in range(30):
            if iteration:
                ground[:len(lon), 0], ground[:len(lon), 1], ground[:len(lon), 2] = lon, lat, h
                projection = self.project(j, ground[:len(lon)], 0)
                image, b = projection.image, projection.ground_partials
            with self.clock("start: Newton steps"):
                r0, r1 = target0 - image[:, 0], target1 - image[:, 1]
                moving = (np.abs(r0) >= tolerance) | (np.abs(r1) >= tolerance)
                if not moving.all():
                    done = ~moving
                    if rows is None:
                        rows = np.arange(self.n)
                    stop = rows[done]
                    lon_out[stop], lat_out[stop], partials[stop] = lon[done], lat[done], np.broadcast_to(
                        b, (len(done), 2, 3))[done]
                    if not moving.any():
                        return lon_out, lat_out, partials
                    rows, lon, lat, target0, target1 = rows[moving], lon[moving], lat[moving], target0[moving], target1[moving]
                    r0, r1 = r0[moving], r1[moving]
                    if len(b) > 1:
                        b = b[moving]
                b00, b01, b10, b11 = b[:, 0, 0], b[:, 0, 1], b[:, 1, 0], b[:, 1, 1]
                det = b00 * b11 - b01 * b10  # Cramer's rule, as RPCModel's numpy step
                lon = lon + (b11 * r0 - b01 * r1) / det
                lat = lat + (b00 * r1 - b10 * r0) / det
        raise AssertionError("the floor's inputs reach the image in 30 Newton steps (no failure handling)")

    def start(self):
        """The batch's start: per row the tangent of its ray at the reference height, their
        least-squares intersection (``chunk._ray_intersections``), and the start's ENU frame
        after the batch's round trips (from_geocentric, LocalFrames.at): (origin (3, n), R (3, 3, n))."""
        n_images, n, h = len(self.rpcs), self.n, self.tables.reference_height
        lon, lat = np.empty((n_images, n)), np.empty((n_images, n))
        rate = np.empty((3, n_images, n))
        for j in range(n_images):
            lon[j], lat[j], b = self.newton(j)
            with self.clock("start: tangents and intersection"):
                # the ray's direction, the null vector of B (chunk._ray_ends), per DEFAULT_HALF_SEPARATION_M of height
                b00, b01, b02, b10, b11, b12 = (b[:, 0, 0], b[:, 0, 1], b[:, 0, 2], b[:, 1, 0], b[:, 1, 1], b[:, 1, 2])
                d2 = b00 * b11 - b01 * b10
                scale = DEFAULT_HALF_SEPARATION_M / d2
                rate[0, j] = (b01 * b12 - b02 * b11) * scale
                rate[1, j] = (b02 * b10 - b00 * b12) * scale
                rate[2, j] = d2 * scale
        a, e2 = self.a, self.e2
        if self.geodesy == "frames":
            with self.clock("start: conversions"):
                ecef = to_geocentric(np.stack([lon.ravel(), lat.ravel(), np.full(lon.size, h)], axis=1), GEODETIC,
                                     WGS84).T.reshape(3, n_images, n)
        with self.clock("start: tangents and intersection"):
            if self.geodesy == "frames":
                phi = np.radians(lat)
                sl, cl = np.sin(np.radians(lon)), np.cos(np.radians(lon))
                sp, cp = np.sin(phi), np.cos(phi)
            else:
                x, y, z, sl, cl, sp, cp = _ecef_numpy(lon, lat, h, a, e2)
                ecef = np.stack([x, y, z])
            # d = (dX/d(lon, lat, h)) rate, unit: the derivative of the closed form (chunk._ray_intersections)
            w2 = 1.0 - e2 * sp * sp
            along_parallel = (a / np.sqrt(w2) + h) * cp * np.radians(rate[0])
            along_meridian = (a * (1.0 - e2) / (w2 * np.sqrt(w2)) + h) * np.radians(rate[1])
            d = np.empty((3, n_images, n))
            d[0] = -along_parallel * sl - along_meridian * sp * cl + rate[2] * cp * cl
            d[1] = along_parallel * cl - along_meridian * sp * sl + rate[2] * cp * sl
            d[2] = along_meridian * cp + rate[2] * sp
            d /= np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            origin = ecef[:, 0]  # about the first ray's point
            p = ecef - origin[:, None]
            along = d[0] * p[0] + d[1] * p[1] + d[2] * p[2]
            s = (p - d * along).sum(axis=1)
            dd = np.einsum("ajn,bjn->abn", d, d)
            normal = (np.eye(3)[:, :, None] * n_images) - dd
        with self.clock("start: 3x3 solves"):
            lower = _cholesky_numpy(normal[0, 0], normal[0, 1], normal[0, 2], normal[1, 1], normal[1, 2], normal[2, 2])
            x0, x1, x2 = _cholesky_solve_numpy(lower, s[0], s[1], s[2])
            self.counts[3] += n
        with self.clock("start: conversions"):
            # the intersection to geodetic (from_geocentric), to ECEF (LocalFrames.at), and once more
            # (LocalFrames' construction): the batch's round trips to the frame's origin
            if self.geodesy == "frames":
                frames = LocalFrames.at(from_geocentric(np.stack([origin[0] + x0, origin[1] + x1, origin[2] + x2],
                                                                 axis=1), WGS84, GEODETIC), GEODETIC)
                return np.ascontiguousarray(frames.origin_ecef.T), np.ascontiguousarray(frames.rotation.transpose(1, 2, 0))
            _, lon, lat, h, _, _ = ecef_to_geodetic_arrays(origin[0] + x0, origin[1] + x1, origin[2] + x2, a, e2)
            x, y, z, *_ = _ecef_numpy(np.degrees(lon), np.degrees(lat), h, a, e2)
            _, lon, lat, h, _, _ = ecef_to_geodetic_arrays(x, y, z, a, e2)
            x, y, z, sl, cl, sp, cp = _ecef_numpy(np.degrees(lon), np.degrees(lat), h, a, e2)
            return np.stack([x, y, z]), _rotation_numpy(sl, cl, sp, cp)

    # -- the iteration --------------------------------------------------------------------------------
    def linearise(self, enu: NDArray[np.float64], origin: NDArray[np.float64], rotation: NDArray[np.float64],
                  points: NDArray[np.intp] | None) -> NDArray[np.float64]:
        """The whitened linearisation of the rows of `points` (None: all) at ENU `enu` (3, k) of
        their start frames: (4, 2J, k), [0] L^-1 (g(X) - x), [1:4] L^-1 B by ENU axis, rows 0 .. J - 1
        the sample's whitened row and J .. 2J - 1 the line's (L L' = W^-1, eq 3, 5); B = d(image)/d(lon,
        lat, h) d(lon, lat, h)/d(ENU) (``frames._enu_to_geodetic``'s Jacobian)."""
        a, e2 = self.a, self.e2
        k = enu.shape[1]
        with self.clock("iteration: conversions"):
            if self.geodesy == "frames":  # LocalFrames' numpy route, for frames given as arrays
                local = LocalFrames.__new__(LocalFrames)
                local.body, local.origin_ecef = WGS84, np.ascontiguousarray(origin.T)
                local.rotation = np.ascontiguousarray(rotation.transpose(2, 0, 1))
                ground, jacobian = local.point_and_jacobian(np.ascontiguousarray(enu.T), GEODETIC)
                jacobian = jacobian.transpose(1, 2, 0)
            else:
                ecef = origin + np.einsum("jin,jn->in", rotation, enu)  # X = X0 + R' ENU
                _, lon, lat, h, sp, cp = ecef_to_geodetic_arrays(ecef[0], ecef[1], ecef[2], a, e2)
                ground = np.empty((k, 3))
                ground[:, 0], ground[:, 1], ground[:, 2] = np.degrees(lon), np.degrees(lat), h
                # d(lon, lat, h)/d(ENU) = diag(scales) R(point) R(frame)' (geodetic_jacobian_point)
                sl, cl = np.sin(lon), np.cos(lon)
                w2 = 1.0 - e2 * sp * sp
                east = (180.0 / np.pi) / ((a / np.sqrt(w2) + h) * cp)
                north = (180.0 / np.pi) / (a * (1.0 - e2) / (w2 * np.sqrt(w2)) + h)
                rows = np.empty((3, 3, k))
                rows[0, 0], rows[0, 1], rows[0, 2] = -sl * east, cl * east, 0.0
                rows[1, 0], rows[1, 1], rows[1, 2] = -sp * cl * north, -sp * sl * north, cp * north
                rows[2, 0], rows[2, 1], rows[2, 2] = cp * cl, cp * sl, sp
                jacobian = np.einsum("abn,cbn->acn", rows, rotation)
            self.counts[2] += k
        n_images = len(self.rpcs)
        lin = np.empty((4, 2, n_images, k))
        for j in range(n_images):
            projection = self.project(j, ground, 1)
            with self.clock("iteration: chain rule and whitening"):
                g = projection.ground_partials.reshape(k, 6).T  # (6, k) strided views, row major
                for row in range(2):
                    out = lin[1:, row, j]
                    np.multiply(g[3 * row], jacobian[0], out=out)
                    out += g[3 * row + 1] * jacobian[1]
                    out += g[3 * row + 2] * jacobian[2]
                lin[0, :, j] = projection.image.T
        with self.clock("iteration: chain rule and whitening"):
            measured = self.measurements if points is None else self.measurements[:, :, points]
            l21, inv_a, inv_c = ((self.l21, self.inv_a, self.inv_c) if points is None
                                 else (self.l21[:, points], self.inv_a[:, points], self.inv_c[:, points]))
            lin[0] -= measured.transpose(1, 0, 2)
            lin[:, 0] *= inv_a
            lin[:, 1] -= l21 * lin[:, 0]
            lin[:, 1] *= inv_c
        return lin.reshape(4, 2 * n_images, k)

    def normal_equations(self, lin: NDArray[np.float64]) -> NDArray[np.float64]:
        """The 4 x 4 Gram matrix of the whitened columns per point, (4, 4, k): [0, 0] r'Wr,
        [1:, 0] -B'W f, [1:, 1:] N = B'WB (eq 4)."""
        with self.clock("iteration: normal equations"):
            return np.einsum("aik,bik->abk", lin, lin)

    def step(self, gram: NDArray[np.float64], lin: NDArray[np.float64], step_tolerance: float):
        """The Gauss-Newton step N^-1 B'W f (eq 4, closed-form Cholesky) and whether it is negligible
        (``kernels.gauss_newton_steps``' test: the linearised cost after the step from the rows)."""
        with self.clock("iteration: 3x3 solves"):
            lower = _cholesky_numpy(gram[1, 1], gram[1, 2], gram[1, 3], gram[2, 2], gram[2, 3], gram[3, 3])
            delta = np.stack(_cholesky_solve_numpy(lower, -gram[1, 0], -gram[2, 0], -gram[3, 0]))
            self.counts[3] += delta.shape[1]
        with self.clock("iteration: convergence tests"):
            predicted = lin[0] + lin[1] * delta[0] + lin[2] * delta[1] + lin[3] * delta[2]
            total = np.einsum("ik,ik->k", predicted, predicted)
            length = np.sqrt(np.einsum("ik,ik->k", delta, delta))
            in_sigmas = np.sqrt(np.maximum(0.0, 2.0 * (0.5 * gram[0, 0] - 0.5 * total)))
            return delta, (length <= step_tolerance) | (in_sigmas <= SIGMA_TOLERANCE)

    def solve(self, max_iterations: int, step_tolerance: float):
        """Start, iteration, C^g: (ECEF (n, 3), C^g in the solution's ENU frame (n, 3, 3), iterations)."""
        origin, rotation = self.start()
        n = self.n
        x = np.zeros((3, n))
        iterations = np.zeros(n, dtype=np.intp)
        lin = self.linearise(x, origin, rotation, None)
        gram = self.normal_equations(lin)
        delta, negligible = self.step(gram, lin, step_tolerance)
        points = np.arange(n)  # still iterating, with their step `delta` and its test
        while len(points):
            keep = iterations[points] < max_iterations
            if not keep.all():
                points, delta, negligible = points[keep], delta[:, keep], negligible[keep]
            iterations[points] += 1
            with self.clock("iteration: bookkeeping"):
                if negligible.any():  # not evaluated there: C^g is from the last linearisation
                    x[:, points[negligible]] += delta[:, negligible]
                trial, trial_delta = points[~negligible], delta[:, ~negligible]
                x_trial = x[:, trial]
                error = 0.5 * gram[0, 0, trial]
            accepted, steps, tests = [], [], []
            for _ in range(MAX_HALVINGS):
                if not len(trial):
                    break
                candidate = x_trial + trial_delta
                whole = len(trial) == n
                lin = self.linearise(candidate, origin if whole else origin[:, trial],
                                     rotation if whole else rotation[:, :, trial], None if whole else trial)
                candidate_gram = self.normal_equations(lin)
                with self.clock("iteration: bookkeeping"):
                    accept = 0.5 * candidate_gram[0, 0] <= error * (1.0 + ERROR_NOISE) + ERROR_NOISE
                    if accept.all():
                        taken, lin_taken, gram_taken = trial, lin, candidate_gram
                    else:
                        taken, lin_taken, gram_taken = trial[accept], lin[:, :, accept], candidate_gram[:, :, accept]
                    x[:, taken] = candidate[:, accept]
                    gram[:, :, taken] = gram_taken
                # the accepted points' next step, from the rows in hand (one evaluation per iteration)
                next_delta, next_negligible = self.step(gram_taken, lin_taken, step_tolerance)
                accepted.append(taken), steps.append(next_delta), tests.append(next_negligible)
                with self.clock("iteration: bookkeeping"):
                    rejected = ~accept
                    trial, x_trial, trial_delta, error = (trial[rejected], x_trial[:, rejected],
                                                          0.5 * trial_delta[:, rejected], error[rejected])
            with self.clock("iteration: bookkeeping"):
                if len(accepted) > 1:
                    points = np.concatenate(accepted)
                    order = np.argsort(points)
                    points, delta, negligible = points[order], np.concatenate(steps, axis=1)[:, order], np.concatenate(
                        tests)[order]
                elif accepted:
                    points, delta, negligible = accepted[0], steps[0], tests[0]
                else:
                    points = points[:0]
        with self.clock("C^g"):
            return self.covariances(x, gram, origin, rotation), iterations

    def covariances(self, x, gram, origin, rotation):
        """The solution (ECEF) and C^g = (B'WB)^-1 (eq 6, L^-T L^-1) in the ENU frame at it, M' C^g M
        with M = R_start R_solution'."""
        ecef = origin + np.einsum("jin,jn->in", rotation, x)
        l00, l10, l20, l11, l21, l22 = _cholesky_numpy(gram[1, 1], gram[1, 2], gram[1, 3], gram[2, 2], gram[2, 3],
                                                       gram[3, 3])
        self.counts[3] += self.n
        inverse = np.zeros((3, 3, self.n))  # L^-1, lower
        inverse[0, 0], inverse[1, 1], inverse[2, 2] = 1.0 / l00, 1.0 / l11, 1.0 / l22
        inverse[1, 0] = -l10 * inverse[0, 0] * inverse[1, 1]
        inverse[2, 1] = -l21 * inverse[1, 1] * inverse[2, 2]
        inverse[2, 0] = -(l20 * inverse[0, 0] + l21 * inverse[1, 0]) * inverse[2, 2]
        _, lon, _, _, sp, cp = ecef_to_geodetic_arrays(ecef[0], ecef[1], ecef[2], self.a, self.e2)
        here = _rotation_numpy(np.sin(lon), np.cos(lon), sp, cp)
        m = np.einsum("ikn,jkn->ijn", rotation, here)  # R_start R_solution'
        lm = np.einsum("ikn,kjn->ijn", inverse, m)  # L^-1 M, so that M' C^g M = (L^-1 M)' (L^-1 M)
        covariance = np.einsum("kin,kjn->nij", lm, lm)
        return ecef.T, covariance


def geoposition_numpy_floor(batch: BatchObservations, tables: RPCTables, *, chunk: int = 20_000,
                            geodesy: str = "closed", clock: StageClock | None = None, calls: list | None = None,
                            progress=None, max_iterations: int = 50, step_tolerance: float = 1e-6
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp], NDArray[np.int64]]:
    """The numpy floor: the compiled floor's algorithm (:func:`floor_points`: the batch's start,
    its damped Gauss-Newton iteration in the start's ENU frame, C^g) as vectorised numpy passes over
    the (J, points) arrays of chunks of `chunk` points, evaluating with ``RPCModel.project`` the
    batch's calls (per image, the rows still moving). `geodesy` "closed" converts with numpy forms
    of frames.py's compiled closed forms, "frames" through frames.py's numpy functions (the
    numpy batch's conversions); `clock` adds up the stages' CPU seconds; `calls` records every RPC call
    (model, ground points) for the replay. Returns (ECEF (n, 3), C^g in the solution's ENU frame
    (n, 3, 3), Gauss-Newton iterations, counts as :class:`FloorResult`'s)."""
    layout = grid_layout(batch)
    rpcs = [s.rpc if isinstance(s, BiasedRPCModel) else s for s in batch.sensors]
    clock = StageClock() if clock is None else clock
    n, j = batch.n_points, layout.n_images
    ecef, covariance, iterations = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty(n, dtype=np.intp)
    counts = np.zeros(4, dtype=np.int64)
    with compiled.setting_kept():
        os.environ["GTSAM_MIG_NUMBA"] = "0"  # frames.py's numpy forms, where the floor calls them
        for first in range(0, n, chunk):
            last = min(first + chunk, n)
            solver = _NumpyFloorChunk(rpcs, tables, batch.measurements[first * j:last * j],
                                      batch.measurement_covariances[first * j:last * j], geodesy, clock, calls, counts)
            (ecef[first:last], covariance[first:last]), iterations[first:last] = solver.solve(max_iterations,
                                                                                              step_tolerance)
            if progress:
                progress(last, n, "numpy floor")
    return ecef, covariance, iterations, counts


def seconds_of(function) -> tuple[float, float, object]:
    """(wall seconds, CPU seconds of this process, result) of `function`()."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function()
    return time.perf_counter() - wall, time.process_time() - cpu, result


class _Tally(list):
    """A stand-in for bench_batch's list of recorded calls that keeps only the rows per phase."""

    def __init__(self) -> None:
        super().__init__()
        self.rows = {"start": 0, "iteration": 0}

    def append(self, call) -> None:
        self.rows[call[2]] += len(call[1])


def batch_evaluations(batch: BatchObservations, chunk_size: int) -> dict[str, int]:
    """The batch's RPC evaluations (rows of ``RPCModel.project`` calls) in its start and its
    iteration, counted by bench_batch's recorder in one untimed run."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_batch import recorded_evaluations

    tally = _Tally()
    with recorded_evaluations([s.rpc for s in batch.sensors], tally):
        geoposition_many(batch, chunk_size=chunk_size)
    return tally.rows


def numpy_replay(rpcs: list[RPCModel], by_image: list[NDArray[np.float64]], chunk: int, progress=None) -> None:
    """``RPCModel.project`` over each image's recorded ground points, in calls of `chunk` rows."""
    total, done = sum(len(g) for g in by_image), 0
    for rpc, ground in zip(rpcs, by_image):
        for first in range(0, len(ground), chunk):
            rpc.project(ground[first:first + chunk])
            done += min(chunk, len(ground) - first)
            if progress:
                progress(done, total, "numpy RPC evals")


def compiled_replay(by_image: list[NDArray[np.float64]], tables: RPCTables, progress=None, step: int = 1_000_000
                    ) -> float:
    """:func:`replay_rpc` over each image's recorded ground points, in calls of `step`."""
    total, done, sink = sum(len(g) for g in by_image), 0, 0.0
    for j, ground in enumerate(by_image):
        for first in range(0, len(ground), step):
            last = min(first + step, len(ground))
            sink += replay_rpc(j, ground, tables.coefficients, tables.normalisation, tables.bias, first, last)
            done += last - first
            if progress:
                progress(done, total, "compiled RPC evals")
    return sink


def conversions_replay(recorded: FloorResult, progress=None, step: int = 1_000_000) -> float:
    """:func:`replay_conversions` over all recorded ENU points, in calls of `step`."""
    total, sink = len(recorded.enu_frame), 0.0
    for first in range(0, total, step):
        sink += replay_conversions(recorded.enu_frame, recorded.enu_point, recorded.frame_origin,
                                   recorded.frame_rotation, WGS84.semi_major_m, WGS84.eccentricity_squared, first,
                                   min(first + step, total))
        if progress:
            progress(min(first + step, total), total, "conversions")
    return sink


def agreement(floor: FloorResult, points: NDArray[np.void]) -> tuple[float, float, float, int]:
    """Max |floor - batch| (m) over the points both solved, max |C_floor - C_batch| / max |C_batch|
    per point, the fraction of points with the batch's number of iterations, and how many points
    either did not solve."""
    both = (floor.status == OK) & (points["status"] == "ok")
    moved = np.linalg.norm(floor.ecef[both] - points["point_ecef"][both], axis=1)
    reference = points["covariance_enu"][both]
    scale = np.abs(reference).max(axis=(1, 2))
    relative = np.abs(floor.covariance_enu[both] - reference).max(axis=(1, 2)) / scale
    same = np.mean(floor.iterations[both] == points["iterations"][both])
    return float(moved.max()), float(relative.max()), float(same), int(np.sum(~both))


def _print_times(best: dict[str, tuple[float, float]], what: dict[str, str], width: int):
    """Print the timings' header and each timing (wall, CPU) with what it is, then the ratios' header;
    returns the function that prints one ratio of two timings, CPU and wall, under it."""
    print(f"{'':<34}{'wall s':>9}{'CPU s':>9}   what it is")
    for name, (wall, cpu) in best.items():
        print(f"{name:<34}{wall:>9.3f}{cpu:>9.3f}   {what[name]}")

    def ratio(top: str, bottom: str, label: str) -> None:
        (wall_top, cpu_top), (wall_bottom, cpu_bottom) = best[top], best[bottom]
        print(f"  {label:<{width}}{cpu_top / cpu_bottom:>8.2f}{wall_top / wall_bottom:>8.2f}")

    print(f"\nratios{'':<{width - 4}}{'CPU':>8}{'wall':>8}")
    return ratio


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=100_000, help="ground points (default 100000)")
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each; the fastest counts (default 2)")
    parser.add_argument("--chunk-size", type=int, default=20_000, help="the batch's chunk (points) and the numpy "
                        "replay's calls (rows); default 20000")
    parser.add_argument("--breakdown", action="store_true", help="also time the floor with a stand-in for the RPC "
                        "and its ENU -> geodetic conversions alone")
    parser.add_argument("--numpy", action="store_true", help="also time the batch with its numpy forms")
    parser.add_argument("--numpy-floor", action="store_true", help="also time the numpy floor (the only part run "
                        "without numba)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    if not compiled.available():
        print("numba is not installed: the compiled floor is skipped, the numpy floor runs")
        batch, tables = simulated_block(args)
        numpy_floor_report(batch, tables, args)
        return
    with compiled.setting_kept():
        os.environ["GTSAM_MIG_NUMBA"] = "1"

        batch, tables = simulated_block(args)
        observations = len(batch)

        started = time.perf_counter()
        small = rpc_block(50, args.images, seed=3)[0]  # compiles every loop (or loads it from numba's cache)
        small_tables = rpc_tables(small.sensors)
        warm = geoposition_floor(small, small_tables, counts=geoposition_floor(small, small_tables).counts)
        geoposition_floor(small, small_tables, stand_in=True)
        geoposition_floor(small, small_tables, start_only=True)
        replay_solves(warm.covariance_enu, 10)
        compiled_replay([warm.rpc_ground[warm.rpc_image == j] for j in range(args.images)], small_tables)
        conversions_replay(warm)
        geoposition_many(small)
        print(f"compiled loops (numba {compiled.numba.__version__}) ready in {time.perf_counter() - started:.1f} s")

        def bar() -> ProgressBar:
            return ProgressBar(delay=5.0)

        # One untimed run counts the evaluations, a second records them; the batch's own are counted too.
        counts = geoposition_floor(batch, tables, progress=bar()).counts
        recorded = geoposition_floor(batch, tables, counts=counts, progress=bar())
        rpcs = [s.rpc if isinstance(s, BiasedRPCModel) else s for s in batch.sensors]
        by_image = [recorded.rpc_ground[recorded.rpc_image == j] for j in range(len(rpcs))]  # replayed image by image
        recorded.rpc_image = recorded.rpc_ground = None
        batch_counts = batch_evaluations(batch, args.chunk_size)

        runs = {
            "floor": lambda: geoposition_floor(batch, tables, progress=bar()),
            "compiled RPC evals": lambda: compiled_replay(by_image, tables, bar()),
            "numpy RPC evals": lambda: numpy_replay(rpcs, by_image, args.chunk_size, bar()),
            "batch, compiled loops": lambda: geoposition_many(batch, chunk_size=args.chunk_size, progress=bar()),
        }
        if args.numpy:
            runs["batch, numpy loops"] = lambda: geoposition_many(batch, chunk_size=args.chunk_size, progress=bar())
        if args.breakdown:
            runs["floor, RPC -> stand-in"] = lambda: geoposition_floor(batch, tables, stand_in=True, progress=bar())
            runs["floor, start only"] = lambda: geoposition_floor(batch, tables, start_only=True, progress=bar())
            runs["ENU -> geodetic + Jacobian"] = lambda: conversions_replay(recorded, bar())
            runs["3x3 factorisations + solves"] = lambda: replay_solves(recorded.covariance_enu, int(counts[3]))
        times: dict[str, list] = {name: [] for name in runs}
        results: dict[str, object] = {}
        for _ in range(args.repeats):  # each in turn, so that all see the same load
            for name, run in runs.items():
                os.environ["GTSAM_MIG_NUMBA"] = "0" if name == "batch, numpy loops" else "1"
                wall, cpu, results[name] = seconds_of(run)
                times[name].append((wall, cpu))
    best = {name: np.min(t, axis=0) for name, t in times.items()}  # (wall, CPU), each the fastest

    floor, batch_points = results["floor"], results["batch, compiled loops"].points
    moved, relative, same, unsolved = agreement(floor, batch_points)
    evals = {"start": counts[0] / observations, "iteration": counts[1] / observations}
    print(f"\n{args.points} points x {args.images} images. Times are the fastest of {args.repeats}, in wall seconds "
          f"and CPU seconds of this process (what ratios are taken in: a shared machine's load inflates wall time).")
    what = {
        "floor": "one fused compiled loop: start, iteration, C^g",
        "compiled RPC evals": "the floor's RPC evaluations, same inline function, alone",
        "numpy RPC evals": f"RPCModel.project over the same points, calls of {args.chunk_size} rows",
        "batch, compiled loops": "geoposition_many(), numba kernels (bench_batch's 'batch')",
        "batch, numpy loops": "geoposition_many(), GTSAM_MIG_NUMBA=0",
        "floor, RPC -> stand-in": "the floor with a 12-flop linear stand-in for the RPC",
        "floor, start only": "the floor stopped after the start (rays and their intersection)",
        "3x3 factorisations + solves": "as many Cholesky factorisations and solves as the floor's, alone",
        "ENU -> geodetic + Jacobian": "the floor's ENU -> geodetic conversions and Jacobians alone",
    }
    ratio = _print_times(best, what, width=58)
    ratio("floor", "compiled RPC evals", "floor / compiled RPC evals")
    ratio("floor", "numpy RPC evals", "floor / numpy RPC evals")
    ratio("batch, compiled loops", "floor", "batch (compiled) / floor")
    ratio("batch, compiled loops", "numpy RPC evals", "batch (compiled) / numpy RPC evals (the README's ratio)")
    ratio("batch, compiled loops", "compiled RPC evals", "batch (compiled) / compiled RPC evals")
    if args.numpy:
        ratio("batch, numpy loops", "numpy RPC evals", "batch (numpy) / numpy RPC evals")
    if args.breakdown:
        cpu = best["floor"][1]
        per_eval = best["compiled RPC evals"][1] / (counts[0] + counts[1])  # CPU s per RPC evaluation
        start = best["floor, start only"][1]
        rpc_start, rpc_iteration = per_eval * counts[0], per_eval * counts[1]
        conversions, solves = best["ENU -> geodetic + Jacobian"][1], best["3x3 factorisations + solves"][1]
        rest = cpu - start - rpc_iteration - conversions
        print(f"\nwhere the floor's {cpu:.3f} CPU s go (replayed pieces and differences; % of the floor):")
        for label, value in (
            ("start (floor stopped after it)", start),
            (f"  its RPC evaluations ({counts[0] / observations:.2f} per observation)", rpc_start),
            ("  the rest: Newton steps, tangents, intersections, frames", start - rpc_start),
            ("iteration and C^g (floor - start)", cpu - start),
            (f"  its RPC evaluations ({counts[1] / observations:.2f} per observation)", rpc_iteration),
            (f"  ENU -> geodetic with Jacobians ({counts[2] / args.points:.2f} per point)", conversions),
            ("  the rest: chain rule, whitening, normal equations, tests", rest),
            (f"  of which 3x3 Cholesky + solves ({counts[3] / args.points:.2f} per point)", solves),
        ):
            print(f"  {label:<64}{value:>8.3f} s{100 * value / cpu:>6.0f}%")
        stand_in, stand_in_counts = best["floor, RPC -> stand-in"][1], results["floor, RPC -> stand-in"].counts
        print(f"the floor with the stand-in: {stand_in:.3f} CPU s ({100 * stand_in / cpu:.0f}% of the floor) for "
              f"{(stand_in_counts[0] + stand_in_counts[1]) / observations:.2f} evaluations per observation (the floor: "
              f"{(counts[0] + counts[1]) / observations:.2f}): bookkeeping {1e9 * stand_in / (stand_in_counts[0] + stand_in_counts[1]):.0f} ns "
              f"per evaluation, against {1e9 * (cpu - rpc_start - rpc_iteration) / (counts[0] + counts[1]):.0f} ns as "
              f"(floor - its evaluations) and {1e9 * per_eval:.0f} ns per RPC evaluation")
    print(f"\nevaluations per observation (point x image): floor start {evals['start']:.2f}, iteration "
          f"{evals['iteration']:.2f}; batch start {batch_counts['start'] / observations:.2f}, iteration "
          f"{batch_counts['iteration'] / observations:.2f}; ENU -> geodetic conversions per point "
          f"{counts[2] / args.points:.2f}")
    print(f"floor vs batch: points within {moved:.1e} m, covariances within {relative:.1e} relative (of each point's "
          f"largest entry), the same iterations for {100 * same:.2f}% of points, {unsolved} not solved by either; "
          f"load average {os.getloadavg()[0]:.2f} at the end")
    if args.numpy_floor:
        del recorded, by_image, results
        numpy_floor_report(batch, tables, args)


def simulated_block(args) -> tuple[BatchObservations, RPCTables]:
    """bench_batch's block (:func:`rpc_block`, seed 1) and its :class:`RPCTables`."""
    started = time.perf_counter()
    batch, _ = rpc_block(args.points, args.images, seed=1)
    print(f"block: {args.points} points x {args.images} images ({len(batch)} observations), simulated in "
          f"{time.perf_counter() - started:.1f} s; load average {os.getloadavg()[0]:.2f} at the start")
    return batch, rpc_tables(batch.sensors)


def replay_calls(calls: list) -> None:
    """``RPCModel.project`` of each recorded call (model, ground points), call by call (bench_batch's replay)."""
    for rpc, ground in calls:
        rpc.project(ground)


#: The numpy floor's stages, in the order of its breakdown.
NUMPY_STAGES = {
    "start": ["start: RPC evaluations", "start: Newton steps", "start: tangents and intersection",
              "start: conversions", "start: 3x3 solves"],
    "iteration": ["iteration: RPC evaluations", "iteration: conversions", "iteration: chain rule and whitening",
                  "iteration: normal equations", "iteration: 3x3 solves", "iteration: convergence tests",
                  "iteration: bookkeeping"],
    "other": ["setup: rows as (J, n), W's factors", "C^g"],
}


def numpy_floor_report(batch: BatchObservations, tables: RPCTables, args) -> None:
    """Time the numpy floor (:func:`geoposition_numpy_floor`, with both `geodesy` routes) against its
    RPC evaluations replayed alone and the batch's numpy route, in one process; print the table,
    the ratios, the breakdown and the agreement with the batch."""
    setting = os.environ.get("GTSAM_MIG_NUMBA")
    os.environ["GTSAM_MIG_NUMBA"] = "0"
    small = rpc_block(50, args.images, seed=3)[0]  # the first calls' one-time costs (pyproj's transformers)
    geoposition_numpy_floor(small, rpc_tables(small.sensors), geodesy="frames")
    geoposition_many(small)
    observations = len(batch)
    calls: list = []
    geoposition_numpy_floor(batch, tables, chunk=args.chunk_size, calls=calls)  # untimed: records the evaluations
    recorded = sum(len(g) for _, g in calls)
    clocks: dict[str, list] = {"closed": [], "frames": []}

    def floor(geodesy: str):
        clock = StageClock()
        clocks[geodesy].append(clock)
        return geoposition_numpy_floor(batch, tables, chunk=args.chunk_size, geodesy=geodesy, clock=clock,
                                       progress=ProgressBar(delay=5.0))

    runs = {
        "numpy floor": lambda: floor("closed"),
        "numpy floor, frames.py route": lambda: floor("frames"),
        "numpy RPC evals": lambda: replay_calls(calls),
        "batch, numpy loops": lambda: geoposition_many(batch, chunk_size=args.chunk_size,
                                                       progress=ProgressBar(delay=5.0)),
    }
    times: dict[str, list] = {name: [] for name in runs}
    results: dict[str, object] = {}
    for _ in range(args.repeats):  # each in turn, so that all see the same load
        for name, run in runs.items():
            wall, cpu, results[name] = seconds_of(run)
            times[name].append((wall, cpu))
    if setting is None:
        os.environ.pop("GTSAM_MIG_NUMBA")
    else:
        os.environ["GTSAM_MIG_NUMBA"] = setting
    best = {name: np.min(t, axis=0) for name, t in times.items()}
    print(f"\nthe numpy floor: {args.points} points x {args.images} images, numpy only (GTSAM_MIG_NUMBA=0), chunks of "
          f"{args.chunk_size} points. Times are the fastest of {args.repeats}, wall and CPU seconds of this process.")
    what = {
        "numpy floor": "vectorised numpy: start, iteration, C^g; closed-form conversions",
        "numpy floor, frames.py route": "the same, converting through frames.py's numpy functions",
        "numpy RPC evals": f"the numpy floor's RPCModel.project calls replayed alone ({len(calls)} calls)",
        "batch, numpy loops": "geoposition_many(), GTSAM_MIG_NUMBA=0 (bench_batch's numpy 'batch')",
    }
    ratio = _print_times(best, what, width=66)
    ratio("numpy floor", "numpy RPC evals", "numpy floor / numpy RPC evals (replayed)")
    ratio("numpy floor, frames.py route", "numpy RPC evals", "numpy floor, frames.py route / numpy RPC evals")
    ratio("batch, numpy loops", "numpy RPC evals", "batch (numpy) / numpy RPC evals (the issue's <= 4x)")
    ratio("batch, numpy loops", "numpy floor", "batch (numpy) / numpy floor")
    ratio("batch, numpy loops", "numpy floor, frames.py route", "batch (numpy) / numpy floor, frames.py route")

    cpu = {geodesy: best["numpy floor" if geodesy == "closed" else "numpy floor, frames.py route"][1]
           for geodesy in clocks}
    stages = {geodesy: {name: min(c.get(name, 0.0) for c in found) for name in found[0]}
              for geodesy, found in clocks.items()}  # each stage's fastest over the repeats
    print(f"\nwhere the numpy floor's time goes (CPU s of its stages, the fastest of {args.repeats} each; % of the "
          f"floor's {cpu['closed']:.3f} s and of the frames.py route's {cpu['frames']:.3f} s):")
    print(f"  {'':<46}{'closed forms':>18}{'frames.py route':>20}")
    for names in NUMPY_STAGES.values():
        for name in names:
            values = [stages[g].get(name, 0.0) for g in ("closed", "frames")]
            print(f"  {name:<46}{values[0]:>9.3f} s{100 * values[0] / cpu['closed']:>6.0f}%"
                  f"{values[1]:>11.3f} s{100 * values[1] / cpu['frames']:>6.0f}%")
    for label, names in (("RPC evaluations (inline, both phases)", ["start: RPC evaluations",
                                                                     "iteration: RPC evaluations"]),
                         ("conversions (both phases)", ["start: conversions", "iteration: conversions"]),
                         ("3x3 solves (both phases)", ["start: 3x3 solves", "iteration: 3x3 solves"])):
        values = [sum(stages[g].get(name, 0.0) for name in names) for g in ("closed", "frames")]
        print(f"  {'= ' + label:<46}{values[0]:>9.3f} s{100 * values[0] / cpu['closed']:>6.0f}%"
              f"{values[1]:>11.3f} s{100 * values[1] / cpu['frames']:>6.0f}%")
    values = [cpu[g] - sum(stages[g].values()) for g in ("closed", "frames")]
    print(f"  {'not in a stage (loops, calls, chunk slicing)':<46}{values[0]:>9.3f} s{100 * values[0] / cpu['closed']:>6.0f}%"
          f"{values[1]:>11.3f} s{100 * values[1] / cpu['frames']:>6.0f}%")

    ecef, covariance, iterations, counts = results["numpy floor"]
    points = results["batch, numpy loops"].points
    reference = points["covariance_enu"]
    scale = np.abs(reference).max(axis=(1, 2), keepdims=True)
    print(f"\nevaluations per observation (point x image): numpy floor start {counts[0] / observations:.2f}, iteration "
          f"{counts[1] / observations:.2f} ({recorded} rows recorded); conversions per point "
          f"{counts[2] / args.points:.2f}; 3x3 factorisations per point {counts[3] / args.points:.2f}")
    for name in ("numpy floor", "numpy floor, frames.py route"):
        ecef, covariance, iterations, _ = results[name]
        print(f"{name} vs batch (numpy): points within {np.abs(ecef - points['point_ecef']).max():.1e} m, covariances "
              f"within {(np.abs(covariance - reference) / scale).max():.1e} relative (of each point's largest entry), "
              f"the same iterations for {100 * np.mean(iterations == points['iterations']):.2f}% of points, "
              f"{int(np.sum(points['status'] != 'ok'))} not solved by the batch")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
