"""A second opinion on the compiled floor of batch geopositioning, designed for speed from scratch.

bench_batch_floor.py's compiled floor (one fused numba loop, per point and row, scalar code)
is 1.94x its own RPC evaluations; the README concludes from it that the issue's 2.0x is out of
reach. This script is an independent implementation of the same algorithm -- per row
image-to-ground at the reference height by Newton's method and the tangent ray there, the rays'
least-squares intersection in ECEF (the start); the damped Gauss-Newton iteration in the ENU
frame of the start with the batch's convergence test (|step| <= 1e-6 m or its linearised error
drop <= 1e-6 sigma) and acceptance test; per row W = (C_m + A C_p A')^-1 (eq 3; A = I for
BiasedRPCModel's image offsets); C^g = (B'WB)^-1 at the last linearisation (eq 6), in the ENU
frame at the solution -- laid out for SIMD:

  * blocks of BLOCK = 256 points, every loop over the points of a block (images outer), arrays
    flat as (component, point) at offsets c BLOCK + k known at compile time, one slice per image:
    LLVM vectorises them (2 doubles a vector on this znver5, its cost model's choice) because
    the loops have no calls, no branches, no Python division checks (error_model="numpy") and no
    runtime offsets in their stores (numba's negative-index wraparound makes those scatters);
    the RPC's 200 coefficients are loaded into scalars before each loop (the kernels' source is
    generated from the RPC00B exponent table for that), so nothing aliases the outputs;
  * the RPC00B cubics from the 10 shared monomials of degree <= 2 and the 10 cubic ones, the
    gradients from per-image derivative coefficients (3 c_i folded in once per image);
  * the start's Newton iteration begins at a per-image cubic inverse (normalised lon, lat of
    normalised sample, line at the reference height, fitted once per image to 25 x 25 RPC
    evaluations): one evaluation with partials and one Newton step reach the image point to
    ~1e-9 px; a row whose residual before that step exceeds `start_tolerance` (1e-3 px: then
    the step would not certainly end within 1e-6 px) is not on the fast path; the tangent is
    taken from that evaluation's partials;
  * no trigonometric call anywhere on the fast path (numba has no vectorised sin/atan here): the
    sines and cosines of each row's longitude and latitude by angle addition from the image's
    offsets with Taylor series exact to rounding (|angle| <= 0.05 rad, else off the fast path),
    ECEF -> geodetic by PROJ's ``cart`` formula (Bowring's one step, as the batch) with the
    longitude's and latitude's sines from the point itself and their angles about a reference by
    an arctangent series exact to rounding;
  * ENU <-> geodetic and d(lon, lat, h)/d(ENU) per point, not per row; the chain rule, the
    whitening, the normal equations and their sums fused into the evaluation's loop (no per-row
    store); the linearised error drop of a step as d'B'Wf (= d'Nd), not a pass over the rows;
  * the iteration's usual path (step, accepted trial, converged second step) in lockstep for the
    block; points off it (none in rpc_block's blocks so far; counted and printed) are solved by
    geoposition_many itself, inside the timing.

It times, in CPU seconds of this process (the fastest of --repeats, after a warm-up compile):

  second-opinion floor   the above, inputs to outputs (points in ECEF, C^g in ENU at them);
  its RPC evals          the same generated RPC function (value, image offsets, ground partials
                         per degree and metre, as RPCModel.project returns them) over exactly
                         the floor's evaluation points (recorded in one untimed run), in a
                         compiled loop, per image in blocks of BLOCK points;
  numpy RPC evals        RPCModel.project over the same points, per image in calls of 20,000 rows;
  batch's RPC evals      bench_batch's denominator: geoposition_many's own RPCModel.project calls,
                         recorded and replayed alone call by call (bench_batch.replay);
  batch, compiled loops  geoposition_many(), the numba kernels (bench_batch's 'batch');

and checks its points (within 1e-7 m) and covariances (within 1e-10 relative) against the batch's.
Run:

    python benchmarks/floor_second_opinion.py [--points 100000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_batch import recorded_evaluations, replay, rpc_block, seconds_of

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.geodesy.bodies import WGS84
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

njit = compiled.numba.njit if compiled.available() else None

#: RPC00B's 20 terms as exponents of (L, P, H), in the coefficient order of RPCModel.
EXPONENTS = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (2, 0, 0), (0, 2, 0),
             (0, 0, 2), (1, 1, 1), (3, 0, 0), (1, 2, 0), (1, 0, 2), (2, 1, 0), (0, 3, 0), (0, 1, 2), (2, 0, 1),
             (0, 2, 1), (0, 0, 3)]
#: Per-image constants (columns of `meta`).
(LON_OFF, LON_SCALE, LAT_OFF, LAT_SCALE, H_OFF, H_SCALE, S_OFF, S_SCALE, L_OFF, L_SCALE, BIAS_S, BIAS_L, H_REF,
 SIN_LON, COS_LON, SIN_LAT, COS_LAT, L_SHIFT, P_SHIFT) = range(19)
#: Exponents of (u, v) of the cubic inverse's 10 terms.
INVERSE = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3)]
BLOCK = 256  # points per block of the fused loops (a compile-time constant: the loops' offsets c BLOCK + k
#: are then known to LLVM, which vectorises them without runtime alias checks per row)
SERIES_LIMIT = 0.05  # rad: the Taylor series below are exact to rounding within it
STEP_TOLERANCE = 1e-6  # m, geoposition_many's default
SIGMA_TOLERANCE = 1e-6  # gtsam_mig.estimation.mig.SIGMA_TOLERANCE
ERROR_NOISE = 1e-9  # gtsam_mig.estimation.mig.ERROR_NOISE


def _name(e) -> str:
    return "".join(axis * k for axis, k in zip("LPH", e)) or "ONE"


def _core_source(indent: str) -> list[str]:
    """Source lines evaluating the four cubics v0..v3 and their gradients gq_a (axis a) at
    normalised L, P, H from shared monomials; coefficients c{q}_{i}, d{q}_{a}_{m} in scope."""
    lines = [f"{indent}LP = L * P; LH = L * H; PH = P * H; LL = L * L; PP = P * P; HH = H * H",
             (f"{indent}LPH = LP * H; LLL = LL * L; LPP = L * PP; LHH = L * HH; LLP = LL * P; PPP = PP * P;"
             " PHH = P * HH; LLH = LL * H; PPH = PP * H; HHH = HH * H")]
    for q in range(4):
        terms = [f"c{q}_0"] + [f"c{q}_{i} * {_name(EXPONENTS[i])}" for i in range(1, 20)]
        lines.append(f"{indent}v{q} = " + " + ".join(terms))
        for a in range(3):
            terms = [f"d{q}_{a}_0"] + [f"d{q}_{a}_{m} * {_name(EXPONENTS[m])}" for m in range(1, 10)]
            lines.append(f"{indent}g{q}_{a} = " + " + ".join(terms))
    return lines


def _loads(indent: str) -> list[str]:
    return ([f"{indent}c{q}_{i} = C[j, {q}, {i}]" for q in range(4) for i in range(20)]
            + [f"{indent}d{q}_{a}_{m} = D[j, {q}, {a}, {m}]" for q in range(4) for a in range(3) for m in range(10)])


def _image_source(indent: str) -> list[str]:
    """(x, y) = the RPC's sample and line (no offsets), bxa/bya = d(x, y)/d(normalised axis a)."""
    return [f"{indent}xs = v0 / v1; ys = v2 / v3; kx = s_scale / v1; ky = l_scale / v3",
            f"{indent}x = xs * s_scale + s_off; y = ys * l_scale + l_off",
            *(f"{indent}bx{a} = kx * (g0_{a} - xs * g1_{a}); by{a} = ky * (g2_{a} - ys * g3_{a})" for a in range(3))]


_CONSTANTS = ["s_off = meta[j, 6]; s_scale = meta[j, 7]; l_off = meta[j, 8]; l_scale = meta[j, 9]",
              "bias_s = meta[j, 10]; bias_l = meta[j, 11]"]

_EVALUATE = """
def evaluate_image(C, D, meta, j, ground, first, out, n):
    # image j's RPC at ground[j, :, first:first + n] (lon, lat in degrees, h): (x, y) with the image offsets and
    # d(x, y)/d(lon, lat, h), as RPCModel.project returns them, into out (8, n)
{loads}
{constants}
    lon_off = meta[j, 0]; lon_scale = meta[j, 1]; lat_off = meta[j, 2]; lat_scale = meta[j, 3]
    h_off = meta[j, 4]; h_scale = meta[j, 5]
    for k in range(n):
        L = (ground[j, 0, first + k] - lon_off) / lon_scale; P = (ground[j, 1, first + k] - lat_off) / lat_scale
        H = (ground[j, 2, first + k] - h_off) / h_scale
{core}
{image}
        out[k] = x + bias_s; out[BLOCK + k] = y + bias_l
        out[2 * BLOCK + k] = bx0 / lon_scale; out[3 * BLOCK + k] = bx1 / lat_scale; out[4 * BLOCK + k] = bx2 / h_scale
        out[5 * BLOCK + k] = by0 / lon_scale; out[6 * BLOCK + k] = by1 / lat_scale; out[7 * BLOCK + k] = by2 / h_scale
"""

_START = """
def start_image(C, D, Q, meta, j, rows, rays, n, tolerance, semi_major, e2, limit):
    # the start's rows of image j over a block: the cubic inverse's guess, one RPC evaluation
    # with partials, one Newton step, the tangent ray there (ECEF point, unit direction) and a
    # flag (<= 1: on the fast path) into rays (9, n): x, y, z, u0, u1, u2, flag, guess L, P
{loads}
{constants}
    q = Q[j]
    lon_scale = meta[j, 1]; lat_scale = meta[j, 3]; h_scale = meta[j, 5]; H = meta[j, 12]
    s_lon = meta[j, 13]; c_lon = meta[j, 14]; s_lat = meta[j, 15]; c_lat = meta[j, 16]
    href = meta[j, 4] + H * h_scale
    q00 = q[0, 0]; q01 = q[0, 1]; q02 = q[0, 2]; q03 = q[0, 3]; q04 = q[0, 4]; q05 = q[0, 5]; q06 = q[0, 6]
    q07 = q[0, 7]; q08 = q[0, 8]; q09 = q[0, 9]; q10 = q[1, 0]; q11 = q[1, 1]; q12 = q[1, 2]; q13 = q[1, 3]
    q14 = q[1, 4]; q15 = q[1, 5]; q16 = q[1, 6]; q17 = q[1, 7]; q18 = q[1, 8]; q19 = q[1, 9]
    one_e2 = 1.0 - e2
    to_rad = np.pi / 180.0
    for k in range(n):
        t0 = rows[k] - bias_s; t1 = rows[BLOCK + k] - bias_l
        u = (t0 - s_off) / s_scale; v = (t1 - l_off) / l_scale
        uu = u * u; uv = u * v; vv = v * v
        L = q00 + q01 * u + q02 * v + q03 * uu + q04 * uv + q05 * vv + q06 * uu * u + q07 * uu * v + q08 * u * vv + q09 * vv * v
        P = q10 + q11 * u + q12 * v + q13 * uu + q14 * uv + q15 * vv + q16 * uu * u + q17 * uu * v + q18 * u * vv + q19 * vv * v
        rays[7 * BLOCK + k] = L; rays[8 * BLOCK + k] = P
{core}
{image}
        r0 = t0 - x; r1 = t1 - y
        det = bx0 * by1 - bx1 * by0
        L = L + (by1 * r0 - bx1 * r1) / det
        P = P + (bx0 * r1 - by0 * r0) / det
        # the ray's direction (degrees, degrees, metres): the null vector of the partials
        e0 = bx0 / lon_scale; e1 = bx1 / lat_scale; e2_ = bx2 / h_scale
        f0 = by0 / lon_scale; f1 = by1 / lat_scale; f2 = by2 / h_scale
        rate0 = (e1 * f2 - e2_ * f1) * to_rad; rate1 = (e2_ * f0 - e0 * f2) * to_rad; rate2 = e0 * f1 - e1 * f0
        dl = L * lon_scale * to_rad; dp = P * lat_scale * to_rad
        sl_, cl_ = small_sin_cos(dl)
        sp_, cp_ = small_sin_cos(dp)
        sl = s_lon * cl_ + c_lon * sl_; cl = c_lon * cl_ - s_lon * sl_
        sp = s_lat * cp_ + c_lat * sp_; cp = c_lat * cp_ - s_lat * sp_
        w2 = 1.0 - e2 * sp * sp
        prime = semi_major / np.sqrt(w2)
        rays[k] = (prime + href) * cp * cl; rays[BLOCK + k] = (prime + href) * cp * sl
        rays[2 * BLOCK + k] = (prime * one_e2 + href) * sp
        along_parallel = (prime + href) * cp * rate0
        along_meridian = (semi_major * one_e2 / (w2 * np.sqrt(w2)) + href) * rate1
        a0 = -along_parallel * sl - along_meridian * sp * cl + rate2 * cp * cl
        a1 = along_parallel * cl - along_meridian * sp * sl + rate2 * cp * sl
        a2 = along_meridian * cp + rate2 * sp
        norm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        rays[3 * BLOCK + k] = a0 / norm; rays[4 * BLOCK + k] = a1 / norm; rays[5 * BLOCK + k] = a2 / norm
        rays[6 * BLOCK + k] = max(max(abs(r0), abs(r1)) / tolerance, max(abs(dl), abs(dp)) / limit)
"""

_LINEARISE = """
def linearise_image(C, D, meta, j, point, rows, sums, n):
    # image j's rows of a block at the points' geodetic coordinates and d(lon, lat, h)/d(ENU)
    # (point (12, n): lon - lon_ref, lat - lat_ref in degrees, h, the Jacobian row major): the
    # RPC, B = partials x Jacobian, the whitened residual and B, added into the normal
    # equations' sums (10, n): N00 N01 N02 N11 N12 N22, B'Wf's negative (3), f'Wf
{loads}
{constants}
    lon_scale = meta[j, 1]; lat_scale = meta[j, 3]; h_off = meta[j, 4]; h_scale = meta[j, 5]
    l_shift = meta[j, 17]; p_shift = meta[j, 18]
    i_lon = 1.0 / lon_scale; i_lat = 1.0 / lat_scale; i_h = 1.0 / h_scale
    for k in range(n):
        L = (point[k] - l_shift) * i_lon; P = (point[BLOCK + k] - p_shift) * i_lat; H = (point[2 * BLOCK + k] - h_off) * i_h
{core}
{image}
        r0 = x + bias_s - rows[k]; r1 = y + bias_l - rows[BLOCK + k]
        gx0 = bx0 * i_lon; gx1 = bx1 * i_lat; gx2 = bx2 * i_h
        gy0 = by0 * i_lon; gy1 = by1 * i_lat; gy2 = by2 * i_h
        b0 = gx0 * point[3 * BLOCK + k] + gx1 * point[6 * BLOCK + k] + gx2 * point[9 * BLOCK + k]
        b1 = gx0 * point[4 * BLOCK + k] + gx1 * point[7 * BLOCK + k] + gx2 * point[10 * BLOCK + k]
        b2 = gx0 * point[5 * BLOCK + k] + gx1 * point[8 * BLOCK + k] + gx2 * point[11 * BLOCK + k]
        b3 = gy0 * point[3 * BLOCK + k] + gy1 * point[6 * BLOCK + k] + gy2 * point[9 * BLOCK + k]
        b4 = gy0 * point[4 * BLOCK + k] + gy1 * point[7 * BLOCK + k] + gy2 * point[10 * BLOCK + k]
        b5 = gy0 * point[5 * BLOCK + k] + gy1 * point[8 * BLOCK + k] + gy2 * point[11 * BLOCK + k]
        i11 = rows[2 * BLOCK + k]; l21 = rows[3 * BLOCK + k]; i22 = rows[4 * BLOCK + k]
        w0 = r0 * i11; w1 = (r1 - l21 * w0) * i22
        t0 = b0 * i11; t1 = b1 * i11; t2 = b2 * i11
        s0 = (b3 - l21 * t0) * i22; s1 = (b4 - l21 * t1) * i22; s2 = (b5 - l21 * t2) * i22
        sums[k] += t0 * t0 + s0 * s0
        sums[BLOCK + k] += t0 * t1 + s0 * s1
        sums[2 * BLOCK + k] += t0 * t2 + s0 * s2
        sums[3 * BLOCK + k] += t1 * t1 + s1 * s1
        sums[4 * BLOCK + k] += t1 * t2 + s1 * s2
        sums[5 * BLOCK + k] += t2 * t2 + s2 * s2
        sums[6 * BLOCK + k] -= t0 * w0 + s0 * w1
        sums[7 * BLOCK + k] -= t1 * w0 + s1 * w1
        sums[8 * BLOCK + k] -= t2 * w0 + s2 * w1
        sums[9 * BLOCK + k] += w0 * w0 + w1 * w1
"""


def _generated_kernels(namespace: dict) -> ModuleType:
    """The kernels' source (the templates with the RPC's coefficient loads and cubics inserted)
    written once to a file named by its hash in the temporary directory and imported from there,
    so that numba can cache what calls them (an exec'd function has no file to cache against)."""
    source = "import numpy as np\n\n" + "\n".join(
        template.format(loads="\n".join(_loads("    ")), constants="\n".join("    " + c for c in _CONSTANTS),
                        core="\n".join(_core_source("        ")), image="\n".join(_image_source("        ")))
        for template in (_EVALUATE, _START, _LINEARISE))
    folder = Path(tempfile.gettempdir()) / "gtsam_mig_floor_second_opinion"
    folder.mkdir(exist_ok=True)
    path = folder / f"kernels_{hashlib.sha1(source.encode()).hexdigest()[:16]}.py"
    if not path.exists():
        scratch = path.with_suffix(f".{os.getpid()}.tmp")
        scratch.write_text(source)
        scratch.replace(path)  # atomic: a concurrent run sees the whole file or none
    spec = importlib.util.spec_from_file_location(f"floor_second_opinion_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    vars(module).update(namespace)
    for name in ("evaluate_image", "start_image", "linearise_image"):
        setattr(module, name, njit(inline="always", error_model="numpy")(getattr(module, name)))
    return module


@dataclass(frozen=True)
class Tables:
    """The block's RPC images as arrays: cubics' coefficients C (J, 4, 20), their gradients'
    over the degree-<=2 monomials D (J, 4, 3, 10), the cubic inverses Q (J, 2, 10), per-image
    constants `meta` (J, 19; columns LON_OFF ..), A C_p A' = C_p (J, 2, 2), and the longitude,
    latitude reference (degrees) the iteration's geodetic coordinates are taken about."""

    C: NDArray[np.float64]
    D: NDArray[np.float64]
    Q: NDArray[np.float64]
    meta: NDArray[np.float64]
    parameter_covariance: NDArray[np.float64]
    reference: tuple[float, float]


def tables_of(sensors) -> Tables:
    """:class:`Tables` of BiasedRPCModel (image offsets) or RPCModel sensors of one reference height.

    Raises
    ------
    InputError
        Another sensor model, affine parameters, or reference heights that differ.
    """
    rpcs, bias, covariance = [], [], []
    for sensor in sensors:
        if isinstance(sensor, BiasedRPCModel) and not sensor.affine:
            rpcs.append(sensor.rpc)
            bias.append(np.asarray(sensor.parameters, dtype=float)[:2])
            covariance.append(sensor.parameter_covariance)
        elif isinstance(sensor, RPCModel):
            rpcs.append(sensor)
            bias.append(np.zeros(2))
            covariance.append(np.zeros((2, 2)))
        else:
            raise InputError(f"the second-opinion floor evaluates RPC images with image offsets, got {sensor!r}")
    heights = {float(s.reference_height) for s in sensors}
    if len(heights) != 1:
        raise InputError(f"the second-opinion floor needs one reference height, got {sorted(heights)}")
    href = heights.pop()
    J = len(rpcs)
    C = np.empty((J, 4, 20))
    D = np.zeros((J, 4, 3, 10))
    index = {e: m for m, e in enumerate(EXPONENTS[:10])}
    Q = np.empty((J, 2, 10))
    meta = np.empty((J, 19))
    lon_ref, lat_ref = rpcs[0].coefficients.lon_offset, rpcs[0].coefficients.lat_offset
    for j, rpc in enumerate(rpcs):
        c = rpc.coefficients
        C[j] = np.stack([c.samp_num, c.samp_den, c.line_num, c.line_den])
        for i, e in enumerate(EXPONENTS):
            for a in range(3):
                if e[a]:
                    lower = list(e)
                    lower[a] -= 1
                    D[j, :, a, index[tuple(lower)]] += e[a] * C[j, :, i]
        meta[j, :12] = [c.lon_offset, c.lon_scale, c.lat_offset, c.lat_scale, c.height_offset, c.height_scale,
                        c.samp_offset, c.samp_scale, c.line_offset, c.line_scale, *bias[j]]
        meta[j, H_REF] = (href - c.height_offset) / c.height_scale
        lon, lat = np.radians(c.lon_offset), np.radians(c.lat_offset)
        meta[j, SIN_LON:COS_LAT + 1] = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
        meta[j, L_SHIFT], meta[j, P_SHIFT] = c.lon_offset - lon_ref, c.lat_offset - lat_ref
        # the cubic inverse at the reference height: normalised (L, P) of normalised (sample, line)
        grid = np.linspace(-1.0, 1.0, 25)
        gl, gp = (a.ravel() for a in np.meshgrid(grid, grid))
        image = rpc.ground_to_image(np.column_stack([c.lon_offset + gl * c.lon_scale, c.lat_offset + gp * c.lat_scale,
                                                     np.full(gl.shape, href)]))
        u, v = (image[:, 0] - c.samp_offset) / c.samp_scale, (image[:, 1] - c.line_offset) / c.line_scale
        design = np.column_stack([u**a * v**b for a, b in INVERSE])
        Q[j] = np.linalg.lstsq(design, np.column_stack([gl, gp]), rcond=None)[0].T
    return Tables(C, D, Q, meta, np.array(covariance), (lon_ref, lat_ref))


if njit is not None:

    @njit(inline="always", error_model="numpy")
    def small_sin_cos(d):
        """sin d, cos d by Taylor series, exact to rounding for |d| <= SERIES_LIMIT (the next
        terms are below 1e-20 relative there)."""
        d2 = d * d
        s = d * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0 * (1.0 - d2 / 42.0 * (1.0 - d2 / 72.0))))
        c = 1.0 - d2 / 2.0 * (1.0 - d2 / 12.0 * (1.0 - d2 / 30.0 * (1.0 - d2 / 56.0 * (1.0 - d2 / 90.0))))
        return s, c

    @njit(inline="always", error_model="numpy")
    def small_atan(t):
        """arctan t by its series to t^15, exact to rounding for |t| <= SERIES_LIMIT."""
        t2 = t * t
        return t * (1.0 - t2 * (1.0 / 3.0 - t2 * (1.0 / 5.0 - t2 * (1.0 / 7.0 - t2 * (1.0 / 9.0 - t2 * (
            1.0 / 11.0 - t2 * (1.0 / 13.0 - t2 / 15.0)))))))

    @njit(inline="always", error_model="numpy")
    def geodetic_of(x, y, z, semi_major, e2):
        """ECEF -> (sin lon, cos lon, sin lat, cos lat, h): PROJ's cart formula (Bowring's one
        step), the batch's; no angle."""
        b_over_a = np.sqrt(1.0 - e2)
        xa, ya, za = x / semi_major, y / semi_major, z / semi_major
        pa = np.sqrt(xa * xa + ya * ya)
        pb = pa * b_over_a
        norm = np.sqrt(za * za + pb * pb)
        c, s = pb / norm, za / norm
        y_phi = za + e2 / (1.0 - e2) * b_over_a * s * s * s
        x_phi = pa - e2 * c * c * c
        norm_phi = np.sqrt(y_phi * y_phi + x_phi * x_phi)
        cp, sp = x_phi / norm_phi, y_phi / norm_phi
        h = semi_major * pa / cp - semi_major / np.sqrt(1.0 - e2 * sp * sp)
        return ya / pa, xa / pa, sp, cp, h

    @njit(inline="always", error_model="numpy")
    def solve_3x3(n00, n01, n02, n11, n12, n22, g0, g1, g2):
        """N^-1 (6, symmetric) and N^-1 g by the adjugate (N symmetric positive definite, 3x3)."""
        a00 = n11 * n22 - n12 * n12
        a01 = n02 * n12 - n01 * n22
        a02 = n01 * n12 - n02 * n11
        det = n00 * a00 + n01 * a01 + n02 * a02
        i = 1.0 / det
        c00, c01, c02 = a00 * i, a01 * i, a02 * i
        c11, c12, c22 = (n00 * n22 - n02 * n02) * i, (n01 * n02 - n00 * n12) * i, (n00 * n11 - n01 * n01) * i
        return (c00, c01, c02, c11, c12, c22, c00 * g0 + c01 * g1 + c02 * g2, c01 * g0 + c11 * g1 + c12 * g2,
                c02 * g0 + c12 * g1 + c22 * g2)

    _kernels = _generated_kernels({"small_sin_cos": small_sin_cos, "BLOCK": BLOCK})
    evaluate_image, start_image, linearise_image = _kernels.evaluate_image, _kernels.start_image, _kernels.linearise_image

    @njit(error_model="numpy", cache=True)
    def rows_of(measurements, covariances, parameter_covariance, J, first, n, rows):
        """A block's rows (grid rows (first + k) J + j) as rows[(5 j + c) BLOCK + k]: the
        measurement (c = 0, 1) and 1/l11, l21, 1/l22 of L L' = W^-1 = C_m + A C_p A' (c = 2, 3, 4)."""
        for j in range(J):
            p00, p10, p11 = parameter_covariance[j, 0, 0], parameter_covariance[j, 1, 0], parameter_covariance[j, 1, 1]
            row = rows[5 * j * BLOCK:5 * (j + 1) * BLOCK]
            for k in range(n):
                q = (first + k) * J + j
                l11 = np.sqrt(covariances[q, 0, 0] + p00)
                l21 = (covariances[q, 1, 0] + p10) / l11
                row[k] = measurements[q, 0]
                row[BLOCK + k] = measurements[q, 1]
                row[2 * BLOCK + k] = 1.0 / l11
                row[3 * BLOCK + k] = l21
                row[4 * BLOCK + k] = 1.0 / np.sqrt(covariances[q, 1, 1] + p11 - l21 * l21)

    @njit(inline="always", error_model="numpy")
    def point_at(frame, x0, x1, x2, k, semi_major, e2, s_ref, c_ref, sp_ref, cp_ref, point):
        """ENU (x0, x1, x2) of point k's start frame (frame[c BLOCK + k]: origin, east, north, up
        in ECEF) to lon - lon_ref, lat - lat_ref (degrees), h and d(lon, lat, h)/d(ENU) (row
        major) into point[c BLOCK + k]; returns the larger series argument (<= SERIES_LIMIT on
        the fast path)."""
        ex = frame[k] + x0 * frame[3 * BLOCK + k] + x1 * frame[6 * BLOCK + k] + x2 * frame[9 * BLOCK + k]
        ey = frame[BLOCK + k] + x0 * frame[4 * BLOCK + k] + x1 * frame[7 * BLOCK + k] + x2 * frame[10 * BLOCK + k]
        ez = frame[2 * BLOCK + k] + x0 * frame[5 * BLOCK + k] + x1 * frame[8 * BLOCK + k] + x2 * frame[11 * BLOCK + k]
        sl, cl, sp, cp, h = geodetic_of(ex, ey, ez, semi_major, e2)
        tl = (sl * c_ref - cl * s_ref) / (cl * c_ref + sl * s_ref)  # tan(lon - lon_ref)
        tp = (sp * cp_ref - cp * sp_ref) / (cp * cp_ref + sp * sp_ref)
        to_deg = 180.0 / np.pi
        point[k] = small_atan(tl) * to_deg
        point[BLOCK + k] = small_atan(tp) * to_deg
        point[2 * BLOCK + k] = h
        w2 = 1.0 - e2 * sp * sp
        prime = semi_major / np.sqrt(w2)
        east = to_deg / ((prime + h) * cp)
        north = to_deg / (semi_major * (1.0 - e2) / (w2 * np.sqrt(w2)) + h)
        r0, r1 = -sl * east, cl * east  # the point's scaled east, north, up rows (ECEF) ...
        n0, n1, n2 = -sp * cl * north, -sp * sl * north, cp * north
        u0, u1, u2 = cp * cl, cp * sl, sp
        e0, e1 = frame[3 * BLOCK + k], frame[4 * BLOCK + k]  # ... times the frame's axes
        f0, f1, f2 = frame[6 * BLOCK + k], frame[7 * BLOCK + k], frame[8 * BLOCK + k]
        g0, g1, g2 = frame[9 * BLOCK + k], frame[10 * BLOCK + k], frame[11 * BLOCK + k]
        point[3 * BLOCK + k] = r0 * e0 + r1 * e1
        point[4 * BLOCK + k] = r0 * f0 + r1 * f1
        point[5 * BLOCK + k] = r0 * g0 + r1 * g1
        point[6 * BLOCK + k] = n0 * e0 + n1 * e1
        point[7 * BLOCK + k] = n0 * f0 + n1 * f1 + n2 * f2
        point[8 * BLOCK + k] = n0 * g0 + n1 * g1 + n2 * g2
        point[9 * BLOCK + k] = u0 * e0 + u1 * e1
        point[10 * BLOCK + k] = u0 * f0 + u1 * f1 + u2 * f2
        point[11 * BLOCK + k] = u0 * g0 + u1 * g1 + u2 * g2
        return max(abs(tl), abs(tp))

    @njit(inline="always", error_model="numpy")
    def _solve(sums, k, g):
        """N^-1 and N^-1 g of point k's sums (N^-1 B'W f's negative when g, else C^g alone)."""
        if g:
            return solve_3x3(sums[k], sums[BLOCK + k], sums[2 * BLOCK + k], sums[3 * BLOCK + k], sums[4 * BLOCK + k],
                             sums[5 * BLOCK + k], sums[6 * BLOCK + k], sums[7 * BLOCK + k], sums[8 * BLOCK + k])
        return solve_3x3(sums[k], sums[BLOCK + k], sums[2 * BLOCK + k], sums[3 * BLOCK + k], sums[4 * BLOCK + k],
                         sums[5 * BLOCK + k], 0.0, 0.0, 0.0)

    @njit(error_model="numpy", cache=True)
    def linearise_block(C, D, meta, J, n, frame, x, semi_major, e2, ref, rows, point, sums, flags):
        """All rows of a block at the ENU points x[c BLOCK + k] of their start frames: the points'
        geodetic coordinates and Jacobians, then image by image the RPC and the normal equations'
        sums (zeroed first); the series' arguments into flags."""
        for k in range(n):
            flags[k] = max(flags[k], point_at(frame, x[k], x[BLOCK + k], x[2 * BLOCK + k], k, semi_major, e2, ref[0],
                                              ref[1], ref[2], ref[3], point) / SERIES_LIMIT)
        sums[:] = 0.0
        for j in range(J):
            linearise_image(C, D, meta, j, point, rows[5 * j * BLOCK:5 * (j + 1) * BLOCK], sums, n)

    @njit(error_model="numpy", cache=True)
    def floor_points(C, D, Q, meta, measurements, covariances, parameter_covariance, J, n_points, start_tolerance,
                     semi_major, e2, lon_ref, lat_ref, ecef, covariance, iterations, off_path, record, recorded, counts,
                     stages):
        """The second-opinion floor over all points (see the module docstring), BLOCK points at a
        time: ECEF solutions, C^g in ENU at them, iterations, and off_path[k] = True for points not
        on the fast path (their outputs unset). With `record`, every RPC evaluation's (lon, lat,
        h) goes to recorded[j, :, counts[j]] (counts per image). `stages` < 6 stops each block after
        that many of its stages (--breakdown): the rows, their rays, the frames, the first and the
        second linearisation."""
        rows = np.empty(5 * J * BLOCK)
        rays = np.empty(9 * J * BLOCK)
        frame = np.empty(12 * BLOCK)
        point = np.empty(12 * BLOCK)
        sums0 = np.empty(10 * BLOCK)
        sums1 = np.empty(10 * BLOCK)
        x = np.zeros(3 * BLOCK)
        flags = np.empty(BLOCK)
        to_rad = np.pi / 180.0
        ref = np.array([np.sin(lon_ref * to_rad), np.cos(lon_ref * to_rad), np.sin(lat_ref * to_rad),
                        np.cos(lat_ref * to_rad)])
        for first in range(0, n_points, BLOCK):
            n = min(BLOCK, n_points - first)
            rows_of(measurements, covariances, parameter_covariance, J, first, n, rows)
            if stages == 1:
                continue
            # -- the start: per image the rays of the block's rows, then each point's intersection
            for j in range(J):
                start_image(C, D, Q, meta, j, rows[5 * j * BLOCK:5 * (j + 1) * BLOCK], rays[9 * j * BLOCK:9 * (j + 1) * BLOCK],
                            n, start_tolerance, semi_major, e2, SERIES_LIMIT)
            if record:
                for j in range(J):
                    for k in range(n):
                        at = counts[j]
                        recorded[j, 0, at] = meta[j, 0] + rays[(9 * j + 7) * BLOCK + k] * meta[j, 1]
                        recorded[j, 1, at] = meta[j, 2] + rays[(9 * j + 8) * BLOCK + k] * meta[j, 3]
                        recorded[j, 2, at] = meta[j, 4] + meta[j, 12] * meta[j, 5]
                        counts[j] += 1
            if stages == 2:
                continue
            flags[:] = 0.0
            sums0[:] = 0.0
            for j in range(J):  # sum_i (I - u u') and sum_i (I - u u') p_i, p about the first ray's point
                ray = rays[9 * j * BLOCK:9 * (j + 1) * BLOCK]
                for k in range(n):
                    u0, u1, u2 = ray[3 * BLOCK + k], ray[4 * BLOCK + k], ray[5 * BLOCK + k]
                    p0 = ray[k] - rays[k]
                    p1 = ray[BLOCK + k] - rays[BLOCK + k]
                    p2 = ray[2 * BLOCK + k] - rays[2 * BLOCK + k]
                    along = u0 * p0 + u1 * p1 + u2 * p2
                    sums0[k] += 1.0 - u0 * u0
                    sums0[BLOCK + k] -= u0 * u1
                    sums0[2 * BLOCK + k] -= u0 * u2
                    sums0[3 * BLOCK + k] += 1.0 - u1 * u1
                    sums0[4 * BLOCK + k] -= u1 * u2
                    sums0[5 * BLOCK + k] += 1.0 - u2 * u2
                    sums0[6 * BLOCK + k] += p0 - u0 * along
                    sums0[7 * BLOCK + k] += p1 - u1 * along
                    sums0[8 * BLOCK + k] += p2 - u2 * along
                    flags[k] = max(flags[k], ray[6 * BLOCK + k])
            for k in range(n):  # the intersection: the start frame's origin, and its east, north, up axes
                _, _, _, _, _, _, d0, d1, d2 = _solve(sums0, k, True)
                ox, oy, oz = rays[k] + d0, rays[BLOCK + k] + d1, rays[2 * BLOCK + k] + d2
                sl, cl, sp, cp, _ = geodetic_of(ox, oy, oz, semi_major, e2)
                frame[k], frame[BLOCK + k], frame[2 * BLOCK + k] = ox, oy, oz
                frame[3 * BLOCK + k], frame[4 * BLOCK + k], frame[5 * BLOCK + k] = -sl, cl, 0.0
                frame[6 * BLOCK + k], frame[7 * BLOCK + k], frame[8 * BLOCK + k] = -sp * cl, -sp * sl, cp
                frame[9 * BLOCK + k], frame[10 * BLOCK + k], frame[11 * BLOCK + k] = cp * cl, cp * sl, sp
            if stages == 3:
                continue
            # -- Gauss-Newton: the linearisation at the start (x = 0), its step, the trial point's
            x[:] = 0.0
            linearise_block(C, D, meta, J, n, frame, x, semi_major, e2, ref, rows, point, sums0, flags)
            if record:
                _record(point, J, n, lon_ref, lat_ref, recorded, counts)
            if stages == 4:
                continue
            for k in range(n):
                _, _, _, _, _, _, x[k], x[BLOCK + k], x[2 * BLOCK + k] = _solve(sums0, k, True)
            linearise_block(C, D, meta, J, n, frame, x, semi_major, e2, ref, rows, point, sums1, flags)
            if record:
                _record(point, J, n, lon_ref, lat_ref, recorded, counts)
            if stages == 5:
                continue
            # -- the tests, the second step and C^g at the last linearisation, in ENU at the solution:
            # branch-free (selects), so that this loop too runs on vectors
            tolerance2 = SIGMA_TOLERANCE**2
            for k in range(n):
                d0, d1, d2 = x[k], x[BLOCK + k], x[2 * BLOCK + k]
                drop = d0 * sums0[6 * BLOCK + k] + d1 * sums0[7 * BLOCK + k] + d2 * sums0[8 * BLOCK + k]  # d'N d
                first_done = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) <= STEP_TOLERANCE or drop <= tolerance2
                error = 0.5 * sums0[9 * BLOCK + k]
                accepted = 0.5 * sums1[9 * BLOCK + k] <= error * (1.0 + ERROR_NOISE) + ERROR_NOISE
                c00, c01, c02, c11, c12, c22, e0, e1, e2_ = _solve(sums1, k, True)
                drop = e0 * sums1[6 * BLOCK + k] + e1 * sums1[7 * BLOCK + k] + e2_ * sums1[8 * BLOCK + k]
                second_done = np.sqrt(e0 * e0 + e1 * e1 + e2_ * e2_) <= STEP_TOLERANCE or drop <= tolerance2
                # off the fast path: a step to halve, a third iteration, a start not certainly within
                # 1e-6 px or a series beyond its range
                off = not (first_done or (accepted and second_done)) or not flags[k] <= 1.0
                if first_done:  # C^g from the start's linearisation, the point one step from it
                    c00, c01, c02, c11, c12, c22, _, _, _ = _solve(sums0, k, False)
                    e0 = e1 = e2_ = 0.0
                d0, d1, d2 = d0 + e0, d1 + e1, d2 + e2_
                iterations[first + k] = 1 if first_done else 2
                ex = frame[k] + d0 * frame[3 * BLOCK + k] + d1 * frame[6 * BLOCK + k] + d2 * frame[9 * BLOCK + k]
                ey = frame[BLOCK + k] + d0 * frame[4 * BLOCK + k] + d1 * frame[7 * BLOCK + k] + d2 * frame[10 * BLOCK + k]
                ez = frame[2 * BLOCK + k] + d0 * frame[5 * BLOCK + k] + d1 * frame[8 * BLOCK + k] + d2 * frame[11 * BLOCK + k]
                sl, cl, sp, cp, _ = geodetic_of(ex, ey, ez, semi_major, e2)
                # M = R_start R_solution' (M[i, a]: the start's axis i . the solution's axis a); C = M' C^g M
                a0, a1 = frame[3 * BLOCK + k], frame[4 * BLOCK + k]
                b0, b1, b2 = frame[6 * BLOCK + k], frame[7 * BLOCK + k], frame[8 * BLOCK + k]
                g0, g1, g2 = frame[9 * BLOCK + k], frame[10 * BLOCK + k], frame[11 * BLOCK + k]
                n0, n1, n2 = -sp * cl, -sp * sl, cp
                u0, u1, u2 = cp * cl, cp * sl, sp
                m00, m01, m02 = -a0 * sl + a1 * cl, a0 * n0 + a1 * n1, a0 * u0 + a1 * u1
                m10, m11, m12 = -b0 * sl + b1 * cl, b0 * n0 + b1 * n1 + b2 * n2, b0 * u0 + b1 * u1 + b2 * u2
                m20, m21, m22 = -g0 * sl + g1 * cl, g0 * n0 + g1 * n1 + g2 * n2, g0 * u0 + g1 * u1 + g2 * u2
                v00 = c00 * m00 + c01 * m10 + c02 * m20  # C^g M, column by column
                v10 = c01 * m00 + c11 * m10 + c12 * m20
                v20 = c02 * m00 + c12 * m10 + c22 * m20
                v01 = c00 * m01 + c01 * m11 + c02 * m21
                v11 = c01 * m01 + c11 * m11 + c12 * m21
                v21 = c02 * m01 + c12 * m11 + c22 * m21
                v02 = c00 * m02 + c01 * m12 + c02 * m22
                v12 = c01 * m02 + c11 * m12 + c12 * m22
                v22 = c02 * m02 + c12 * m12 + c22 * m22
                q00 = m00 * v00 + m10 * v10 + m20 * v20
                q01 = m00 * v01 + m10 * v11 + m20 * v21
                q02 = m00 * v02 + m10 * v12 + m20 * v22
                q11 = m01 * v01 + m11 * v11 + m21 * v21
                q12 = m01 * v02 + m11 * v12 + m21 * v22
                q22 = m02 * v02 + m12 * v12 + m22 * v22
                p = first + k
                ecef[p, 0], ecef[p, 1], ecef[p, 2] = ex, ey, ez
                out = covariance[p]
                out[0, 0], out[0, 1], out[0, 2] = q00, q01, q02
                out[1, 0], out[1, 1], out[1, 2] = q01, q11, q12
                out[2, 0], out[2, 1], out[2, 2] = q02, q12, q22
                off_path[p] = off or not (np.isfinite(ex + ey + ez) and np.isfinite(q00 + q11 + q22))

    @njit(error_model="numpy", cache=True)
    def evaluate_rows(C, D, meta, j, ground, first, out, n):
        """:func:`evaluate_image` alone (for tests)."""
        evaluate_image(C, D, meta, j, ground, first, out, n)

    @njit(error_model="numpy", cache=True)
    def start_rows(C, D, Q, meta, j, rows, rays, n, semi_major, e2):
        """:func:`start_image` alone on one block (for :func:`start_residuals`)."""
        start_image(C, D, Q, meta, j, rows[5 * j * BLOCK:5 * (j + 1) * BLOCK], rays[9 * j * BLOCK:9 * (j + 1) * BLOCK], n,
                    1e-3, semi_major, e2, SERIES_LIMIT)

    @njit(error_model="numpy", cache=True)
    def _record(point, J, n, lon_ref, lat_ref, recorded, counts):
        """The evaluation points of one linearisation of a block, per image (untimed runs only)."""
        for j in range(J):
            for k in range(n):
                at = counts[j]
                recorded[j, 0, at] = lon_ref + point[k]
                recorded[j, 1, at] = lat_ref + point[BLOCK + k]
                recorded[j, 2, at] = point[2 * BLOCK + k]
                counts[j] += 1

    @njit(error_model="numpy", cache=True)
    def replay_evaluations(C, D, meta, recorded, counts):
        """The recorded evaluations alone through the floor's RPC function (:func:`evaluate_image`),
        per image in blocks of BLOCK points; a checksum of one evaluation per block (the outputs
        themselves are stored, as the floor's are)."""
        out = np.empty(8 * BLOCK)
        total = 0.0
        for j in range(len(counts)):
            for first in range(0, counts[j], BLOCK):
                evaluate_image(C, D, meta, j, recorded, first, out, min(BLOCK, counts[j] - first))
                total += out[0] + out[7 * BLOCK]
        return total


@dataclass
class FloorResult:
    """Per point the solution (ECEF), C^g in ENU at it and the iterations; how many points were
    off the fast path (solved by geoposition_many); RPC evaluations per image on the fast path."""

    ecef: NDArray[np.float64]
    covariance_enu: NDArray[np.float64]
    iterations: NDArray[np.intp]
    off_path: int
    evaluations: NDArray[np.int64]
    recorded: NDArray[np.float64] | None = None


def grid_images(batch: BatchObservations) -> int:
    """The number of images J when every point is seen by every image, rows point-major, images
    in order (rpc_block's layout, the only one the fast path reads).

    Raises
    ------
    InputError
        Another layout.
    """
    J, n = len(batch.sensors), batch.n_points
    if len(batch) != J * n or not (np.array_equal(batch.point_index, np.repeat(np.arange(n), J))
                                   and np.array_equal(batch.image_index, np.tile(np.arange(J), n))):
        raise InputError("the second-opinion floor reads every point seen by every image, rows grouped by point")
    return J


def second_opinion_floor(batch: BatchObservations, *, start_tolerance: float = 1e-3, record: bool = False,
                         stages: int = 6) -> FloorResult:
    """Geoposition every point of `batch` with the second-opinion floor: the tables, the fused
    loops over blocks of BLOCK points, and geoposition_many for the points off the fast path.
    With `record` the evaluation points are kept for the replays (an untimed run)."""
    J = grid_images(batch)
    tables = tables_of(batch.sensors)
    n = batch.n_points
    ecef, covariance = np.empty((n, 3)), np.empty((n, 3, 3))
    iterations, off_path = np.zeros(n, dtype=np.intp), np.zeros(n, dtype=np.bool_)
    counts = np.zeros(J, dtype=np.int64)
    recorded = np.empty((J, 3, 3 * n if record else 0))
    floor_points(tables.C, tables.D, tables.Q, tables.meta, np.ascontiguousarray(batch.measurements, dtype=float),
                 np.ascontiguousarray(batch.measurement_covariances, dtype=float), tables.parameter_covariance, J, n,
                 start_tolerance, WGS84.semi_major_m, WGS84.eccentricity_squared, tables.reference[0],
                 tables.reference[1], ecef, covariance, iterations, off_path, record, recorded, counts, stages)
    if stages < 6:  # a partial run (--breakdown): no answer
        return FloorResult(ecef, covariance, iterations, 0, counts)
    if off_path.any():  # the rare points off the fast path: the batch itself, for the same answer
        rows = np.flatnonzero(np.repeat(off_path, J))
        points = np.flatnonzero(off_path)
        sub = BatchObservations(batch.sensors, np.repeat(np.arange(len(points)), J), batch.image_index[rows],
                                batch.measurements[rows], batch.measurement_covariances[rows])
        solved = geoposition_many(sub).points
        ecef[points], covariance[points] = solved["point_ecef"], solved["covariance_enu"]
        iterations[points] = solved["iterations"]
    return FloorResult(ecef, covariance, iterations, int(off_path.sum()), np.full(J, 3 * n, dtype=np.int64),
                       recorded if record else None)


def start_residuals(batch: BatchObservations) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per row (image, point), the image residual (px, the larger coordinate) at the cubic
    inverse's guess and at the start's image-to-ground point -- one Newton step from the fast
    path's evaluation at the guess -- by RPCModel.project and ground_to_image: the second is what
    the batch's Newton iteration holds below 1e-6 px."""
    J = grid_images(batch)
    t = tables_of(batch.sensors)
    n = batch.n_points
    measurements = np.ascontiguousarray(batch.measurements, dtype=float)
    covariances = np.ascontiguousarray(batch.measurement_covariances, dtype=float)
    worst, guessed = np.empty((J, n)), np.empty((J, n))
    rows, rays = np.empty(5 * J * BLOCK), np.empty(9 * J * BLOCK)
    for first in range(0, n, BLOCK):
        m = min(BLOCK, n - first)
        rows_of(measurements, covariances, t.parameter_covariance, J, first, m, rows)
        for j, sensor in enumerate(batch.sensors):
            rpc = sensor.rpc if isinstance(sensor, BiasedRPCModel) else sensor
            start_rows(t.C, t.D, t.Q, t.meta, j, rows, rays, m, WGS84.semi_major_m, WGS84.eccentricity_squared)
            targets = measurements[(first + np.arange(m)) * J + j] - t.meta[j, BIAS_S:BIAS_L + 1]
            guess = rays[(9 * j + 7) * BLOCK:(9 * j + 9) * BLOCK].reshape(2, BLOCK)[:, :m]
            ground, at_guess = _stepped_ground(rpc, targets, guess[0], guess[1], t.meta[j])
            worst[j, first:first + m] = np.abs(rpc.ground_to_image(ground) - targets).max(axis=1)
            guessed[j, first:first + m] = np.abs(at_guess).max(axis=1)
    return guessed, worst


def _stepped_ground(rpc: RPCModel, targets, L, P, meta) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The start's ground point, one Newton step (RPCModel.project's partials) from the guess
    (L, P), and the image residual at the guess."""
    c = rpc.coefficients
    href = meta[H_OFF] + meta[H_REF] * meta[H_SCALE]
    ground = np.column_stack([c.lon_offset + L * c.lon_scale, c.lat_offset + P * c.lat_scale, np.full(len(L), href)])
    projection = rpc.project(ground)
    residual = targets - projection.image
    step = np.linalg.solve(projection.ground_partials[:, :, :2], residual[:, :, None])[:, :, 0]
    ground[:, :2] += step
    return ground, residual


def agreement(found: FloorResult, points) -> tuple[float, float, bool]:
    """(largest point distance, m; largest covariance difference relative to each matrix's
    largest entry; iterations equal) against geoposition_many's points."""
    moved = float(np.abs(found.ecef - points["point_ecef"]).max())
    reference = points["covariance_enu"]
    scale = np.abs(reference).max(axis=(1, 2), keepdims=True)
    return moved, float((np.abs(found.covariance_enu - reference) / scale).max()), bool(
        np.array_equal(found.iterations, points["iterations"]))


def numpy_replay(rpcs: list[RPCModel], recorded: NDArray[np.float64], chunk: int = 20_000) -> None:
    """RPCModel.project over the floor's recorded evaluation points, per image in calls of `chunk` rows."""
    for j, rpc in enumerate(rpcs):
        ground = np.ascontiguousarray(recorded[j].T)
        for first in range(0, len(ground), chunk):
            rpc.project(ground[first:first + chunk])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each timing; the fastest counts (default 3)")
    parser.add_argument("--breakdown", action="store_true", help="also time the floor stopped after each stage")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    if njit is None:
        raise SystemExit("the second-opinion floor needs numba (pip install gtsam-mig[fast])")
    os.environ["GTSAM_MIG_NUMBA"] = "1"
    load = os.getloadavg()[0]
    batch, _ = rpc_block(args.points, args.images, seed=1)
    rpcs = [s.rpc for s in batch.sensors]
    started = time.perf_counter()
    warm, _ = rpc_block(300, args.images, seed=3)
    second_opinion_floor(warm)
    geoposition_many(warm)
    print(f"block: {args.points} points x {args.images} images; compiled (or loaded) in "
          f"{time.perf_counter() - started:.1f} s; load average {load:.2f} at the start")

    recorded = second_opinion_floor(batch, record=True)
    t = tables_of(batch.sensors)
    counts = np.array([recorded.recorded.shape[2]] * args.images, dtype=np.int64)
    calls: list = []
    with recorded_evaluations(rpcs, calls):
        geoposition_many(batch)
    batch_evaluations = sum(len(g) for _, g, _ in calls)
    best: dict[str, list[float]] = {}

    def timed(label: str, function) -> object:
        wall, cpu, result = seconds_of(function)
        previous = best.get(label)
        if previous is None or cpu < previous[1]:
            best[label] = [wall, cpu]
        return result

    for _ in range(args.repeats):
        found = timed("floor", lambda: second_opinion_floor(batch))
        timed("own", lambda: replay_evaluations(t.C, t.D, t.meta, recorded.recorded, counts))
        timed("numpy", lambda: numpy_replay(rpcs, recorded.recorded))
        timed("batch evals", lambda: replay(calls))
        points = timed("batch", lambda: geoposition_many(batch)).points
        for stages in range(1, 6) if args.breakdown else ():
            timed(f"stages {stages}", partial(second_opinion_floor, batch, stages=stages))
    moved, relative, same_iterations = agreement(found, points)
    guessed, residual = (r.max() for r in start_residuals(batch))
    observations = len(batch)
    own = int(recorded.evaluations.sum())
    what = {
        "floor": "second-opinion floor: start, iteration, C^g (blocks of SIMD loops)",
        "own": "its RPC evaluations alone, the same generated function, compiled loop",
        "numpy": "RPCModel.project over the same points, calls of 20000 rows",
        "batch evals": "the batch's own RPCModel.project calls replayed (bench_batch's denominator)",
        "batch": "geoposition_many(), compiled loops (bench_batch's 'batch')",
    }
    print(f"\n{args.points} points x {args.images} images; CPU seconds of this process (and wall), each the fastest "
          f"of {args.repeats}:")
    print(f"{'':<14}{'wall s':>9}{'CPU s':>9}   what it is")
    for label, text in what.items():
        print(f"{label:<14}{best[label][0]:>9.3f}{best[label][1]:>9.3f}   {text}")
    floor = best["floor"][1]

    def ratio(top: str, bottom: str, text: str) -> None:
        print(f"  {text:<62}{best[top][1] / best[bottom][1]:>7.2f}")

    print("ratios (CPU s):")
    ratio("floor", "own", "floor / its own compiled RPC evals")
    ratio("floor", "numpy", "floor / numpy replay of its evals")
    ratio("floor", "batch evals", "floor / the batch's RPC evals replayed (the issue's denominator)")
    ratio("batch", "batch evals", "batch / the batch's RPC evals replayed (bench_batch's ratio)")
    ratio("batch", "floor", "batch / floor")
    print(f"  {'floor / its own compiled evals had it made the batch ' + format(batch_evaluations / observations, '.2f') + ' per obs':<62}"
          f"{floor / (best['own'][1] * batch_evaluations / own):>7.2f}")
    per_eval = best["own"][1] / own * 1e9
    print(f"RPC evaluations per observation: floor {own / observations:.2f} (start 1, iteration 2), batch "
          f"{batch_evaluations / observations:.2f}; {per_eval:.1f} ns per compiled evaluation, "
          f"{best['numpy'][1] / own * 1e9:.1f} ns per numpy one; floor {floor / observations * 1e9:.1f} ns per "
          f"observation; room under 2.0x the batch's RPC evals: {2 * best['batch evals'][1] - floor:.3f} CPU s")
    print(f"agreement with geoposition_many: points within {moved:.1e} m, covariances within {relative:.1e} relative, "
          f"iterations equal: {same_iterations}; points off the fast path (solved by geoposition_many): "
          f"{found.off_path}; start's image residual at most {guessed:.1e} px at the cubic inverse's guess, "
          f"{residual:.1e} px after its Newton step; load average "
          f"{os.getloadavg()[0]:.2f} at the end")
    if args.breakdown:
        print("\nwhere the floor's time goes (--breakdown: the floor stopped after each stage, fastest of "
              f"{args.repeats}; each row the difference to the row above):")
        labels = ["tables, rows' measurements and whitening", "start: per row cubic guess, 1 RPC eval, Newton step, ray",
                  "start: intersections, frames", "linearisation 1: per point geodetic + Jacobian, per row RPC + sums",
                  "step 1, linearisation 2", "tests, step 2, C^g in ENU at the solution, outputs"]
        before = 0.0
        for stages, label in enumerate(labels, 1):
            now = best[f"stages {stages}"][1] if stages < 6 else floor
            print(f"  {label:<72}{now - before:>8.4f} s{100 * (now - before) / floor:>7.1f}%")
            before = now
    if not (moved <= 1e-7 and relative <= 1e-10):
        raise SystemExit("the second-opinion floor does not get the batch's answer")


if __name__ == "__main__":
    main()
