"""Hourglassing against a brute-force plane sweep, exact intersections and degenerate bundles."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import polynomial as P
from scipy import optimize

from gtsam_mig.estimation.hourglass import SpreadQuadratics, hourglass, rotation_to_vertical, sweep
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geodesy.frames import ECEF, LocalFrame, utm_crs
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import DegenerateGeometryError, NonFiniteError, TooFewImagesError

UTM = utm_crs(11)
CENTRE = np.array([455000.0, 3984000.0, 1700.0])
FRAME = LocalFrame.at(CENTRE, UTM)


def _bundle(points_enu: np.ndarray, directions: np.ndarray, half: float = 50.0) -> RayBundle:
    """Rays through the ENU points along the directions, cut at +/- `half` m of height."""
    directions = directions / directions[:, 2:3]
    upper = points_enu + (half - points_enu[:, 2:3]) * directions
    lower = points_enu + (-half - points_enu[:, 2:3]) * directions
    return RayBundle(FRAME.to_crs(upper, UTM), FRAME.to_crs(lower, UTM), UTM)


def _directions(rng: np.random.Generator, n: int, tilt: float = 0.6) -> np.ndarray:
    return np.column_stack([rng.uniform(-tilt, tilt, n), rng.uniform(-tilt, tilt, n), np.ones(n)])


def brute_force_sweep(bundle: RayBundle, frame: LocalFrame, heights: np.ndarray):
    """The test oracle: cut the bundle at many heights, |cov| of each cut, then refine the best."""
    upper, lower = bundle.in_frame(frame)
    return brute_force_sweep_local(upper, lower, heights)


def brute_force_sweep_local(upper: np.ndarray, lower: np.ndarray, heights: np.ndarray):
    """:func:`brute_force_sweep` on rays given by (n, 3) points in a local metric frame."""

    def spread(z: float) -> float:
        t = (z - lower[:, 2]) / (upper[:, 2] - lower[:, 2])
        cut = (lower + t[:, None] * (upper - lower))[:, :2]
        return float(np.linalg.det(np.cov(cut, rowvar=False, bias=True)))

    values = np.array([spread(z) for z in heights])
    best = int(np.argmin(values))
    lo, hi = heights[max(best - 1, 0)], heights[min(best + 1, len(heights) - 1)]
    z = optimize.minimize_scalar(spread, bounds=(lo, hi), method="bounded", options={"xatol": 1e-9}).x
    t = (z - lower[:, 2]) / (upper[:, 2] - lower[:, 2])
    cut = lower + t[:, None] * (upper - lower)
    return cut.mean(axis=0), values


def test_quartic_is_the_product_of_the_quadratics():
    rng = np.random.default_rng(0)
    quadratics = SpreadQuadratics.from_cuts(rng.normal(size=(9, 2)), rng.normal(size=(9, 2)))
    expected = P.polysub(P.polymul(quadratics.var_x, quadratics.var_y), P.polymul(quadratics.cov_xy, quadratics.cov_xy))
    np.testing.assert_allclose(quadratics.spread(), expected, rtol=1e-12, atol=1e-14)


def test_quadratics_are_the_moments_of_interpolated_cuts():
    """Eq (11)-(13): the coefficients reproduce var/cov of lambda x_+ + (1 - lambda) x_-."""
    rng = np.random.default_rng(1)
    upper, lower = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))
    q = SpreadQuadratics.from_cuts(upper, lower)
    for lam in (-0.7, 0.0, 0.3, 1.0, 2.5):
        cut = lam * upper + (1 - lam) * lower
        m = np.cov(cut, rowvar=False, bias=True)
        assert P.polyval(lam, q.var_x) == pytest.approx(m[0, 0])
        assert P.polyval(lam, q.var_y) == pytest.approx(m[1, 1])
        assert P.polyval(lam, q.cov_xy) == pytest.approx(m[0, 1])
        assert P.polyval(lam, q.spread()) == pytest.approx(np.linalg.det(m), abs=1e-12)


@pytest.mark.parametrize("seed", [2, 3, 4])
@pytest.mark.parametrize("rotate", [True, False])
def test_matches_brute_force_sweep(seed, rotate):
    rng = np.random.default_rng(seed)
    n = 12
    points = np.array([3.0, -2.0, 7.0]) + rng.normal(0, 0.8, size=(n, 3))
    bundle = _bundle(points, _directions(rng, n, tilt=0.2))
    result = hourglass(bundle, rotate=rotate)
    assert result.n_minima == 1
    if not rotate:
        oracle, _ = brute_force_sweep(bundle, FRAME, np.linspace(-40, 40, 801))
        np.testing.assert_allclose(FRAME.from_crs(result.point, UTM), oracle, atol=1e-5)
    else:
        # the rotated sweep cuts perpendicular to the mean ray: compare with the oracle in that frame
        upper, lower = bundle.in_frame(FRAME)
        centre = 0.5 * (upper.mean(axis=0) + lower.mean(axis=0))
        r = result.rotation
        swept = RayBundle(FRAME.to_crs((upper - centre) @ r.T, UTM), FRAME.to_crs((lower - centre) @ r.T, UTM), UTM)
        oracle, _ = brute_force_sweep(swept, FRAME, np.linspace(-40, 40, 801))
        np.testing.assert_allclose(FRAME.from_crs(result.point, UTM), centre + r.T @ oracle, atol=1e-5)


@pytest.mark.parametrize("rotate", [True, False])
def test_exact_four_ray_intersection(rotate):
    """Four rays through one point: d has a quadruple root there (d' a triple root)."""
    rng = np.random.default_rng(5)
    target = np.array([1.5, -4.0, 12.0])
    bundle = _bundle(np.tile(target, (4, 1)), _directions(rng, 4))
    result = hourglass(bundle, rotate=rotate)
    assert result.n_minima == 1 and not result.degenerate
    np.testing.assert_allclose(FRAME.from_crs(result.point, UTM), target, atol=1e-5)
    assert result.spread == pytest.approx(0.0, abs=1e-18)
    d = result.coefficients
    lam = result.lambda_min
    # quadruple root: d(lambda) = d4 (lambda - lambda*)^4
    np.testing.assert_allclose(d, d[4] * np.array([lam**4, -4 * lam**3, 6 * lam**2, -4 * lam, 1.0]), rtol=1e-3, atol=1e-9 * d[4])


@pytest.mark.parametrize("waist", [0.0, -850.0])
def test_narrow_fan_needs_the_second_pass(waist):
    """A 14-ray fan of 1.2 mrad about a 17 deg slope, crossing within 2 um, planes 500 m apart.

    The quartic from the first planes loses digits (its one-pass minimiser is 3e-5 m off with
    the waist between the planes, 1.2 mm off with it 850 m below them); the second pass, on
    planes close around the waist, lands on the brute-force minimiser to 3e-8 m.
    """
    rng = np.random.default_rng(0)
    n, half = 14, 250.0
    points = np.array([0.0, 0.0, waist]) + rng.normal(0, 2e-6, size=(n, 3))
    directions = np.column_stack([0.3 + rng.uniform(-6e-4, 6e-4, n), rng.uniform(-6e-4, 6e-4, n), np.ones(n)])
    upper = points + (half - points[:, 2:3]) * directions
    lower = points + (-half - points[:, 2:3]) * directions
    oracle, _ = brute_force_sweep_local(upper, lower, np.linspace(-1500, 1500, 3001))
    np.testing.assert_allclose(sweep(upper, lower).point, oracle, atol=1e-6)


def test_two_cluster_bundle_is_degenerate():
    """Two clusters meeting at two heights, fanned across each other: two local minima of d.

    Cluster A meets at z = -20 with its rays fanned in x, cluster B at z = 25 fanned in y; the
    cut is then ~diag((z + 20)^2 s_A^2, (z - 25)^2 s_B^2) and |M| nearly vanishes at both.
    """
    rng = np.random.default_rng(6)
    points = np.vstack([np.tile([0.0, 0.0, -20.0], (5, 1)), np.tile([0.0, 0.0, 25.0], (5, 1))])
    points += rng.normal(0, 0.05, size=(10, 3))
    fan = rng.uniform(-0.5, 0.5, 10)
    wobble = rng.normal(0, 0.01, 10)
    directions = np.column_stack([np.where(np.arange(10) < 5, fan, wobble), np.where(np.arange(10) < 5, wobble, fan), np.ones(10)])
    bundle = _bundle(points, directions, half=60.0)
    result = hourglass(bundle, rotate=False)
    assert result.degenerate and result.n_minima == 2
    heights = np.linspace(-60, 60, 2401)
    _, values = brute_force_sweep(bundle, FRAME, heights)
    z = -60.0 + result.minima * 120.0
    local = [i for i in range(1, len(values) - 1) if values[i] < values[i - 1] and values[i] < values[i + 1]]
    assert len(local) == 2
    np.testing.assert_allclose(np.sort(z), np.sort(heights[local]), atol=0.1)
    np.testing.assert_allclose(np.sort(z), [-20.0, 25.0], atol=1.0)
    brute_ambiguity = abs(values[local[0]] - values[local[1]])
    assert result.ambiguity == pytest.approx(brute_ambiguity, rel=0.02)
    assert result.ambiguity > 0


def test_rotation_to_vertical():
    rng = np.random.default_rng(7)
    for _ in range(5):
        d = rng.normal(size=3)
        r = rotation_to_vertical(d)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r @ (d * np.sign(d[2])) / np.linalg.norm(d), [0, 0, 1], atol=1e-12)


def test_default_sweeps_horizontal_planes(testbed):
    """The paper's method (and its authors' code) by default; rotation only when asked."""
    bundle = testbed.ray_bundle(datasets.balanced_subset(10))
    default, horizontal, rotated = hourglass(bundle), hourglass(bundle, rotate=False), hourglass(bundle, rotate=True)
    np.testing.assert_array_equal(default.rotation, np.eye(3))
    np.testing.assert_array_equal(default.point, horizontal.point)
    # the testbed's mean ray is tilted 14 deg: the rotated sweep finds another waist
    assert 0.3 < np.linalg.norm(rotated.point - default.point) < 0.6


def test_hourglass_is_close_to_mig_on_the_testbed(testbed):
    """Sec 3.3 / Fig. 5: Hourglass and MIG errors follow the unity line."""
    rng = np.random.default_rng(8)
    differences, errors = [], []
    for n in (20, 50, 200):
        for _ in range(5):
            subset = rng.choice(1000, n, replace=False)
            h = hourglass(testbed.ray_bundle(subset)).point
            m = geoposition(testbed.observations(subset)).point
            differences.append(h - m)
            errors.append(m - datasets.REFERENCE_TRUTH)
    differences, errors = np.array(differences), np.array(errors)
    assert np.all(np.abs(differences) < 0.5 * np.abs(errors).max(axis=0) + 0.05)
    corr = [np.corrcoef(errors[:, i], errors[:, i] + differences[:, i])[0, 1] for i in range(3)]
    assert min(corr) > 0.9


def test_bad_bundles():
    rng = np.random.default_rng(9)
    point = np.zeros(3)
    with pytest.raises(TooFewImagesError, match="at least 3"):
        hourglass(_bundle(np.tile(point, (2, 1)), _directions(rng, 2)))
    coincident = _bundle(np.tile(point, (4, 1)), np.tile([0.1, 0.2, 1.0], (4, 1)))
    with pytest.raises(DegenerateGeometryError, match="coincident"):
        hourglass(coincident)
    parallel = _bundle(rng.normal(0, 1, size=(5, 3)) * [1, 1, 0], np.tile([0.1, 0.2, 1.0], (5, 1)))
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        hourglass(parallel)
    fan = np.column_stack([rng.uniform(-0.5, 0.5, 5), np.zeros(5), np.ones(5)])
    with pytest.raises(DegenerateGeometryError, match="coplanar"):
        hourglass(_bundle(np.tile(point, (5, 1)) + [[0, 0, 0]], fan), rotate=False)
    upper, lower = FRAME.to_crs(np.array([[0, 0, 10.0], [5, 0, 0], [0, 1, 12]]), UTM), FRAME.to_crs(
        np.array([[0, 0, -10.0], [-5, 0, 0], [1, 0, -9]]), UTM
    )
    with pytest.raises(DegenerateGeometryError, match="horizontal"):
        hourglass(RayBundle(upper, lower, UTM), rotate=False)
    with pytest.raises(NonFiniteError):
        RayBundle(np.full((3, 3), np.nan), np.zeros((3, 3)), ECEF)


@pytest.mark.parametrize("rotate", [False, True])
def test_sweep_many_equals_sweep_bundle_by_bundle(rotate):
    """The vectorised sweep of batch geopositioning is the scalar one, in either plane choice."""
    from gtsam_mig.estimation.hourglass import sweep_many

    rng = np.random.default_rng(8)
    counts = rng.integers(4, 9, size=12)
    starts = np.concatenate([[0], np.cumsum(counts)])
    upper, lower = [], []
    for n in counts:
        waist = rng.normal(0, 30, 3)
        directions = _directions(rng, int(n))
        upper.append(waist + 400 * directions + rng.normal(0, 0.5, (n, 3)))
        lower.append(waist - 300 * directions + rng.normal(0, 0.5, (n, 3)))
    upper, lower = np.concatenate(upper), np.concatenate(lower)
    points, done = sweep_many(upper, lower, starts, rotate)
    assert done.all()
    for k in range(len(counts)):
        rows = slice(starts[k], starts[k + 1])
        np.testing.assert_allclose(points[k], sweep(upper[rows], lower[rows], rotate).point, atol=1e-8)


def test_a_polished_chain_that_lands_on_its_neighbour_keeps_the_minimum():
    """d'(lambda) with a near-double root 6e-4 from a simple one (a simulated 5-ray bundle):
    polishing the double root's mean carries it onto the simple root; counted twice, the
    minimum there hid between two equal probes ("no minimum")."""
    from gtsam_mig.estimation.hourglass import _local_minima, _stationary_points

    quartic = np.array([float.fromhex(h) for h in (
        "0x1.93983af47e061p+26", "-0x1.8a3b3ddabd16ap+29", "0x1.20d062c9b9edfp+31",
        "-0x1.7826c286d7567p+31", "0x1.6f6cb7ea9c54cp+30")])
    stationary = _stationary_points(quartic)
    assert len(stationary) == len(np.unique(stationary))
    minima = _local_minima(quartic, stationary)
    assert len(minima) == 1
    derivative = np.polynomial.polynomial.polyder(quartic)
    assert abs(np.polynomial.polynomial.polyval(minima[0], derivative)) < 1e-6 * np.abs(derivative).max()
    upper = np.array([[-81.09549963255449, 108.35437548852777, 500.0], [-10.380317871768565, 293.7014751151414, 500.0],
                      [-155.45150368142814, -29.465432015473134, 500.0], [91.10623221668436, -3.1660804918178727, 500.0],
                      [-26.572745821910033, 38.56165089826015, 500.0]])
    lower = np.array([[24.38833301158084, -15.741688024526724, -500.0], [-48.769237245891006, -209.14419798117683, -500.0],
                      [102.79396704937561, 128.8851684222521, -500.0], [-156.33191447044337, 101.59065701923313, -500.0],
                      [-32.868075223379705, 58.023911323046455, -500.0]])
    result = sweep(upper, lower)
    assert abs(result.lambda_min - minima[0]) < 1e-3
