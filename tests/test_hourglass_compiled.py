"""The compiled sweep_many against the numpy one and the scalar sweep.

Realistic satellite geometry, ragged bundle sizes, both plane choices, degenerate bundles mixed
among good ones, and the real testbed's rays. The numpy route is selected by GTSAM_MIG_NUMBA=0.
"""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation import hourglass, hourglass_compiled
from gtsam_mig.estimation.hourglass import rotation_to_vertical, sweep, sweep_many
from gtsam_mig.estimation.hourglass_compiled import sweep_many_compiled
from gtsam_mig.geodesy.frames import ECEF, LocalFrame, transform
from gtsam_mig.plumbing.errors import DegenerateGeometryError

pytest.importorskip("numba")

ORBIT_M = 600e3
PLANES_M = 500.0  # rays given at +/- this height around the ground
POINT_TOL_M = 1e-9


@pytest.fixture
def numpy_sweep_many(monkeypatch):
    """hourglass.sweep_many's numpy body."""

    def run(upper, lower, starts, rotate=False):
        with monkeypatch.context() as patch:
            patch.setenv("GTSAM_MIG_NUMBA", "0")
            return sweep_many(upper, lower, starts, rotate)

    return run


def _satellite_rays(rng: np.random.Generator, n: int, pointing_m: float = 0.3):
    """n rays from satellites 600 km up (off-nadir <= 30 deg, any azimuth) through a ground point,
    each missing it by ~`pointing_m`, given by their points at heights +/- 500 m: (n, 3) twice."""
    ground = rng.normal(0.0, [100.0, 100.0, 30.0])
    off_nadir, azimuth = np.radians(rng.uniform(0.0, 30.0, n)), rng.uniform(0.0, 2 * np.pi, n)
    satellite = ground + ORBIT_M * np.column_stack(
        [np.sin(off_nadir) * np.cos(azimuth), np.sin(off_nadir) * np.sin(azimuth), np.cos(off_nadir)]
    )
    through = ground + rng.normal(0.0, pointing_m, (n, 3))
    direction = satellite - through
    upper = through + (PLANES_M - through[:, 2:]) / direction[:, 2:] * direction
    lower = through + (-PLANES_M - through[:, 2:]) / direction[:, 2:] * direction
    return upper, lower


def _stack(bundles):
    """Rays of a list of bundles [(upper, lower), ...] as sweep_many's (upper, lower, starts)."""
    starts = np.concatenate([[0], np.cumsum([len(upper) for upper, _ in bundles])])
    return np.concatenate([u for u, _ in bundles]), np.concatenate([lo for _, lo in bundles]), starts


def _rows(starts, k):
    return slice(starts[k], starts[k + 1])


def _spread_scale(upper, lower, rotate=False):
    """d's scale, that of its rounding: the squared trace of the larger cut covariance at the
    sweep's two planes (the mean heights of the rays' points, in the swept frame)."""
    centre = 0.5 * (upper.mean(axis=0) + lower.mean(axis=0))
    rotation = rotation_to_vertical(upper.mean(axis=0) - lower.mean(axis=0)) if rotate else np.eye(3)
    upper, lower = (upper - centre) @ rotation.T, (lower - centre) @ rotation.T
    traces = []
    for z in (upper[:, 2].mean(), lower[:, 2].mean()):
        t = (z - lower[:, 2]) / (upper[:, 2] - lower[:, 2])
        traces.append(np.trace(np.cov((lower + t[:, None] * (upper - lower))[:, :2].T, bias=True)))
    return max(traces) ** 2


def _flat(upper, lower):
    """True when the cuts' |covariance| (brute force) stays below 1e-11 of its scale everywhere
    between twice beyond the planes: a coplanar bundle, whatever its rounding."""
    if np.any(upper[:, 2] == lower[:, 2]):
        return False
    spread = []
    for z in np.linspace(-3 * PLANES_M, 3 * PLANES_M, 13):
        t = (z - lower[:, 2]) / (upper[:, 2] - lower[:, 2])
        spread.append(np.linalg.det(np.cov((lower + t[:, None] * (upper - lower))[:, :2].T, bias=True)))
    return max(spread) <= 1e-11 * _spread_scale(upper, lower)


def _assert_agree(compiled, numpy_route, upper, lower, starts, rotate):
    """Compiled points equal numpy's wherever both settle, and the scalar sweep's where only
    the compiled route does (numpy leaves merged roots of d' to sweep()); numpy's flags are
    only given up on bundles that are degenerate: sweep() refuses them, or they are coplanar
    (numpy's verdict on them is rounding), or their two lowest minima of d tie to 1e-12 of d's
    scale (numpy's pick between them is rounding)."""
    (points, done), (expected, expected_done) = compiled, numpy_route
    both = done & expected_done
    np.testing.assert_allclose(points[both], expected[both], rtol=0, atol=POINT_TOL_M)
    for k in np.nonzero(done & ~expected_done)[0]:
        rows = _rows(starts, k)
        np.testing.assert_allclose(points[k], sweep(upper[rows], lower[rows], rotate).point, rtol=0, atol=POINT_TOL_M)
    assert np.all(np.isnan(points[~done]))
    for k in np.nonzero(expected_done & ~done)[0]:
        rows = _rows(starts, k)
        if _flat(upper[rows], lower[rows]):
            continue
        try:
            result = sweep(upper[rows], lower[rows], rotate)
        except DegenerateGeometryError:
            continue
        assert result.degenerate
        assert result.ambiguity <= 1e-12 * _spread_scale(upper[rows], lower[rows], rotate)


@pytest.mark.parametrize("rotate", [False, True])
def test_satellite_bundles_agree_with_numpy_and_scalar(rotate, numpy_sweep_many):
    rng = np.random.default_rng(11)
    bundles = [_satellite_rays(rng, int(n)) for n in rng.integers(3, 13, size=1500)]
    upper, lower, starts = _stack(bundles)
    counts = np.diff(starts)
    compiled = sweep_many_compiled(upper, lower, starts, rotate)
    numpy_route = numpy_sweep_many(upper, lower, starts, rotate)
    _assert_agree(compiled, numpy_route, upper, lower, starts, rotate)
    points, done = compiled
    # ties are three-ray bundles (d vanishes at both minima) and rare otherwise
    assert np.mean(done[counts >= 4] == numpy_route[1][counts >= 4]) >= 0.99
    assert np.mean(done[counts >= 4]) >= 0.9
    for k in np.nonzero(done)[0][::10]:
        scalar = sweep(upper[_rows(starts, k)], lower[_rows(starts, k)], rotate)
        np.testing.assert_allclose(points[k], scalar.point, rtol=0, atol=1e-8)


def _degenerate_bundles(rng: np.random.Generator):
    """(kind, upper, lower) of each kind of bundle Hourglassing refuses, and three-ray bundles."""
    along = np.array([*rng.uniform(-0.3, 0.3, 2), 1.0])
    horizontal_upper, horizontal_lower = _satellite_rays(rng, 5)
    horizontal_upper[2], horizontal_lower[2] = [400.0, 30.0, 5.0], [-400.0, -30.0, 5.0]
    heading = rng.uniform(0.0, np.pi)  # all rays in one vertical plane, oblique to the axes
    fan = np.column_stack([np.outer(rng.uniform(-0.5, 0.5, 6), [np.cos(heading), np.sin(heading)]), np.ones(6)])
    offsets = rng.normal(0.0, 20.0, (6, 3)) * [1, 1, 0]
    shift = np.outer(rng.normal(0.0, 20.0, 6), [np.cos(heading), np.sin(heading), 0.0])
    three_upper, three_lower = _satellite_rays(rng, 3)
    return [
        ("horizontal", horizontal_upper, horizontal_lower),
        ("coincident", np.tile([30.0, -20.0, PLANES_M], (4, 1)), np.tile([-30.0, 20.0, -PLANES_M], (4, 1))),
        ("parallel", offsets + PLANES_M * along, offsets - PLANES_M * along),
        ("coplanar", shift + PLANES_M * fan, shift - PLANES_M * fan),
        ("three rays", three_upper, three_lower),
    ]


@pytest.mark.parametrize("rotate", [False, True])
def test_degenerate_bundles_among_good_ones(rotate, numpy_sweep_many):
    rng = np.random.default_rng(12)
    bundles, kinds = [], []
    for _ in range(20):
        for kind, upper, lower in _degenerate_bundles(rng):
            good = _satellite_rays(rng, int(rng.integers(4, 9)))
            bundles += [good, (upper, lower)]
            kinds += ["good", kind]
    kinds = np.array(kinds)
    upper, lower, starts = _stack(bundles)
    compiled = sweep_many_compiled(upper, lower, starts, rotate)
    numpy_route = numpy_sweep_many(upper, lower, starts, rotate)
    _assert_agree(compiled, numpy_route, upper, lower, starts, rotate)
    done, expected_done = compiled[1], numpy_route[1]
    refused = np.isin(kinds, ["coincident", "parallel", "coplanar"] + ([] if rotate else ["horizontal"]))
    assert not done[refused].any()
    assert not expected_done[refused].any()
    assert np.array_equal(done[kinds == "good"], expected_done[kinds == "good"])
    # where the cuts line up at two heights, d = 0 at both: numpy's pick is rounding, left to sweep()
    three = kinds == "three rays"
    assert (expected_done[three] & ~done[three]).any()
    if not rotate:
        for kind in ("horizontal", "coincident", "parallel", "coplanar"):
            k = int(np.nonzero(kinds == kind)[0][0])
            with pytest.raises(DegenerateGeometryError, match=kind):
                sweep(upper[_rows(starts, k)], lower[_rows(starts, k)])


def test_testbed_bundles(testbed, numpy_sweep_many):
    """The real 1000-image testbed's rays, in subsets of 4 to 60 and all together (beyond one
    summation block of 128, where the compiled sums take another order)."""
    bundle = testbed.ray_bundle()
    frame = LocalFrame(transform(0.5 * (bundle.upper + bundle.lower).mean(axis=0), bundle.crs, ECEF))
    all_upper, all_lower = bundle.in_frame(frame)
    rng = np.random.default_rng(13)
    subsets = [rng.choice(len(all_upper), n, replace=False) for n in rng.integers(4, 61, size=60)]
    subsets.append(np.arange(len(all_upper)))
    upper, lower, starts = _stack([(all_upper[s], all_lower[s]) for s in subsets])
    for rotate in (False, True):
        compiled = sweep_many_compiled(upper, lower, starts, rotate)
        numpy_route = numpy_sweep_many(upper, lower, starts, rotate)
        _assert_agree(compiled, numpy_route, upper, lower, starts, rotate)
        assert compiled[1].all()
        np.testing.assert_allclose(compiled[0][-1], sweep(all_upper, all_lower, rotate).point, rtol=0, atol=1e-8)


def test_sweep_many_dispatches_on_the_switch(monkeypatch):
    calls = []

    def spy(*args):
        calls.append(args)
        return sweep_many_compiled(*args)

    monkeypatch.setattr(hourglass_compiled, "sweep_many_compiled", spy)
    upper, lower, starts = _stack([_satellite_rays(np.random.default_rng(14), 5)])
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")
    fast = hourglass.sweep_many(upper, lower, starts)
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "0")
    slow = hourglass.sweep_many(upper, lower, starts)
    assert len(calls) == 1
    np.testing.assert_allclose(fast[0], slow[0], rtol=0, atol=POINT_TOL_M)


def test_fewer_than_three_rays_are_left_to_the_scalar_route():
    rng = np.random.default_rng(15)
    upper, lower, starts = _stack([_satellite_rays(rng, 5), _satellite_rays(rng, 2), _satellite_rays(rng, 4)])
    points, done = sweep_many_compiled(upper, lower, starts)
    assert done.tolist() == [True, False, True]
    assert np.isnan(points[1]).all()
