"""The compiled twin of :func:`gtsam_mig.estimation.hourglass.sweep_many`: one loop over the ray bundles.

:func:`~gtsam_mig.estimation.hourglass.sweep_many` sweeps N bundles in dozens of whole-array numpy passes;
here (numba, see :mod:`gtsam_mig.plumbing.compiled`) each bundle is swept start to finish in registers
and a few scratch rows allocated once: centre, optional rotation, the steep-ray check, the
planes z_+ and z_-, the cut quadratics (eq 14-16) and the quartic d(lambda) (eq 17), the
refusals of ``_check_spread``, the stationary points (the closed-form cubic d'(lambda) = 0 and
its Newton polish), the lowest local minimum (sec 3.4), the second pass on planes near the
waist and the mean of the cut there.

The formulas and their order of evaluation are the numpy route's, and so are the sums: numpy
adds a bundle's rows as the first plus the pairwise sum of the rest, which :func:`_sum`
repeats (exactly up to 129 rays), so the horizontal-plane sweep's moments are numpy's to the
bit. What differs is rounding: numpy's SIMD ``cbrt``, ``arccos`` and ``pow`` against the C
library's (a few ulp, which the Newton polish mostly removes), and for ``rotate=True`` the order
of numpy's 3x3 products (einsum; BLAS with fused multiply-adds). Points agree to ~1e-12
relative. The ``done`` flags differ from numpy's in two ways. Where numpy's verdict rests on rounding --
two minima of d tied at its rounding that lead to different waists (:data:`TIED_MINIMA`) --
the compiled route leaves the bundle to the scalar sweep. And where d' has roots close enough
to merge, which numpy leaves to the scalar sweep, the compiled route merges them as the scalar
route does and settles the bundle when its minimum is a simple root (then the scalar route's
point, to rounding); a minimum at a merged root, or polishing that brings two points together,
it still leaves to the scalar sweep. tests/test_hourglass_compiled.py checks both against
independent facts and the scalar sweep.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.hourglass_tolerances import (
    COINCIDENT_SPREAD_M,
    COPLANAR_SPREAD,
    PARALLEL_SPREAD_RAD,
    REAL_ROOT_TOL,
    REFINE_FRACTION,
)
from gtsam_mig.plumbing import compiled

#: numpy's pairwise-summation block (PW_BLOCKSIZE in its loops): runs up to this long it sums
#: by eight interleaved accumulators, longer ones it splits in halves.
_PAIRWISE_BLOCK = 128
#: Two local minima of d(lambda) closer in d than this fraction of the squared trace of the cut
#: spread (the scale of d's rounding, as in the coplanar check) are tied: which one the numpy
#: route takes is decided by the last bits of its SIMD cube root and arccos, so unless both
#: lead to the same waist (:data:`TIE_AGREEMENT`) the compiled route leaves the bundle to the
#: scalar sweep (done False). Three rays often tie: each cut is a triangle and d, its squared
#: area, vanishes at both heights where the three cuts line up, when there are two.
TIED_MINIMA = 1e-14
#: Tied minima are harmless when the second pass from either lands on the same waist (to this
#: fraction of the plane separation): numpy's first pass computes d near the waist from planes
#: far from it, and its rounding can split one minimum into two a few decimetres apart.
TIE_AGREEMENT = 1e-12


@compiled.jit(inline=True)
def _block_sum(values, column, start, stop):
    """numpy's pairwise sum of ``values[start:stop, column]``, a run of at most
    :data:`_PAIRWISE_BLOCK`: sequential below eight, else eight interleaved accumulators added
    as a tree, then the remainder."""
    n = stop - start
    if n < 8:
        total = -0.0
        for i in range(start, stop):
            total += values[i, column]
        return total
    r0, r1, r2, r3 = (
        values[start, column], values[start + 1, column], values[start + 2, column], values[start + 3, column])
    r4, r5, r6, r7 = (
        values[start + 4, column], values[start + 5, column], values[start + 6, column], values[start + 7, column])
    i = start + 8
    while i < stop - n % 8:
        r0 += values[i, column]
        r1 += values[i + 1, column]
        r2 += values[i + 2, column]
        r3 += values[i + 3, column]
        r4 += values[i + 4, column]
        r5 += values[i + 5, column]
        r6 += values[i + 6, column]
        r7 += values[i + 7, column]
        i += 8
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < stop:
        total += values[i, column]
        i += 1
    return total


@compiled.jit(inline=True)
def _pairwise(values, column, start, stop):
    """numpy's pairwise sum of ``values[start:stop, column]`` for runs of up to a block.

    Longer runs numpy splits in halves recursively; here (bundles of more than 129 rays) the
    blocks' sums are added in sequence, which differs from numpy's order only in rounding: a
    recursive compiled function cannot be cached (numba 0.68 crashes loading it), and a call
    to a helper, even one never taken, slows the whole loop by a third.
    """
    total = -0.0  # numpy's empty sum
    for block in range(start, stop, _PAIRWISE_BLOCK):  # one call site: each inlined copy costs compile time
        part = _block_sum(values, column, block, min(stop, block + _PAIRWISE_BLOCK))
        total = part if block == start else total + part
    return total


@compiled.jit(inline=True)
def _sum(values, column, first, n):
    """``np.add.reduceat``'s sum of ``values[first:first + n, column]``, in its order: the first
    element plus the pairwise sum of the rest."""
    return values[first, column] + _pairwise(values, column, first + 1, first + n)


@compiled.jit(inline=True)
def _maximum(a, b):
    """np.maximum of two floats: NaN if either is NaN (the builtin max may drop it)."""
    return a if (math.isnan(a) or a >= b) else b


@compiled.jit(inline=True)
def _minimum(a, b):
    """np.minimum of two floats: NaN if either is NaN."""
    return a if (math.isnan(a) or a <= b) else b


@compiled.jit
def _horner(x, coefficients):
    """The polynomial with `coefficients` (lowest first) at x, as ``hourglass._horner``."""
    value = coefficients[-1]
    for i in range(len(coefficients) - 2, -1, -1):
        value = coefficients[i] + value * x
    return value


@compiled.jit(inline=True)
def _cut(low, up, i, z):
    """Where ray i (low -> up) meets the plane at height z: x, y."""
    t = (z - low[i, 2]) / (up[i, 2] - low[i, 2])
    return low[i, 0] + t * (up[i, 0] - low[i, 0]), low[i, 1] + t * (up[i, 1] - low[i, 1])


@compiled.jit
def _quartic(low, up, n, top, bottom, cuts, products, moments, quartic):
    """Eq (14)-(17) for the cuts at heights `top` and `bottom`: d0 .. d4 into `quartic`, and
    (c, b, a) of var x and of var y (for the degeneracy checks), as ``hourglass._quartics_many``.

    With v the centred cut at `bottom` and u the centred cut at `top` minus v, the cut at lambda
    is v + lambda u, and the moment of coordinates i, j is the mean of v_i v_j (c), of
    u_i v_j + v_i u_j (b) and of u_i u_j (a): eq (11), regrouped. `cuts` (>= n, 4),
    `products` (>= n, 9) and `moments` (9,) are scratch.
    """
    for i in range(n):
        cuts[i, 0], cuts[i, 1] = _cut(low, up, i, top)
        cuts[i, 2], cuts[i, 3] = _cut(low, up, i, bottom)
    for c in range(4):  # the means of the cuts, in moments[:4] until the moments replace them
        moments[c] = _sum(cuts, c, 0, n) / n
    mean_top_x, mean_top_y, mean_bottom_x, mean_bottom_y = moments[0], moments[1], moments[2], moments[3]
    for i in range(n):
        vx, vy = cuts[i, 2] - mean_bottom_x, cuts[i, 3] - mean_bottom_y
        ux, uy = (cuts[i, 0] - mean_top_x) - vx, (cuts[i, 1] - mean_top_y) - vy
        products[i, 0], products[i, 1], products[i, 2] = vx * vx, ux * vx + vx * ux, ux * ux
        products[i, 3], products[i, 4], products[i, 5] = vy * vy, uy * vy + vy * uy, uy * uy
        products[i, 6], products[i, 7], products[i, 8] = vx * vy, ux * vy + vx * uy, ux * uy
    for c in range(9):
        moments[c] = _sum(products, c, 0, n) / n
    cx, bx, ax, cy, by, ay = moments[0], moments[1], moments[2], moments[3], moments[4], moments[5]
    cxy, bxy, axy = moments[6], moments[7], moments[8]
    quartic[0] = cx * cy - cxy * cxy
    quartic[1] = bx * cy + cx * by - 2 * bxy * cxy
    quartic[2] = ax * cy + bx * by + cx * ay - 2 * axy * cxy - bxy * bxy
    quartic[3] = ax * by + bx * ay - 2 * axy * bxy
    quartic[4] = ax * ay - axy * axy
    return cx, bx, ax, cy, by, ay


@compiled.jit
def _cubic_roots(a, b, c, real, imaginary):
    """Roots of x^3 + a x^2 + b x + c into `real`, `imaginary` (3,), as ``hourglass._cubic_roots``:
    the trigonometric solution when all three are real, Cardano's otherwise."""
    shift = a / 3.0
    p = b - a * shift
    q = c - b * shift + 2.0 * shift**3.0
    discriminant = (q / 2.0) * (q / 2.0) + (p / 3.0) ** 3.0
    if discriminant <= 0:
        radius = 2.0 * math.sqrt(-p / 3.0)
        cosine = 4.0 * q / radius**3.0 if radius > 0 else 0.0
        clipped = -cosine  # np.clip, which keeps NaN
        if clipped < -1.0:
            clipped = -1.0
        elif clipped > 1.0:
            clipped = 1.0
        angle = math.acos(clipped) / 3.0
        for k in range(3):
            real[k] = radius * math.cos(angle - 2.0 * math.pi * k / 3.0) - shift
            imaginary[k] = 0.0
    else:
        root = math.sqrt(discriminant)
        u, v = np.cbrt(-q / 2.0 + root), np.cbrt(-q / 2.0 - root)
        real[0] = u + v - shift
        real[1] = real[2] = -(u + v) / 2.0 - shift
        pair = math.sqrt(3.0) / 2.0 * abs(u - v)
        imaginary[0], imaginary[1], imaginary[2] = 0.0, pair, -pair


@compiled.jit
def _stationary_points(quartic, derivative, second, imaginary, points, merged):
    """The real roots of d'(lambda) into `points` (3,): sorted, NaN-padded, Newton-polished.

    As ``hourglass._stationary_points`` (the scalar route): real roots closer than
    REAL_ROOT_TOL are merged into their mean (flagged in `merged` (3,)), then every point is
    polished. Returns True for the quartics left to the scalar route: a cubic d' whose leading
    coefficient is trimmed (<= 1e-12 of its largest), or points that polishing brought within
    the tolerance of each other. `derivative` (4,), `second` (3,) and `imaginary` (3,) are
    scratch.
    """
    scale = 0.0
    for i in range(4):
        derivative[i] = quartic[i + 1] * (i + 1)
        scale = max(scale, abs(derivative[i]))
        if math.isnan(derivative[i]):
            return True
    for i in range(3):
        second[i] = derivative[i + 1] * (i + 1)
    if not abs(derivative[3]) > 1e-12 * scale:
        return True
    _cubic_roots(derivative[2] / derivative[3], derivative[1] / derivative[3], derivative[0] / derivative[3],
                 points, imaginary)
    for k in range(3):
        merged[k] = False
        if not abs(imaginary[k]) <= REAL_ROOT_TOL * (1 + abs(points[k])):
            points[k] = np.nan
    for k in (1, 2, 1):  # sort three, NaN last
        if points[k - 1] > points[k] or (math.isnan(points[k - 1]) and not math.isnan(points[k])):
            points[k - 1], points[k] = points[k], points[k - 1]
    # Chains of roots each within the tolerance of the previous one become their mean.
    count, total, size, last = 0, 0.0, 0, np.nan
    for k in range(3):
        root = points[k]
        if math.isnan(root):
            break
        if size and root - last <= REAL_ROOT_TOL * (1 + abs(root)):
            total, size = total + root, size + 1
        else:
            if size:
                points[count], merged[count] = total / size, size > 1
                count += 1
            total, size = root, 1
        last = root
    if size:
        points[count], merged[count] = total / size, size > 1
        count += 1
    for k in range(count, 3):
        points[k], merged[k] = np.nan, False
    for k in range(count):
        x = points[k]
        for _ in range(4):
            slope = _horner(x, second)
            if slope == 0:
                break
            value = _horner(x, derivative)
            step = value / slope
            moved = x - step
            if not (abs(step) <= 1e-3 * (1 + abs(x)) and abs(_horner(moved, derivative)) < abs(value)):
                break
            x = moved
        points[k] = x
    for k in range(1, count):  # polishing took a merged chain onto its neighbour: the scalar route's call
        if not points[k] - points[k - 1] > REAL_ROOT_TOL * (1 + abs(points[k])):
            return True
    return False


@compiled.jit
def _is_merged(value, points, merged):
    """Whether the stationary point `value` (one of `points`) is a merged chain of roots."""
    for k in range(3):
        if merged[k] and points[k] == value:
            return True
    return False


@compiled.jit
def _lowest_minimum(quartic, derivative, points, tie):
    """The lowest local minimum of d among the stationary `points` (NaN-padded), NaN if none;
    the other local minimum if it is within `tie` of it in d (or d is NaN at either), else NaN.

    As ``hourglass._global_minima_many``: a minimum is where d' is negative at the probe to its
    left and positive at the one to its right (1 beyond the outer points, midway between
    neighbours); the lowest by d, the first of equals (``np.argmin``). A quartic has at most two.
    """
    count = 0
    while count < 3 and not math.isnan(points[count]):
        count += 1
    if count == 0:
        return np.nan, np.nan
    best, best_value = 0, np.inf
    first, second, first_value, second_value = -1, -1, np.inf, np.inf  # the minima, in order
    left = _horner(points[0] - 1.0, derivative)
    for i in range(count):
        probe = points[i] + 1.0 if i == count - 1 else points[i] + (points[i + 1] - points[i]) / 2
        right = _horner(probe, derivative)
        minimum = left < 0 and right > 0
        value = _horner(points[i], quartic) if minimum else np.inf
        if i == 0 or (not math.isnan(best_value) and (value < best_value or math.isnan(value))):
            best, best_value = i, value
        if minimum and first < 0:
            first, first_value = i, value
        elif minimum:
            second, second_value = i, value
        left = right
    if first < 0:
        return np.nan, np.nan
    if second < 0 or abs(second_value - first_value) > tie:  # NaN compares False: tied
        return points[best], np.nan
    return points[best], points[second if best == first else first]


@compiled.jit
def _rotation_to_vertical(axis, rotation):
    """``hourglass.rotation_to_vertical`` of `axis` (3,) into `rotation` (3, 3), by Rodrigues."""
    norm = math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    d0, d1, d2 = axis[0] / norm, axis[1] / norm, axis[2] / norm
    if d2 < 0:
        d0, d1, d2 = -d0, -d1, -d2
    s = math.sqrt(d1 * d1 + d0 * d0)  # |d x (0, 0, 1)| = |(d1, -d0, 0)|
    if s < 1e-15:
        for i in range(3):
            for j in range(3):
                rotation[i, j] = 1.0 if i == j else 0.0
        return
    k0, k1 = d1 / s, -d0 / s
    skew = ((0.0, 0.0, k1), (0.0, 0.0, -k0), (-k1, k0, 0.0))
    for i in range(3):
        for j in range(3):
            square = skew[i][0] * skew[0][j] + skew[i][1] * skew[1][j] + skew[i][2] * skew[2][j]
            rotation[i, j] = ((1.0 if i == j else 0.0) + s * skew[i][j]) + (1 - d2) * square


@compiled.jit
def _cut_mean(low, up, n, z, cuts):
    """The mean of the cut at height z: the waist's x, y. `cuts` (>= n, >= 2) is scratch."""
    for i in range(n):
        cuts[i, 0], cuts[i, 1] = _cut(low, up, i, z)
    return _sum(cuts, 0, 0, n) / n, _sum(cuts, 1, 0, n) / n


@compiled.jit
def _refine(low, up, n, z_min, near, cuts, products, moments, quartic, derivative, second, imaginary,
            stationary, merged):
    """The second pass, on planes z_min +/- near: the same d(z), better conditioned.

    Returns the refined height (z_min when the pass finds no minimum within 2 near) and False
    where ``sweep_many`` leaves the bundle to the scalar route (see :func:`_stationary_points`;
    no stationary point), where the pass has two tied minima (:data:`TIED_MINIMA`) or where its
    minimum is a merged root (the mean of the closed form's roots, not of the scalar route's).
    """
    cx, bx, ax, cy, by, ay = _quartic(low, up, n, z_min + near, z_min - near, cuts, products, moments, quartic)
    if _stationary_points(quartic, derivative, second, imaginary, stationary, merged):
        return z_min, False
    if math.isnan(stationary[0]):  # no real stationary point
        return z_min, False
    trace = _maximum(cx + cy, ax + bx + cx + ay + by + cy)
    fine_lowest, tied = _lowest_minimum(quartic, derivative, stationary, TIED_MINIMA * trace**2)
    if not math.isnan(tied) or _is_merged(fine_lowest, stationary, merged):
        return z_min, False
    candidate = z_min - near + fine_lowest * 2 * near
    if not math.isnan(fine_lowest) and abs(candidate - z_min) <= 2 * near:
        return candidate, True
    return z_min, True


@compiled.jit
def _sweep_bundles(upper, lower, starts, rotate, points, done):
    """The loop of :func:`sweep_many_compiled`: fills `points` (N, 3) and `done` (N,)."""
    largest = 0
    for k in range(len(starts) - 1):
        largest = max(largest, starts[k + 1] - starts[k])
    up, low = np.empty((largest, 3)), np.empty((largest, 3))
    cuts, products, moments = np.empty((largest, 4)), np.empty((largest, 9)), np.empty(9)
    rotation, centre, axis = np.eye(3), np.empty(3), np.empty(3)
    quartic, derivative, second = np.empty(5), np.empty(4), np.empty(3)
    stationary, imaginary, merged = np.empty(3), np.empty(3), np.zeros(3, dtype=np.bool_)

    for k in range(len(starts) - 1):
        first, n = starts[k], starts[k + 1] - starts[k]
        if n < 3:
            continue
        for j in range(3):
            mean_upper = _sum(upper, j, first, n) / n
            mean_lower = _sum(lower, j, first, n) / n
            centre[j] = 0.5 * (mean_upper + mean_lower)
            axis[j] = mean_upper - mean_lower
        if rotate:
            _rotation_to_vertical(axis, rotation)
        steep = True
        for i in range(n):
            for j in range(3):
                up[i, j], low[i, j] = upper[first + i, j] - centre[j], lower[first + i, j] - centre[j]
            if rotate:
                u0, u1, u2 = up[i, 0], up[i, 1], up[i, 2]
                l0, l1, l2 = low[i, 0], low[i, 1], low[i, 2]
                for j in range(3):
                    up[i, j] = rotation[j, 0] * u0 + rotation[j, 1] * u1 + rotation[j, 2] * u2
                    low[i, j] = rotation[j, 0] * l0 + rotation[j, 1] * l1 + rotation[j, 2] * l2
            dx, dy, rise = up[i, 0] - low[i, 0], up[i, 1] - low[i, 1], up[i, 2] - low[i, 2]
            steep &= abs(rise) > 1e-6 * math.sqrt(dx * dx + dy * dy + rise * rise)
        if not steep:  # a ray (nearly) in a sweep plane
            continue
        z_plus, z_minus = _sum(up, 2, 0, n) / n, _sum(low, 2, 0, n) / n
        if not rotate:  # as sweep(): the upper plane above the lower one
            z_plus, z_minus = _maximum(z_plus, z_minus), _minimum(z_plus, z_minus)
        half = 0.5 * (z_plus - z_minus)

        # First pass: the planes z_+, z_- (eq 14-17), then _check_spread's refusals.
        cx, bx, ax, cy, by, ay = _quartic(low, up, n, z_plus, z_minus, cuts, products, moments, quartic)
        trace_lower, trace_upper = cx + cy, ax + bx + cx + ay + by + cy
        largest_trace = _maximum(trace_lower, trace_upper)
        if not largest_trace > COINCIDENT_SPREAD_M**2:  # coincident rays
            continue
        if not math.sqrt(_maximum(ax + ay, 0.0)) > PARALLEL_SPREAD_RAD * 2 * half:  # parallel rays
            continue
        samples = 0.0  # coplanar rays: d = 0 at every height
        for i in range(7):
            samples = _maximum(samples, abs(_horner(-1.0 + 0.5 * i, quartic)))  # d at linspace(-1, 2, 7)
        if not samples > COPLANAR_SPREAD * largest_trace**2:
            continue
        if _stationary_points(quartic, derivative, second, imaginary, stationary, merged):
            continue
        lowest, tied = _lowest_minimum(quartic, derivative, stationary, TIED_MINIMA * largest_trace**2)
        if math.isnan(lowest) or _is_merged(lowest, stationary, merged) or _is_merged(tied, stationary, merged):
            continue
        z_min, ok = _refine(low, up, n, z_minus + lowest * (z_plus - z_minus), REFINE_FRACTION * half,
                            cuts, products, moments, quartic, derivative, second, imaginary, stationary, merged)
        if not ok:
            continue
        x, y = _cut_mean(low, up, n, z_min, cuts)
        if not math.isnan(tied):  # numpy may take either minimum: the waist must not depend on which
            other_z, ok = _refine(low, up, n, z_minus + tied * (z_plus - z_minus), REFINE_FRACTION * half,
                                  cuts, products, moments, quartic, derivative, second, imaginary, stationary, merged)
            other_x, other_y = _cut_mean(low, up, n, other_z, cuts)
            if not (ok and max(abs(other_x - x), abs(other_y - y), abs(other_z - z_min))
                    <= TIE_AGREEMENT * (z_plus - z_minus)):
                continue
        if rotate:  # back to the bundle's frame: rotation' (x, y, z_min)
            for j in range(3):
                points[k, j] = centre[j] + (rotation[0, j] * x + rotation[1, j] * y + rotation[2, j] * z_min)
        else:
            points[k, 0], points[k, 1], points[k, 2] = centre[0] + x, centre[1] + y, centre[2] + z_min
        done[k] = True


def sweep_many_compiled(
    upper: NDArray[np.float64], lower: NDArray[np.float64], starts: NDArray[np.intp], rotate: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`gtsam_mig.estimation.hourglass.sweep_many` in one compiled loop over the bundles.

    Parameters
    ----------
    upper, lower : (m, 3)
        The rays of all bundles in local metric frames, bundle k in rows ``starts[k]:starts[k+1]``.
    starts : (N + 1,)
        Row offsets of the bundles.
    rotate : bool
        Sweep planes perpendicular to each bundle's mean ray instead of horizontal ones.

    Returns
    -------
    points : (N, 3)
        The waists, in each bundle's frame (NaN where not done).
    done : (N,) bool
        False where :func:`~gtsam_mig.estimation.hourglass.sweep` must decide (a refusal of its degeneracy
        checks, a trimmed derivative, a minimum at merged roots, no minimum, fewer than 3 rays,
        tied minima; see the module docstring).

    Notes
    -----
    Compiled with numba (``pip install gtsam-mig[fast]``), once, then loaded from numba's cache;
    without numba it runs as plain Python, slowly. Callers go through ``sweep_many``, which
    dispatches here when :func:`gtsam_mig.plumbing.compiled.enabled`.
    """
    upper = np.ascontiguousarray(upper, dtype=np.float64)
    lower = np.ascontiguousarray(lower, dtype=np.float64)
    starts = np.ascontiguousarray(starts, dtype=np.int64)
    points = np.full((len(starts) - 1, 3), np.nan)
    done = np.zeros(len(starts) - 1, dtype=np.bool_)
    _sweep_bundles(upper, lower, starts, bool(rotate), points, done)
    return points, done
