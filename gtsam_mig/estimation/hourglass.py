"""Hourglassing: the closed-form plane sweep of Settergren & Merickel (2017), sec 3.

A bundle of rays is cut by horizontal planes; the plane where the cut is least spread (the
waist of the hourglass) gives the height, the mean of the cut the horizontal position.
Horizontal planes (in the local ENU frame at the bundle's centre) are the paper's method and
its authors' code, and the default; ``rotate=True`` first turns the bundle so its mean ray is
vertical (the option of sec 3.2), which on the reference testbed (mean ray tilt 14 deg) moves
the 10-image point by 0.45 m and changes 6 of the 500 degeneracy verdicts at n <= 8 (see the
README). With
the rays given by their points (x_+^i, y_+^i) at z_+ and (x_-^i, y_-^i) at z_-, the cut at
z(lambda) = lambda z_+ + (1 - lambda) z_- has covariance M(lambda) whose entries are quadratics
in lambda (eq 11-16), and the spread d(lambda) = |M(lambda)| is a quartic (eq 17).

No a priori covariance is needed; :mod:`gtsam_mig.estimation.self_projected` turns subsample spread into an
error estimate (eq 18).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.polynomial import polynomial as P
from numpy.typing import NDArray
from pyproj import CRS

from gtsam_mig.estimation.hourglass_tolerances import (
    COINCIDENT_SPREAD_M,
    COPLANAR_SPREAD,
    PARALLEL_SPREAD_RAD,
    REAL_ROOT_TOL,
    REFINE_FRACTION,
)
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import DegenerateGeometryError, TooFewImagesError


@dataclass(frozen=True)
class SpreadQuadratics:
    """Eq (14)-(16): var x(lambda), var y(lambda), cov(x, y)(lambda) as (c, b, a) coefficients.

    Population (1/n) moments of the cuts; the normalisation does not move the minimum.
    """

    var_x: NDArray[np.float64]
    var_y: NDArray[np.float64]
    cov_xy: NDArray[np.float64]

    @classmethod
    def from_cuts(cls, upper: NDArray[np.float64], lower: NDArray[np.float64]) -> SpreadQuadratics:
        """From the cuts (n, 2) at z_+ and z_-.

        With u = cut(z_+) - cut(z_-) and v = cut(z_-), cut(lambda) = v + lambda u, so
        var x(lambda) = var(v_x) + 2 lambda cov(u_x, v_x) + lambda^2 var(u_x): this is eq (11),
        whose lambda (1 - lambda) term carries cov(x_+, x_-) + cov(x_-, x_+), regrouped.
        """
        u = (upper - upper.mean(axis=0)) - (lower - lower.mean(axis=0))
        v = lower - lower.mean(axis=0)
        n = len(upper)

        def quadratic(i: int, j: int) -> NDArray[np.float64]:
            return np.array(
                [v[:, i] @ v[:, j], u[:, i] @ v[:, j] + v[:, i] @ u[:, j], u[:, i] @ u[:, j]]
            ) / n

        return cls(quadratic(0, 0), quadratic(1, 1), quadratic(0, 1))

    def spread(self) -> NDArray[np.float64]:
        """Coefficients (d0 .. d4, lowest first) of d(lambda) = var x var y - cov^2 (eq 17).

        In the paper's names (a: lambda^2, b: lambda, c: constant):
        d4 = a_x a_y - a_xy^2, d3 = a_x b_y + b_x a_y - 2 a_xy b_xy,
        d2 = a_x c_y + b_x b_y + c_x a_y - 2 a_xy c_xy - b_xy^2,
        d1 = b_x c_y + c_x b_y - 2 b_xy c_xy, d0 = c_x c_y - c_xy^2.
        The issue tracker reports a misprinted cubic coefficient in the published eq (17); the
        seed text we have agrees with this derivation, which the tests check against the
        polynomial product.
        """
        (cx, bx, ax), (cy, by, ay), (cxy, bxy, axy) = self.var_x, self.var_y, self.cov_xy
        return np.array(
            [
                cx * cy - cxy**2,
                bx * cy + cx * by - 2 * bxy * cxy,
                ax * cy + bx * by + cx * ay - 2 * axy * cxy - bxy**2,
                ax * by + bx * ay - 2 * axy * bxy,
                ax * ay - axy**2,
            ]
        )


@dataclass(frozen=True)
class HourglassResult:
    """The waist of a ray bundle.

    Attributes
    ----------
    point : (3,)
        The mean of the cut at the spread-minimising plane, in :attr:`crs`.
    crs : CRS or None
        None when the rays were given in a local metric frame (:func:`sweep`).
    lambda_min : float
        The global minimiser of d (lambda = 0 at z_-, 1 at z_+).
    height : float
        z(lambda_min) in the (rotated) local frame, metres above the bundle centre.
    spread : float
        d(lambda_min) = |M(lambda_min)| (m^4).
    coefficients : (5,)
        d0 .. d4 of the quartic (eq 17), lowest first, in lambda of the first pass.
    stationary_points : (k,)
        The real roots of d'(lambda), k in 1..3.
    minima : (k,)
        The local minima of d, sorted by d.
    ambiguity : float
        d at the second local minimum minus d at the global one (0 when unique), sec 3.4.
    cut_covariance : (2, 2)
        M(lambda_min), the spread of the cut (m^2).
    rotation : (3, 3)
        Rotation from the local ENU frame to the swept frame (identity without rotation).
    """

    point: NDArray[np.float64]
    crs: CRS | None
    lambda_min: float
    height: float
    spread: float
    coefficients: NDArray[np.float64]
    stationary_points: NDArray[np.float64]
    minima: NDArray[np.float64]
    ambiguity: float
    cut_covariance: NDArray[np.float64]
    rotation: NDArray[np.float64]

    @property
    def n_minima(self) -> int:
        return len(self.minima)

    @property
    def degenerate(self) -> bool:
        """Several local minima of d(lambda) (sec 3.4)."""
        return self.n_minima > 1


def rotation_to_vertical(direction: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rotation taking unit `direction` to +z by the shortest arc (Rodrigues)."""
    d = direction / np.linalg.norm(direction)
    if d[2] < 0:
        d = -d
    axis = np.cross(d, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), d[2]
    if s < 1e-15:
        return np.eye(3)
    k = axis / s
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * skew + (1 - c) * skew @ skew


def _cuts(lower: NDArray[np.float64], upper: NDArray[np.float64], z: float) -> NDArray[np.float64]:
    """Where each ray (lower -> upper, swept frame) meets the plane at height z: (n, 2)."""
    t = (z - lower[:, 2]) / (upper[:, 2] - lower[:, 2])
    return (lower + t[:, None] * (upper - lower))[:, :2]


def _stationary_points(coefficients: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distinct real roots of d'(lambda), polished by Newton steps on d'."""
    derivative = P.polyder(coefficients)
    scale = np.max(np.abs(derivative))
    trimmed = derivative.copy()
    while len(trimmed) > 1 and abs(trimmed[-1]) <= 1e-12 * scale:
        trimmed = trimmed[:-1]
    roots = P.polyroots(trimmed) if len(trimmed) > 1 else np.array([])
    real = np.sort(roots[np.abs(roots.imag) <= REAL_ROOT_TOL * (1 + np.abs(roots.real))].real)
    merged: list[list[float]] = []
    for root in real:
        if merged and root - merged[-1][-1] <= REAL_ROOT_TOL * (1 + abs(root)):
            merged[-1].append(root)
        else:
            merged.append([root])
    points = np.array([np.mean(group) for group in merged])
    second = P.polyder(derivative)
    for i, x in enumerate(points):
        for _ in range(4):
            slope = P.polyval(x, second)
            if slope == 0:
                break
            step = P.polyval(x, derivative) / slope
            if abs(step) > 1e-3 * (1 + abs(x)) or abs(P.polyval(x - step, derivative)) >= abs(P.polyval(x, derivative)):
                break
            x -= step
        points[i] = x
    # Polishing can carry a merged chain onto its neighbour (a near-double root beside a simple
    # one): the same stationary point twice would hide the minimum between equal probes.
    points = np.sort(points)
    distinct = np.concatenate([[True], np.diff(points) > REAL_ROOT_TOL * (1 + np.abs(points[1:]))])
    return points[distinct]


def _local_minima(coefficients: NDArray[np.float64], stationary: NDArray[np.float64]) -> NDArray[np.float64]:
    """Stationary points where d' changes sign from - to +, sorted by d."""
    derivative = P.polyder(coefficients)
    gaps = np.diff(stationary)
    probes = np.concatenate([[stationary[0] - 1.0], stationary[:-1] + gaps / 2, [stationary[-1] + 1.0]])
    signs = np.sign(P.polyval(probes, derivative))
    minima = stationary[(signs[:-1] < 0) & (signs[1:] > 0)]
    return minima[np.argsort(P.polyval(minima, coefficients))]


def hourglass(bundle: RayBundle, rotate: bool = False) -> HourglassResult:
    """Locate the waist of a ray bundle (sec 3.2-3.4).

    Parameters
    ----------
    bundle : RayBundle
        n >= 3 rays (two points per ray).
    rotate : bool
        False (default, the paper's experiment and its authors' code): the sweep planes are
        horizontal in the local ENU frame at the bundle's centre. True: rotate the bundle so its
        mean line is vertical before sweeping (the option of sec 3.2), so that the planes are
        perpendicular to the bundle; the waist found then differs (by 0.45 m on the testbed's
        ten real images, whose mean ray is tilted 14 deg).

    Returns
    -------
    HourglassResult
        With :attr:`~HourglassResult.point` in the bundle's CRS.

    Notes
    -----
    With three rays every cut is a triangle and d is its squared area, which vanishes at both
    heights where the three cuts line up, one of which need not be near the rays' crossing: use
    four or more rays (the paper starts at n = 4), or the least-squares ray intersection.

    Raises
    ------
    TooFewImagesError
        Fewer than 3 rays (with two, every cut is two points and d vanishes at every height).
    DegenerateGeometryError
        Horizontal rays (they never cross a sweep plane), coincident rays (no spread anywhere),
        parallel rays (the same spread at every height), coplanar rays (every cut is collinear,
        so d = 0 at every height).
    """
    if len(bundle) < 3:
        raise TooFewImagesError(f"Hourglassing needs at least 3 rays, got {len(bundle)}")
    frame = LocalFrame.at(0.5 * (bundle.upper + bundle.lower).mean(axis=0), bundle.crs)
    upper, lower = bundle.in_frame(frame)
    result = sweep(upper, lower, rotate)
    return replace(result, point=frame.to_crs(result.point, bundle.crs), crs=bundle.crs)


def sweep(upper: NDArray[np.float64], lower: NDArray[np.float64], rotate: bool = False) -> HourglassResult:
    """:func:`hourglass` on rays given by (n, 3) points in a local metric frame (e.g. ENU).

    The returned point is in that frame and :attr:`HourglassResult.crs` is None.
    """
    n = len(upper)
    if n < 3:
        raise TooFewImagesError(f"Hourglassing needs at least 3 rays, got {n}")
    centre = 0.5 * (upper.mean(axis=0) + lower.mean(axis=0))
    axis = upper.mean(axis=0) - lower.mean(axis=0)
    rotation = rotation_to_vertical(axis) if rotate else np.eye(3)
    upper = (upper - centre) @ rotation.T
    lower = (lower - centre) @ rotation.T
    rise = upper[:, 2] - lower[:, 2]
    length = np.linalg.norm(upper - lower, axis=1)
    if np.any(np.abs(rise) <= 1e-6 * length):
        i = int(np.argmin(np.abs(rise) / length))
        raise DegenerateGeometryError(f"ray {i} is horizontal in the sweep frame: it never crosses a sweep plane")
    z_plus, z_minus = float(upper[:, 2].mean()), float(lower[:, 2].mean())
    if not rotate and z_plus <= z_minus:
        z_plus, z_minus = z_minus, z_plus
    half = 0.5 * (z_plus - z_minus)

    first = SpreadQuadratics.from_cuts(_cuts(lower, upper, z_plus), _cuts(lower, upper, z_minus))
    coefficients = first.spread()
    _check_spread(first, coefficients, 2 * half)
    stationary = _stationary_points(coefficients)
    if len(stationary) == 0:
        raise DegenerateGeometryError("the spread d(lambda) has no stationary point")
    minima = _local_minima(coefficients, stationary)
    if len(minima) == 0:
        raise DegenerateGeometryError("the spread d(lambda) has no minimum")
    values = P.polyval(minima, coefficients)
    z_min = z_minus + float(minima[0]) * (z_plus - z_minus)

    # Second pass on planes close around the waist: the same d(z), better conditioned.
    near = REFINE_FRACTION * half
    top, bottom = _cuts(lower, upper, z_min + near), _cuts(lower, upper, z_min - near)
    fine = SpreadQuadratics.from_cuts(top, bottom).spread()
    fine_minima = _local_minima(fine, _stationary_points(fine))
    if len(fine_minima):
        candidate = z_min - near + float(fine_minima[0]) * 2 * near
        if abs(candidate - z_min) <= 2 * near:
            z_min = candidate
    cut = _cuts(lower, upper, z_min)
    centred = cut - cut.mean(axis=0)
    cut_covariance = centred.T @ centred / n
    swept = np.array([*cut.mean(axis=0), z_min])
    return HourglassResult(
        point=centre + rotation.T @ swept,
        crs=None,
        lambda_min=(z_min - z_minus) / (z_plus - z_minus),
        height=z_min,
        spread=float(np.linalg.det(cut_covariance)),
        coefficients=coefficients,
        stationary_points=stationary,
        minima=minima,
        ambiguity=float(values[1] - values[0]) if len(minima) > 1 else 0.0,
        cut_covariance=cut_covariance,
        rotation=rotation,
    )


def _check_spread(quadratics: SpreadQuadratics, d: NDArray[np.float64], separation: float) -> None:
    """Refuse bundles whose spread (quadratics, and their quartic d) cannot have a proper minimum."""
    (cx, bx, ax), (cy, by, ay) = quadratics.var_x, quadratics.var_y
    trace_lower, trace_upper = cx + cy, ax + bx + cx + ay + by + cy
    if max(trace_lower, trace_upper) <= COINCIDENT_SPREAD_M**2:
        raise DegenerateGeometryError(
            f"the rays are coincident: their cuts spread less than {COINCIDENT_SPREAD_M:g} m at both planes"
        )
    if np.sqrt(max(ax + ay, 0.0)) <= PARALLEL_SPREAD_RAD * separation:
        raise DegenerateGeometryError("the rays are parallel: their spread is the same at every height")
    # d = 0 at every height: each cut is collinear (all rays in one plane).
    typical = max(trace_lower, trace_upper) ** 2
    if np.max(np.abs(P.polyval(np.linspace(-1.0, 2.0, 7), d))) <= COPLANAR_SPREAD * typical:
        raise DegenerateGeometryError(
            "the rays are coplanar: every cut is collinear and the spread |M| vanishes at every height"
        )


def hourglass_observations(
    observations: Sequence[ImageObservation] | ObservationSet,
    crs: CRS | None = None,
    heights: tuple[float, float] | None = None,
    rotate: bool = False,
) -> HourglassResult:
    """Hourglass of the rays of `observations` (image-to-ground at two heights)."""
    return hourglass(RayBundle.from_observations(observations, crs, heights), rotate)


def _horner(x: NDArray[np.float64], coefficients: NDArray[np.float64]) -> NDArray[np.float64]:
    """P.polyval for many polynomials at once: x (N, k), coefficients (N, c) lowest first -> (N, k)."""
    value = coefficients[:, -1:] + x * 0
    for i in range(2, coefficients.shape[1] + 1):
        value = coefficients[:, -i : coefficients.shape[1] - i + 1] + value * x
    return value


def _cubic_roots(a: NDArray[np.float64], b: NDArray[np.float64], c: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Roots of x^3 + a x^2 + b x + c (N each) in closed form: real parts and imaginary parts (N, 3).

    What ``numpy.polynomial.polynomial.polyroots`` gets from the companion matrix's eigenvalues,
    without a LAPACK call per cubic: the trigonometric solution when all three roots are real,
    Cardano's otherwise (one real root and a conjugate pair). The callers polish the real roots
    by Newton steps, so the closed forms' rounding near multiple roots does not survive.
    """
    shift = a / 3.0
    p = b - a * shift
    q = c - b * shift + 2.0 * shift**3
    discriminant = (q / 2.0) ** 2 + (p / 3.0) ** 3
    three = discriminant <= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        radius = 2.0 * np.sqrt(np.where(three, -p / 3.0, 0.0))
        cosine = np.where(three & (radius > 0), 4.0 * q / np.where(radius > 0, radius, 1.0) ** 3, 0.0)
        angle = np.arccos(np.clip(-cosine, -1.0, 1.0)) / 3.0
    trig = radius[:, None] * np.cos(angle[:, None] - 2.0 * np.pi * np.arange(3) / 3.0)
    root = np.sqrt(np.where(three, 0.0, discriminant))
    u, v = np.cbrt(-q / 2.0 + root), np.cbrt(-q / 2.0 - root)
    single = np.column_stack([u + v, -(u + v) / 2.0, -(u + v) / 2.0])
    pair = np.sqrt(3.0) / 2.0 * np.abs(u - v)
    real_parts = np.where(three[:, None], trig, single) - shift[:, None]
    imaginary = np.where(three[:, None], 0.0, np.column_stack([np.zeros_like(pair), pair, -pair]))
    return real_parts, imaginary


def _stationary_points_many(coefficients: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`_stationary_points` of N quartics (N, 5): roots (N, 3), NaN-padded, sorted.

    The second array flags the quartics the vectorised route leaves to the scalar one: a cubic
    d' whose leading coefficient is trimmed, or real roots close enough to be merged.
    """
    derivative = coefficients[:, 1:] * np.arange(1, 5)
    second = derivative[:, 1:] * np.arange(1, 4)
    scale = np.max(np.abs(derivative), axis=1)
    usable = np.abs(derivative[:, -1]) > 1e-12 * scale
    safe = np.where(usable[:, None], derivative, [0.0, 0.0, 0.0, 1.0])
    real_parts, imaginary = _cubic_roots(safe[:, 2] / safe[:, 3], safe[:, 1] / safe[:, 3], safe[:, 0] / safe[:, 3])
    real = np.abs(imaginary) <= REAL_ROOT_TOL * (1 + np.abs(real_parts))
    points = np.sort(np.where(real, real_parts, np.nan), axis=1)  # NaN last
    gaps = np.diff(points, axis=1)
    merge = np.any(gaps <= REAL_ROOT_TOL * (1 + np.abs(points[:, 1:])), axis=1)  # NaN compares False
    alive = ~np.isnan(points)
    for _ in range(4):
        slope = _horner(np.nan_to_num(points), second)
        slope_ok = alive & (slope != 0)
        value = _horner(np.nan_to_num(points), derivative)
        step = np.where(slope_ok, value / np.where(slope_ok, slope, 1.0), 0.0)
        moved = np.nan_to_num(points) - step
        ok = slope_ok & (np.abs(step) <= 1e-3 * (1 + np.abs(np.nan_to_num(points))))
        ok &= np.abs(_horner(moved, derivative)) < np.abs(value)
        points = np.where(ok, moved, points)
        alive = ok
    return points, ~usable | merge


def _global_minima_many(coefficients: NDArray[np.float64], stationary: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`_local_minima`'s first entry for N quartics: the lowest local minimum, NaN if none."""
    derivative = coefficients[:, 1:] * np.arange(1, 5)
    count = np.sum(~np.isnan(stationary), axis=1)
    best = np.full(len(stationary), np.nan)
    for k in (1, 2, 3):
        rows = np.nonzero(count == k)[0]
        if not len(rows):
            continue
        s = stationary[rows, :k]
        probes = np.concatenate([s[:, :1] - 1.0, s[:, :-1] + np.diff(s, axis=1) / 2, s[:, -1:] + 1.0], axis=1)
        signs = np.sign(_horner(probes, derivative[rows]))
        minimum = (signs[:, :-1] < 0) & (signs[:, 1:] > 0)
        values = np.where(minimum, _horner(s, coefficients[rows]), np.inf)
        first = np.argmin(values, axis=1)
        best[rows] = np.where(minimum.any(axis=1), s[np.arange(len(rows)), first], np.nan)
    return best


def _segment_sum(values: NDArray[np.float64], starts: NDArray[np.intp]) -> NDArray[np.float64]:
    return np.add.reduceat(values, starts[:-1], axis=0)


def _quartics_many(lower: NDArray[np.float64], upper: NDArray[np.float64], top: NDArray[np.float64],
                   bottom: NDArray[np.float64], starts: NDArray[np.intp], point: NDArray[np.intp]) -> tuple:
    """:meth:`SpreadQuadratics.spread` of the cuts at heights `top`, `bottom` (per bundle), (N, 5),
    and the (c, b, a) coefficients of var x and var y (N,) each, for the degeneracy checks."""
    counts = np.diff(starts)[:, None]
    cut_top, cut_bottom = _cuts_many(lower, upper, top[point]), _cuts_many(lower, upper, bottom[point])
    v = cut_bottom - (_segment_sum(cut_bottom, starts) / counts)[point]
    u = (cut_top - (_segment_sum(cut_top, starts) / counts)[point]) - v
    quadratic = {}
    for i, j in ((0, 0), (1, 1), (0, 1)):
        quadratic[i, j] = np.column_stack([
            v[:, i] * v[:, j], u[:, i] * v[:, j] + v[:, i] * u[:, j], u[:, i] * u[:, j]
        ])
    (cx, bx, ax), (cy, by, ay), (cxy, bxy, axy) = (
        (_segment_sum(quadratic[key], starts) / counts).T for key in ((0, 0), (1, 1), (0, 1))
    )
    return np.column_stack([
        cx * cy - cxy**2,
        bx * cy + cx * by - 2 * bxy * cxy,
        ax * cy + bx * by + cx * ay - 2 * axy * cxy - bxy**2,
        ax * by + bx * ay - 2 * axy * bxy,
        ax * ay - axy**2,
    ]), (cx, bx, ax), (cy, by, ay)


def _cuts_many(lower: NDArray[np.float64], upper: NDArray[np.float64], z: NDArray[np.float64]) -> NDArray[np.float64]:
    t = (z - lower[:, 2]) / (upper[:, 2] - lower[:, 2])
    return (lower + t[:, None] * (upper - lower))[:, :2]


def _rotations_to_vertical(axis: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`rotation_to_vertical` of each row of `axis` (N, 3), by Rodrigues' formula."""
    n = len(axis)
    d = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    d = np.where(d[:, 2:] < 0, -d, d)
    cross = np.column_stack([d[:, 1], -d[:, 0], np.zeros(n)])  # d x (0, 0, 1)
    s, c = np.linalg.norm(cross, axis=1), d[:, 2]
    k = cross / np.where(s < 1e-15, 1.0, s)[:, None]
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    skew -= np.swapaxes(skew, 1, 2)
    rotation = np.eye(3) + s[:, None, None] * skew + (1 - c)[:, None, None] * skew @ skew
    rotation[s < 1e-15] = np.eye(3)
    return rotation


def sweep_many(
    upper: NDArray[np.float64], lower: NDArray[np.float64], starts: NDArray[np.intp], rotate: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`sweep` of N ray bundles at once, for batch geopositioning (`rotate` as there).

    Parameters
    ----------
    upper, lower : (m, 3)
        The rays of all bundles in local metric frames, bundle k in rows ``starts[k]:starts[k+1]``
        (each with at least 3 rays).
    starts : (N + 1,)
        Row offsets of the bundles.

    Returns
    -------
    points : (N, 3)
        The waists, in each bundle's frame (NaN where not done).
    done : (N,) bool
        False for bundles this vectorised route does not settle -- any degeneracy check, a
        trimmed or multiple-root derivative, no minimum: run :func:`sweep` on those, which
        gives the point or the precise error.

    Notes
    -----
    With numba (:func:`gtsam_mig.plumbing.compiled.enabled`) the compiled twin
    :func:`gtsam_mig.estimation.hourglass_compiled.sweep_many_compiled` runs instead (the same points to
    rounding; it also leaves to :func:`sweep` the bundles whose verdict here rests on rounding,
    and settles, as :func:`sweep` does, most of those whose d' has merged roots); the numpy
    body below is the form without it.
    """
    if compiled.enabled():
        from gtsam_mig.estimation import hourglass_compiled  # its numba functions are built only when used

        return hourglass_compiled.sweep_many_compiled(upper, lower, starts, rotate)
    counts = np.diff(starts)
    n = len(counts)
    point = np.repeat(np.arange(n), counts)
    mean_upper = _segment_sum(upper, starts) / counts[:, None]
    mean_lower = _segment_sum(lower, starts) / counts[:, None]
    centre = 0.5 * (mean_upper + mean_lower)
    axis = mean_upper - mean_lower
    up, low = upper - centre[point], lower - centre[point]
    if rotate:
        rotation = _rotations_to_vertical(axis)
        up, low = np.einsum("mij,mj->mi", rotation[point], up), np.einsum("mij,mj->mi", rotation[point], low)
    rise = up[:, 2] - low[:, 2]
    steep = np.abs(rise) > 1e-6 * np.linalg.norm(up - low, axis=1)
    done = np.logical_and.reduceat(steep, starts[:-1])
    z_plus, z_minus = _segment_sum(up[:, 2], starts) / counts, _segment_sum(low[:, 2], starts) / counts
    if not rotate:  # as sweep(): the upper plane above the lower one
        z_plus, z_minus = np.maximum(z_plus, z_minus), np.minimum(z_plus, z_minus)
    half = 0.5 * (z_plus - z_minus)

    with np.errstate(divide="ignore", invalid="ignore"):
        coefficients, (cx, bx, ax), (cy, by, ay) = _quartics_many(low, up, z_plus, z_minus, starts, point)
        # _check_spread's refusals, left to the scalar route for their messages.
        trace_lower, trace_upper = cx + cy, ax + bx + cx + ay + by + cy
        typical = np.maximum(trace_lower, trace_upper) ** 2
        samples = _horner(np.tile(np.linspace(-1.0, 2.0, 7), (n, 1)), coefficients)
        done &= np.maximum(trace_lower, trace_upper) > COINCIDENT_SPREAD_M**2
        done &= np.sqrt(np.maximum(ax + ay, 0.0)) > PARALLEL_SPREAD_RAD * 2 * half
        done &= np.max(np.abs(samples), axis=1) > COPLANAR_SPREAD * typical
        stationary, scalar = _stationary_points_many(coefficients)
        done &= ~scalar
        lowest = _global_minima_many(coefficients, stationary)
        done &= ~np.isnan(lowest)
        z_min = z_minus + lowest * (z_plus - z_minus)

        near = REFINE_FRACTION * half
        fine, _, _ = _quartics_many(low, up, z_min + near, z_min - near, starts, point)
        fine_stationary, scalar = _stationary_points_many(fine)
        done &= ~scalar & ~np.all(np.isnan(fine_stationary), axis=1)
        fine_lowest = _global_minima_many(fine, fine_stationary)
        candidate = z_min - near + fine_lowest * 2 * near
        refine = ~np.isnan(fine_lowest) & (np.abs(candidate - z_min) <= 2 * near)
        z_min = np.where(refine, candidate, z_min)
        cut = _cuts_many(low, up, z_min[point])
    swept = np.column_stack([_segment_sum(cut, starts) / counts[:, None], z_min])
    points = centre + (np.einsum("nji,nj->ni", rotation, swept) if rotate else swept)
    points[~done] = np.nan
    return points, done
