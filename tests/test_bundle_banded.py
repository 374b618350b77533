"""The block-banded Cholesky and its selected inverse (Takahashi's recursion) against dense linear
algebra, and the banded route of the bundle adjustment against the dense route it replaces."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest

from gtsam_mig.estimation.bundle import banded, schur, solve_bundle
from gtsam_mig.experiments.bundle_testbed import sparse_bundle_testbed
from gtsam_mig.geodesy.frames import GEODETIC
from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError


def _shuffled_strip(n: int, k: int, bandwidth: int, seed: int = 0):
    """A random SPD matrix on n images (k parameters each) coupled within `bandwidth` places of
    a strip, the images numbered in a random order; its coupled pairs."""
    rng = np.random.default_rng(seed)
    label = rng.permutation(n)
    pairs = [(label[a], label[b]) for a in range(n) for b in range(a, min(n, a + bandwidth + 1))]
    s = np.zeros((n * k, n * k))
    for i, j in pairs:
        block = rng.normal(size=(k, k))
        s[i * k : i * k + k, j * k : j * k + k] += block
        s[j * k : j * k + k, i * k : i * k + k] += block.T
    s += np.eye(n * k) * (np.abs(s).sum(axis=1).max() + 1.0)
    return s, np.array(pairs)


def _factor(s, pairs, k):
    off = pairs[pairs[:, 0] != pairs[:, 1]]
    layout = banded.BandedLayout.of(off[:, 0], off[:, 1], len(s) // k, k)
    both = np.concatenate([pairs, off[:, ::-1]])
    stacked = np.zeros((layout.n_image_blocks + 1, k, k))
    stacked[layout.image_block_index(both[:, 0], both[:, 1])] = [
        s[i * k : i * k + k, j * k : j * k + k] for i, j in both
    ]
    return banded.BandedCholesky(layout, *layout.band_blocks(stacked[:-1]))


@pytest.mark.parametrize(("n", "k", "bandwidth", "min_group"), [(50, 2, 3, 1), (41, 3, 5, 4), (7, 2, 2, 16)])
def test_selected_inverse_equals_the_dense_inverse_within_the_band(n, k, bandwidth, min_group, monkeypatch):
    monkeypatch.setattr(banded, "MIN_GROUP", min_group)
    s, pairs = _shuffled_strip(n, k, bandwidth)
    factor = _factor(s, pairs, k)
    assert factor.layout.group == min(max(bandwidth, min_group), n)  # reverse Cuthill-McKee undid the shuffle
    inverse = np.linalg.inv(s)
    rhs = np.random.default_rng(1).normal(size=n * k)
    np.testing.assert_allclose(
        factor.solve(rhs), np.linalg.solve(s, rhs), rtol=0, atol=1e-12 * np.abs(np.linalg.solve(s, rhs)).max()
    )
    selected = factor.selected_inverse()
    for a, b in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 1], pairs[:, 0])):
        want = np.array([inverse[i * k : i * k + k, j * k : j * k + k] for i, j in zip(a, b)])
        assert np.abs(selected.blocks(a, b) - want).max() <= 1e-12 * np.abs(inverse).max()


def test_pairs_outside_the_band_and_singular_matrices_are_refused(monkeypatch):
    monkeypatch.setattr(banded, "MIN_GROUP", 1)
    s, pairs = _shuffled_strip(30, 2, 2)
    factor = _factor(s, pairs, 2)
    position = factor.layout.position
    far = (int(np.argmin(position)), int(np.argmax(position)))  # the two ends of the strip
    with pytest.raises(InputError, match="outside the band"):
        factor.selected_inverse().blocks(np.array([far[0]]), np.array([far[1]]))
    s[:2, :] = 0.0
    s[:, :2] = 0.0
    with pytest.raises(DegenerateGeometryError, match="singular"):
        _factor(s, pairs, 2)


def test_banded_route_equals_the_dense_route(monkeypatch):
    """Every point and image covariance and every observation's J C_x J' (which need the
    off-diagonal image blocks and the point-image blocks) equal the dense inverse's to 1e-9."""
    problem, _ = sparse_bundle_testbed(n_images=80, n_points=800, n_control=5, seed=3, distinct_geometries=4)
    fast = solve_bundle(problem)
    reduced = fast._covariances.reduced
    assert reduced.banded is not None and reduced.banded.layout.n_blocks >= 4
    monkeypatch.setattr(schur, "DENSE_S_MAX_IMAGES", 10_000)
    dense = solve_bundle(problem)
    assert dense._covariances.reduced.dense_s and fast.iterations == dense.iterations

    def relative(a, b):
        return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(b).max())

    assert relative(fast.points, dense.points) < 1e-9
    points, dense_points = fast.point_covariances(), dense.point_covariances()
    assert max(relative(a, b) for a, b in zip(points, dense_points)) < 1e-9
    assert max(relative(a, b) for a, b in zip(fast.parameter_covariances(), dense.parameter_covariances())) < 1e-9
    _, c_xp, c_ii = fast._covariances.joint_blocks()
    _, d_xp, d_ii = dense._covariances.joint_blocks()
    assert relative(c_xp, d_xp) < 1e-9 and relative(c_ii, d_ii) < 1e-9
    assert relative(fast.diagnostics().explained_covariances, dense.diagnostics().explained_covariances) < 1e-9


def test_images_in_several_ground_frames_give_the_same_solution():
    """The evaluator groups observations by their sensors' ground CRS: images split over two (equal)
    CRS objects take the per-frame gathers and must give what one frame gives."""
    problem, _ = sparse_bundle_testbed(n_images=12, n_points=60, n_control=3, seed=2, distinct_geometries=4)
    one = solve_bundle(problem)
    split, _ = sparse_bundle_testbed(n_images=12, n_points=60, n_control=3, seed=2, distinct_geometries=4)
    other = pyproj.CRS.from_wkt(GEODETIC.to_wkt())  # equal, but another frame to the evaluator
    for img in split.images[::3]:
        img.crs = other
    two = solve_bundle(split)
    assert len(two._covariances.evaluator.crs_list) == 2
    np.testing.assert_allclose(two.points, one.points, rtol=0, atol=1e-9)
    np.testing.assert_allclose(two.point_covariances(), one.point_covariances(), rtol=1e-9, atol=0)


def test_longer_strips_need_no_more_iterations():
    """Marquardt's damping slows a strip's weak long-wavelength modes most (solve.INITIAL_DAMPING):
    the iterations must not grow with the strip, and the stop must not come early (a solve run to
    the cost's noise agrees)."""
    counts = []
    for n_images in (20, 80):
        problem, _ = sparse_bundle_testbed(n_images, 100 * n_images)
        solution = solve_bundle(problem)
        tight = solve_bundle(problem, relative_tolerance=0.0, max_iterations=8)
        counts.append(solution.iterations)
        assert solution.converged and np.abs(solution.points - tight.points).max() < 1e-7
    assert counts[1] <= counts[0] <= 3
