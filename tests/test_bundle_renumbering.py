"""The Schur route's renumbering of points along the images (:mod:`gtsam_mig.estimation.bundle.renumbering`)
and the retained heap (:mod:`gtsam_mig.plumbing.heap`): the solver's memory layout, never its answer."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation.bundle import evaluation, solve_bundle
from gtsam_mig.estimation.bundle.renumbering import RenumberedEngine, Renumbering
from gtsam_mig.experiments.bundle_testbed import sparse_bundle_testbed
from gtsam_mig.plumbing import heap
from gtsam_mig.plumbing.errors import CovarianceError, ShapeError


def _relative(a, b) -> float:
    a, b = np.nan_to_num(np.asarray(a)), np.nan_to_num(np.asarray(b))
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def test_points_are_numbered_by_their_first_image_and_the_observations_by_image_and_point():
    problem, _ = sparse_bundle_testbed(n_images=30, n_points=300, n_control=3, seed=5, distinct_geometries=3)
    r = Renumbering.of(problem)
    assert r is not None
    inner = r.problem(problem)
    first = np.full(problem.n_points, problem.n_observations)
    np.minimum.at(first, inner.point_index, inner.image_index)
    assert np.all(np.diff(first) >= 0)
    codes = inner.image_index * problem.n_points + inner.point_index
    assert np.all(np.diff(codes) > 0)  # by image, then point (no image sees a point twice here)
    # each internal observation is its caller observation, its point renumbered
    np.testing.assert_array_equal(inner.point_index, r.point[problem.point_index[r.observation]])
    np.testing.assert_array_equal(inner.measurements, problem.measurements[r.observation])
    np.testing.assert_array_equal(inner.initial_points[r.point], problem.initial_points)
    assert {int(r.caller_point[j]) for j in inner.control} == set(problem.control)
    np.testing.assert_array_equal(
        r.caller_observations(r.internal_observations(problem.image_index)), problem.image_index
    )
    assert Renumbering.of(inner) is None  # already in that order: solved as given


def test_renumbered_solution_equals_the_solution_in_the_callers_numbering(monkeypatch):
    """Points, every covariance, residuals, J C_x J', the point gains, a point pair and the fit
    mask are those of the solver run on the caller's numbering to 1e-9 (banded route, a mask
    that leaves some points with fewer views, a given start)."""
    problem, _ = sparse_bundle_testbed(n_images=80, n_points=800, n_control=5, seed=3, distinct_geometries=4)
    rng = np.random.default_rng(0)
    active = rng.random(problem.n_observations) > 0.05
    start = (problem.initial_points + rng.normal(0.0, 0.5, problem.initial_points.shape), [np.zeros(2)] * 80)
    fast = solve_bundle(problem, active=active, initial=start)
    assert isinstance(fast._covariances, RenumberedEngine) and fast._covariances.reduced.banded is not None
    monkeypatch.setattr(Renumbering, "of", classmethod(lambda cls, problem: None))
    plain = solve_bundle(problem, active=active, initial=start)
    assert not isinstance(plain._covariances, RenumberedEngine)
    assert fast.iterations == plain.iterations and fast.reason == plain.reason
    np.testing.assert_array_equal(fast.used, plain.used)
    np.testing.assert_array_equal(fast.determined, plain.determined)
    assert _relative(fast.points, plain.points) < 1e-9
    assert max(_relative(a, b) for a, b in zip(fast.parameters, plain.parameters)) < 1e-9
    assert _relative(fast.point_covariances(), plain.point_covariances()) < 1e-9
    assert max(_relative(a, b) for a, b in zip(fast.parameter_covariances(), plain.parameter_covariances())) < 1e-9
    assert _relative(fast.residuals(), plain.residuals()) < 1e-9
    assert _relative(fast.diagnostics().explained_covariances, plain.diagnostics().explained_covariances) < 1e-9
    assert _relative(fast._covariances.point_gains(), plain._covariances.point_gains()) < 1e-9
    for a, b in zip(fast._covariances.joint_blocks(), plain._covariances.joint_blocks()):
        assert _relative(a, b) < 1e-9
    j = int(np.flatnonzero(fast.determined)[0])
    k = int(np.flatnonzero(problem.image_index == problem.image_index[problem.point_index == j][0])[-1])
    k = int(problem.point_index[k])  # a point seen in one of j's images: within the band
    assert _relative(fast.point_pair_covariance(j, k), plain.point_pair_covariance(j, k)) < 1e-9
    assert _relative(fast.point_covariance(j), plain.point_covariance(j)) < 1e-9


def test_messages_and_refusals_name_the_callers_points():
    problem, _ = sparse_bundle_testbed(n_images=80, n_points=800, n_control=5, seed=3, distinct_geometries=4)
    with pytest.raises(ShapeError, match="observation mask"):
        solve_bundle(problem, active=np.ones(problem.n_observations, dtype=int))
    solution = solve_bundle(problem)
    images = [set(problem.image_index[problem.point_index == j].tolist()) for j in range(problem.n_points)]
    j, k = next(
        (j, k) for j in range(problem.n_points) for k in range(problem.n_points) if max(images[k]) - min(images[j]) > 40
    )  # far apart along the strip: outside the band
    with pytest.raises(CovarianceError, match=f"points {j} and {k}:"):
        solution.point_pair_covariance(j, k)


def test_retained_heap_is_reentrant_and_restores_on_errors():
    assert heap.available() == (heap._glibc() is not None)
    with heap.retained_heap():
        with heap.retained_heap():
            assert heap._depth == 2
            block = np.ones(10_000_000)  # 80 MB: from the heap inside the scope
        assert heap._depth == 1 and block.sum() == 1e7
    assert heap._depth == 0
    with pytest.raises(ValueError, match="inside"), heap.retained_heap():
        raise ValueError("inside")
    assert heap._depth == 0


def test_retained_heap_leaves_glibc_as_its_own_adjustment_would(monkeypatch):
    """On leaving, the thresholds are glibc's dynamic ones at their ceiling, not its start-up
    128 KiB (which would map and zero every numpy temporary above 128 KiB afresh from then on)."""
    calls = []

    class FakeLibc:
        def mallopt(self, option, value):
            calls.append((option, value))
            return 1

        def malloc_trim(self, pad):
            calls.append(("trim", pad))
            return 1

    monkeypatch.setattr(heap, "_glibc", lambda: FakeLibc())
    with heap.retained_heap():
        assert calls == [(heap.M_TRIM_THRESHOLD, -1), (heap.M_MMAP_MAX, 0)]
    assert calls[2:] == [(heap.M_MMAP_MAX, 65536), (heap.M_MMAP_THRESHOLD, 32 * 1024 * 1024),
                         (heap.M_TRIM_THRESHOLD, 64 * 1024 * 1024), ("trim", 0)]


def test_solutions_in_the_retained_heap_are_the_same(monkeypatch):
    """The heap only moves where the arrays live: forced on for a small block, the same solution."""
    problem, _ = sparse_bundle_testbed(n_images=80, n_points=800, n_control=5, seed=3, distinct_geometries=4)
    plain = solve_bundle(problem)
    monkeypatch.setattr(evaluation, "RETAINED_HEAP_MIN_OBSERVATIONS", 0)
    kept = solve_bundle(problem)
    assert kept.iterations == plain.iterations
    assert _relative(kept.points, plain.points) < 1e-12
    assert _relative(kept.point_covariances(), plain.point_covariances()) < 1e-12
    assert heap._depth == 0
