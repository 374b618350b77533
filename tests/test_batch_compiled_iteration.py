"""The compiled start's and iteration's fused kernels give, bit for bit, the numbers of the
kernels and conversions they replace.

kernels.linearise_rows stores every sensor's rows and sums the points' normal equations in one
pass (store_rows' row arithmetic, written out here in Python floats as the kernel had it before
its W^-1 factor was reused, and normal_equations' sums); ray_lines and ray_starts make the rays'
tangent lines, their intersections, the start, its frames and the first evaluation
(chunk._ray_ends, _ray_intersections, condition_bounded, from_geocentric, LocalFrames.at,
LocalFrames.point_and_jacobian); gauss_newton_trials is gauss_newton_steps and the candidates'
point_and_jacobian. A batch whose sensors fail in two ways on one point reports, on the
compiled route, the failure the rows' order of evaluation gives (as the numpy route does).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

pytest.importorskip("numba")

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many, kernels
from gtsam_mig.estimation.batch.chunk import _ray_ends, _ray_intersections
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geodesy.bodies import WGS84
from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrames, from_geocentric, transform
from gtsam_mig.geometry.rays import DEFAULT_HALF_SEPARATION_M as HALF
from gtsam_mig.plumbing.errors import OutsideImageError
from gtsam_mig.sensors.base import Projection, SensorModel

A, E2 = WGS84.semi_major_m, WGS84.eccentricity_squared


@pytest.fixture(autouse=True)
def compiled_route(monkeypatch):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")


def reference_row(image, measurement, g, j, a, c_p, c_m):
    """store_rows' arithmetic for one row (as of 10e1c45, W^-1 factored every row), in Python floats."""
    r0, r1 = image[0] - measurement[0], image[1] - measurement[1]
    b = [g[i, 0] * j[0, c] + g[i, 1] * j[1, c] + g[i, 2] * j[2, c] for i in range(2) for c in range(3)]
    s11, s12, s21, s22 = c_m[0, 0], c_m[0, 1], c_m[1, 0], c_m[1, 1]
    k = a.shape[1]
    if k:
        p11 = p12 = p21 = p22 = 0.0
        for m in range(k):
            ac0 = ac1 = 0.0
            for n in range(k):
                ac0 += a[0, n] * c_p[n, m]
                ac1 += a[1, n] * c_p[n, m]
            p11 += ac0 * a[0, m]
            p12 += ac0 * a[1, m]
            p21 += ac1 * a[0, m]
            p22 += ac1 * a[1, m]
        s11, s12, s21, s22 = s11 + p11, s12 + p12, s21 + p21, s22 + p22
    inv_a = inv_c = b21 = 0.0
    ok = s11 > 0.0
    if ok:
        a11 = math.sqrt(s11)
        b21 = s21 / a11
        c2 = s22 - b21 * b21
        ok = c2 > 1e-12 * abs(s22)
        if ok:
            inv_a, inv_c = 1.0 / a11, 1.0 / math.sqrt(c2)
        else:
            b21 = 0.0
    first = r0 * inv_a
    t = [b[0] * inv_a, b[1] * inv_a, b[2] * inv_a]
    row = [r0, r1, *b, s11, s12, s21, s22, first, (r1 - b21 * first) * inv_c, *t,
           (b[3] - b21 * t[0]) * inv_c, (b[4] - b21 * t[1]) * inv_c, (b[5] - b21 * t[2]) * inv_c]
    return np.array(row), ok


def same_bits(x, y) -> bool:
    """Equal arrays, NaNs in the same places and zeros of the same sign."""
    x, y = np.asarray(x), np.asarray(y)
    return x.shape == y.shape and bool(np.all((x == y) | (np.isnan(x) & np.isnan(y)))
                                       and np.array_equal(np.signbit(x), np.signbit(y)))


def sensor_rows(images: int, seed: int = 1):
    """Rows of 30 points seen by `images` sensors (2 to all of them each, in image order): sensor 1
    with a C_m per row, sensor 2 with 3 parameters, sensor 3 with s21 = +-0 and residuals of -0
    (the zero's sign is the whitening's), one row not positive definite."""
    rng = np.random.default_rng(seed)
    n = 30
    seen = rng.random((n, images)) < 0.75
    seen[:, :2] = True
    point_index, image_index = np.nonzero(seen)
    m = len(point_index)
    measurements = rng.normal(scale=100.0, size=(m, 2))
    c_m = np.tile(np.array([[0.25, 0.05], [0.05, 0.36]]), (m, 1, 1))
    ones = image_index == 1
    c_m[ones] *= rng.uniform(0.5, 2.0, ones.sum())[:, None, None]
    threes = np.nonzero(image_index == 3)[0]
    c_m[threes, 0, 1] = c_m[threes, 1, 0] = np.where(np.arange(len(threes)) % 2, -0.0, 0.0)
    jacobian = rng.normal(size=(n, 3, 3))
    projections = []
    for j in range(images):
        rows = np.nonzero(image_index == j)[0]
        k = 3 if j == 2 else 0
        image = measurements[rows] + rng.normal(size=(len(rows), 2))
        if j == 3:
            image[::3, 1], measurements[rows[::3], 1] = -0.0, 0.0
        projections.append((rows, point_index[rows], image, rng.normal(size=(len(rows), 2, 3)),
                            rng.normal(size=(len(rows), 2, k)), np.diag(rng.uniform(0.1, 1.0, k))))
    c_m[np.nonzero(image_index == 1)[0][4]] = [[1.0, 2.0], [2.0, 1.0]]  # not positive definite
    return n, point_index, image_index, measurements, c_m, jacobian, projections


@pytest.mark.parametrize("images", [4, 11])
def test_linearise_rows_is_store_rows_then_normal_equations(images):
    """In groups of kernels.GROUP sensors (tuples padded with empty entries), as chunk calls it."""
    n, point_index, image_index, measurements, c_m, jacobian, projections = sensor_rows(images)
    m = len(point_index)
    fused, stored = np.full((m, 20), np.nan), np.full((m, 20), np.nan)
    normal, gradient, chi_square = np.full((n + 3, 3, 3), np.nan), np.full((n + 3, 3), np.nan), np.full(n + 3, np.nan)
    slots = np.arange(n) + 2  # the points' places in the output arrays
    empty = (np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp), np.empty((0, 2)), np.empty((0, 2, 3)),
             np.empty((0, 2, 0)), np.empty((0, 0)), np.empty((0, 3, 3)), np.empty(0, dtype=bool))
    entries = [(*p, jacobian, np.empty(len(p[0]), dtype=bool)) for p in projections]
    all_definite = True
    for first in range(0, len(entries), kernels.GROUP):
        group = entries[first:first + kernels.GROUP]
        *arrays, definite = zip(*group, *[empty] * (kernels.GROUP - len(group)))
        all_definite &= kernels.linearise_rows(fused, *arrays, measurements, c_m, definite, normal, gradient,
                                               chi_square, slots, first == 0)
    assert not all_definite
    for rows, which, image, g, a, c_p in projections:
        ok = kernels.store_rows(stored, rows, image, measurements, g, jacobian, which, a, c_p, c_m)
        for i, row in enumerate(rows):
            expected, expected_ok = reference_row(image[i], measurements[row], g[i], jacobian[which[i]], a[i], c_p,
                                                  c_m[row])
            assert same_bits(stored[row], expected), row
            assert ok[i] == expected_ok
    assert same_bits(fused, stored)
    assert sum(e[-1].sum() for e in entries) == m - 1
    starts = np.r_[0, np.cumsum(np.bincount(point_index, minlength=n))]
    sums = kernels.normal_equations(stored, np.arange(m), starts)
    for found, expected in zip((normal, gradient, chi_square), sums):
        assert same_bits(found[slots], expected)
        assert np.all(np.isnan(found[:2]))  # other points' places untouched
    assert np.signbit(stored[image_index == 3, 13]).any() and (~np.signbit(stored[image_index == 3, 13])).any()


def test_linearise_rows_out_of_image_order_would_sum_in_another_order():
    """The sums follow the rows sensor by sensor: with a point's rows out of image order they are
    not normal_equations' (to rounding, not bit for bit) -- why chunk falls back there."""
    rng = np.random.default_rng(5)
    rows, k = 200, 5
    w = np.zeros((rows * k, 20))
    w[:, 12:] = rng.normal(size=(rows * k, 8)) * 10.0 ** rng.integers(-6, 6, (rows * k, 1))
    reversed_rows = np.arange(rows * k).reshape(rows, k)[:, ::-1].reshape(-1)
    starts = np.arange(0, rows * k + 1, k)
    in_order = kernels.normal_equations(w, np.arange(rows * k), starts)
    out_of_order = kernels.normal_equations(w, reversed_rows, starts)
    np.testing.assert_allclose(out_of_order[2], in_order[2], rtol=1e-12)
    assert not np.array_equal(out_of_order[2], in_order[2])


def bundles(seed: int = 4):
    """Geodetic ground points and ground partials (RPC-like) of bundles of 2..5 rays at random places."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(2, 6, 40)
    owner = np.repeat(np.arange(40), counts)
    centre = np.column_stack([rng.uniform(-170, 170, 40), rng.uniform(-75, 75, 40), rng.uniform(-100, 3000, 40)])
    ground = centre[owner] + rng.normal(scale=[1e-4, 1e-4, 0.0], size=(len(owner), 3))
    partials = rng.normal(size=(len(owner), 2, 3))
    partials[:, :, 2] *= 1e-3  # a pixel per km of height: rays 10-60 deg off vertical
    return counts, ground, partials


def test_ray_lines_from_partials_and_from_given_directions():
    _, ground, partials = bundles()
    m = len(ground)
    local = np.random.default_rng(0).permutation(m)
    from_partials, from_rates = np.full((m, 6), np.nan), np.full((m, 6), np.nan)
    assert kernels.ray_lines(from_partials, local, ground, partials, np.empty((0, 3)), HALF, A, E2) == -1
    point, rate = _ray_ends(ground, partials, GEODETIC)
    assert kernels.ray_lines(from_rates, local, point, partials, rate, HALF, A, E2) == -1
    assert same_bits(from_partials, from_rates)
    lines = from_partials[local]
    np.testing.assert_allclose(lines[:, :3], transform(ground, GEODETIC, ECEF), rtol=0, atol=1e-6)
    chord = transform(ground + 1e-3 * rate, GEODETIC, ECEF) - transform(ground - 1e-3 * rate, GEODETIC, ECEF)
    np.testing.assert_allclose(lines[:, 3:], chord / np.linalg.norm(chord, axis=1, keepdims=True), atol=1e-8)
    flat = partials.copy()
    flat[7] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]  # the null vector along east: a horizontal ray
    assert kernels.ray_lines(np.empty((m, 6)), np.arange(m), ground, flat, np.empty((0, 3)), HALF, A, E2) == 7


def test_ray_starts_are_the_intersections_start_frames_and_first_evaluation():
    counts, ground, partials = bundles()
    m = len(ground)
    starts = np.r_[0, np.cumsum(counts)]
    rows = np.random.default_rng(1).permutation(m)  # the rays' rows in any order: read through `rows`
    lines = np.empty((m, 6))
    kernels.ray_lines(lines, rows, ground, partials, np.empty((0, 3)), HALF, A, E2)
    (ecef, normal, settled, converted, start, lonlath, origin, rotation, evaluated, point,
     jacobian) = kernels.ray_starts(lines, rows, starts, 1e10, A, E2)
    point_rate = _ray_ends(ground, partials, GEODETIC)
    plain, plain_normal = _ray_intersections(point_rate[0].T, point_rate[1].T, starts, WGS84)
    np.testing.assert_allclose(ecef, plain, rtol=0, atol=1e-6)
    np.testing.assert_allclose(normal, plain_normal, rtol=0, atol=1e-12)
    assert same_bits(settled, kernels.condition_bounded(normal, 1e10))
    assert converted.all() and evaluated.all()
    assert same_bits(start, from_geocentric(ecef, WGS84, GEODETIC))
    frames = LocalFrames.at(start, GEODETIC)
    for found, expected in ((lonlath, frames.origin_lonlath), (origin, frames.origin_ecef),
                            (rotation, frames.rotation)):
        assert same_bits(found, expected)
    expected_point, expected_jacobian = frames.point_and_jacobian(np.zeros((len(start), 3)), GEODETIC)
    assert same_bits(point, expected_point) and same_bits(jacobian, expected_jacobian)
    polar = lines.copy()
    polar[rows[starts[3]:starts[4]], :3] = [0.0, 0.0, 6356752.3 + 1000.0]  # bundle 3 through the north pole
    assert np.array_equal(kernels.ray_starts(polar, rows, starts, 1e10, A, E2)[3], np.arange(40) != 3)


def test_gauss_newton_trials_are_the_steps_and_the_candidates_evaluation():
    rng = np.random.default_rng(8)
    n, k = 60, 4
    m = n * k
    w = np.zeros((m, 20))
    w[:, 12:] = rng.normal(size=(m, 8))
    starts = np.arange(0, m + 1, k)
    rows = np.arange(m)
    normal, gradient, chi_square = kernels.normal_equations(w, rows, starts)
    gradient[::7] *= 1e-9  # negligible steps
    normal[5] = 0.0  # singular
    frames = LocalFrames.at(np.column_stack([rng.uniform(-180, 180, 80), rng.uniform(-80, 80, 80),
                                             rng.uniform(0, 2000, 80)]), GEODETIC)
    points = np.sort(rng.choice(80, n, replace=False))
    frame = rng.permutation(80)
    x = rng.normal(scale=100.0, size=(80, 3))
    delta, kind, candidate, found, jacobian, polar = kernels.gauss_newton_trials(
        normal, gradient, chi_square, w, rows, starts, 1e-6, 1e-3, x, points, frame, frames.origin_ecef,
        frames.rotation, A, E2)
    expected_delta, expected_kind = kernels.gauss_newton_steps(normal, gradient, chi_square, w, rows, starts, 1e-6,
                                                               1e-3)
    assert same_bits(delta, expected_delta) and np.array_equal(kind, expected_kind)
    assert {0, 1, 2} <= set(kind.tolist()) and not polar
    trial = points[kind == 0]
    assert same_bits(candidate, x[trial] + delta[kind == 0])
    expected_point, expected_jacobian = frames.point_and_jacobian(candidate, GEODETIC, frame[trial])
    assert same_bits(found, expected_point) and same_bits(jacobian, expected_jacobian)
    pole = frames.rotation[frame[trial[0]]] @ (np.array([0.0, 0.0, 6356752.3]) - frames.origin_ecef[frame[trial[0]]])
    x[trial[0]] = pole - delta[np.nonzero(kind == 0)[0][0]]
    assert kernels.gauss_newton_trials(normal, gradient, chi_square, w, rows, starts, 1e-6, 1e-3, x, points, frame,
                                       frames.origin_ecef, frames.rotation, A, E2)[5]


class Altered(SensorModel):
    """A sensor that refuses (OutsideImageError) ground points within 100 m of `near` (if given)
    and, with `exact`, has no parameter uncertainty (C_p = 0: W^-1 is C_m alone)."""

    def __init__(self, model: SensorModel, near: np.ndarray | None = None, exact: bool = False):
        self.model, self.near, self.exact, self.crs = model, near, exact, model.crs

    n_parameters = property(lambda self: self.model.n_parameters)
    reference_height = property(lambda self: self.model.reference_height)

    @property
    def parameter_covariance(self):
        return 0.0 * self.model.parameter_covariance if self.exact else self.model.parameter_covariance

    def project(self, ground, parameters=None) -> Projection:
        ground = np.asarray(ground)
        if self.near is not None and np.any(np.hypot(*((ground[:, :2] - self.near[:2]) * [9e4, 1.1e5]).T) < 100.0):
            raise OutsideImageError("the point is outside this test's image")
        return self.model.project(ground, parameters)

    def image_to_ground(self, image, height, parameters=None):
        return self.model.image_to_ground(image, height, parameters)

    def image_to_ground_many_with_partials(self, images, height):
        return self.model.image_to_ground_many_with_partials(images, height)


def test_failures_keep_the_order_of_evaluation(monkeypatch):
    """Point 3's first image has W^-1 = C_m = 0 (a sensor without parameter uncertainty: singular
    at the first evaluation) and its second image's sensor refuses it: the first failure, a
    CovarianceError, is the one reported, on both routes (the compiled one keeps the sensors'
    failures until it records them with the rows'), and every other point is as without the
    refusing sensor, bit for bit."""
    warnings.simplefilter("ignore")
    batch, truth = rpc_block(12, n_images=4, seed=6)
    covariances = batch.measurement_covariances.copy()
    rows_3 = np.nonzero(batch.point_index == 3)[0]
    assert np.array_equal(batch.image_index[rows_3], [0, 1, 2, 3])
    covariances[rows_3[0]] = 0.0
    exact = [Altered(batch.sensors[0], exact=True), *batch.sensors[1:]]
    refusing = [exact[0], Altered(exact[1], near=truth[3]), *exact[2:]]
    results = {}
    for route in ("0", "1"):
        monkeypatch.setenv("GTSAM_MIG_NUMBA", route)
        for name, sensors in (("refusing", refusing), ("exact", exact)):
            results[name, route] = geoposition_many(BatchObservations(
                sensors, batch.point_index, batch.image_index, batch.measurements, covariances,
                n_points=batch.n_points))
    for route in ("0", "1"):
        assert results["refusing", route].points["status"][3] == "CovarianceError"
        assert results["refusing", route].errors == results["exact", route].errors
    others = np.arange(12) != 3
    found, expected = results["refusing", "1"].points, results["exact", "1"].points
    assert set(expected["status"][others]) == {"ok"}
    for name in expected.dtype.names:
        assert same_bits(found[name][others], expected[name][others]) if found.dtype[name].kind == "f" \
            else np.array_equal(found[name][others], expected[name][others]), name
