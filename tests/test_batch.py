"""Batch geopositioning agrees with per-point MIG through GTSAM, point by point, and fails per point."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from batch_blocks import SUBSET_SIZES, subsets_of_testbed

from gtsam_mig.estimation import snooping
from gtsam_mig.estimation.batch import BatchObservations, chunks, geoposition_many
from gtsam_mig.estimation.hourglass import hourglass
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.experiments.synthetic import SyntheticTestbed, rpc_block
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import GeometryError, InputError, ShapeError
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning, BiasedRPCModel
from gtsam_mig.sensors.rpc_readers import read_rpc

RTOL = 1e-9


def observations_of(batch: BatchObservations, k: int) -> list[ImageObservation]:
    """Point k of a batch as the per-point route's input, in the batch's row order."""
    rows = np.nonzero(batch.point_index == k)[0]
    return [
        ImageObservation(batch.sensors[batch.image_index[r]], batch.measurements[r], batch.measurement_covariances[r],
                         batch.image_ids[batch.image_index[r]])
        for r in rows
    ]


def assert_same_as_geoposition(batch: BatchObservations, result, points, rtol: float = RTOL) -> None:
    """Every listed point of `result` equals geoposition() of its observations (`rtol` relative)."""
    for k in points:
        single = geoposition(observations_of(batch, k), crs=result.crs)
        row = result.points[k]
        assert row["status"] == "ok"
        assert row["initial_method"] == "ray intersection"  # geoposition's is the Hourglass point for >= 4 images
        assert row["iterations"] == single.iterations
        assert bool(row["converged"]) == single.converged
        frame = LocalFrame.at(single.point, single.crs)
        # metres: 1e-7 m is 1e-14 of the geocentric coordinates and 1e-7 of the standard deviations
        assert np.linalg.norm(frame.from_crs(row["point"], result.crs)) < 100 * rtol
        # The batch's rays are tangents at the middle height (one image-to-ground), geoposition's
        # pass through both heights: the ray intersections differ by the rays' curvature over +/-50 m.
        rays = RayBundle.from_observations(ObservationSet(observations_of(batch, k)), result.crs)
        assert np.linalg.norm(frame.from_crs(row["initial_point"], result.crs)
                              - frame.from_crs(rays.closest_point(), result.crs)) < 1e-3
        for name, value in (("covariance_enu", single.covariance_enu), ("covariance", single.covariance)):
            assert np.abs(row[name] - value).max() <= rtol * np.abs(value).max(), name
        np.testing.assert_allclose([row["ce90"], row["ce90_circular"], row["le90"]],
                                   [single.ce90, single.ce90_circular, single.le90], rtol=rtol)
        np.testing.assert_allclose(row["reference_variance"], single.reference_variance.value, rtol=rtol, atol=1e-12)
        np.testing.assert_allclose(row["reference_variance_p_value"], single.reference_variance.p_value, rtol=10 * rtol, atol=1e-12)
        np.testing.assert_allclose(row["point_geodetic"], single.point_geodetic, rtol=1e-13, atol=100 * rtol)
        rows = result.observations[result.observations["point"] == k]
        np.testing.assert_allclose(rows["residual"], single.residuals, atol=10 * rtol)  # pixels
        np.testing.assert_allclose(rows["standardized_residual"], single.standardized_residuals, atol=100 * rtol)


def two_height_starts(batch: BatchObservations, crs) -> tuple[np.ndarray, np.ndarray]:
    """Per point, from rays through image-to-ground at the median reference height +/- 50 m (mig's
    rays): mig's start (the Hourglass point for >= 4 rays; the ray intersection where Hourglassing
    refuses, or < 4 rays), and the rays' least-squares intersection."""
    start, intersection = np.empty((batch.n_points, 3)), np.empty((batch.n_points, 3))
    for k in range(batch.n_points):
        rays = RayBundle.from_observations(ObservationSet(observations_of(batch, k)), crs)
        intersection[k] = rays.closest_point()
        try:
            start[k] = hourglass(rays).point if len(rays) >= 4 else intersection[k]
        except GeometryError:
            start[k] = intersection[k]
    return start, intersection


def test_same_solutions_as_the_hourglass_start():
    """The batch starts at the least-squares intersection of tangent rays (one image-to-ground per
    ray), not at geoposition's start (the Hourglass point of rays through two heights for >= 4
    images): that changes where the iteration begins, not where it ends. On a fixed block of 2-5
    images per point, every point, covariance, residual and iteration count equals that of the
    same batch begun at geoposition's start (1e-8 m)."""
    batch, _ = rpc_block(60, n_images=5, seed=11)
    keep = np.ones(len(batch), dtype=bool)
    for k, dropped in zip(range(45), [3, 2, 1] * 15):  # points 0-44: 2, 3 or 4 of the 5 images
        keep[5 * k:5 * k + dropped] = False
    thinned = BatchObservations(batch.sensors, batch.point_index[keep], batch.image_index[keep],
                                batch.measurements[keep], batch.measurement_covariances[keep])
    result = geoposition_many(thinned, chunk_size=25)
    mig_start, intersection = two_height_starts(thinned, result.crs)
    reference = geoposition_many(thinned, initial=mig_start, chunk_size=25)
    assert np.all(result.ok) and np.all(reference.ok) and np.all(result.points["converged"])
    assert set(result.points["initial_method"]) == {"ray intersection"}
    now, then = result.points, reference.points
    assert np.linalg.norm(now["point_ecef"] - then["point_ecef"], axis=1).max() < 1e-8
    hourglass_points = np.diff(np.flatnonzero(np.r_[True, np.diff(thinned.point_index) != 0, True])) >= 4
    moved = [np.linalg.norm(LocalFrame.at(b, result.crs).from_crs(a, result.crs))
             for a, b in zip(now["initial_point"], mig_start)]
    assert min(np.array(moved)[hourglass_points]) > 1e-3  # the starts differ where mig Hourglasses
    starts = [np.linalg.norm(LocalFrame.at(b, result.crs).from_crs(a, result.crs))
              for a, b in zip(now["initial_point"], intersection)]
    assert max(starts) < 1e-4  # the ECEF tangent's departure from the RPC's ray over +/-50 m
    np.testing.assert_array_equal(now["iterations"], then["iterations"])
    scale = np.abs(then["covariance_enu"]).max(axis=(1, 2), keepdims=True)
    assert (np.abs(now["covariance_enu"] - then["covariance_enu"]) / scale).max() < 1e-9
    np.testing.assert_allclose(result.observations["residual"], reference.observations["residual"], atol=1e-7)
    np.testing.assert_allclose(now["chi_square"], then["chi_square"], rtol=1e-7, atol=1e-9)


@pytest.fixture(scope="module")
def block():
    batch, truth = rpc_block(40, n_images=5, seed=3)
    return batch, truth, geoposition_many(batch, chunk_size=16)


def test_five_rpc_images_equal_per_point_mig(block):
    """Ray-intersection start (n = 5), RPC sensors with ERR_BIAS parameters folded into W."""
    batch, _, result = block
    assert np.all(result.ok) and np.all(result.points["converged"])
    assert set(result.points["initial_method"]) == {"ray intersection"}
    assert_same_as_geoposition(batch, result, [0, 17, 39])


def test_errors_are_consistent_with_the_covariances(block):
    """Monte Carlo over the block's points: the normalised errors are chi-square(3) within a
    generous band (only matching noise is simulated, the common bias is not, so the errors are
    well inside their covariances; the test is that they are not outside)."""
    batch, truth, result = block
    errors = np.array([LocalFrame.at(p, result.crs).from_crs(t, result.crs) for p, t in zip(result.points["point"], truth)])
    mahalanobis = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(result.points["covariance_enu"]), errors)
    assert np.mean(mahalanobis) < 3.0
    assert np.all(result.points["ce90"] > result.points["ce90_circular"] * 0.5)


def test_real_pleiades_triplet_with_ragged_views():
    """Three real DIMAP RPCs; points seen in two or three of them (ray-intersection start)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumedAccuracyWarning)
        rpcs = [read_rpc(datasets.data_path(f)).model for f in datasets.PLEIADES_TRIPLET]
        models = [BiasedRPCModel(r, assumed_bias_m=4.0, assumed_rand_m=0.3) for r in rpcs]
    c = rpcs[0].coefficients
    rng = np.random.default_rng(5)
    ground = np.column_stack([c.lon_offset + 0.3 * c.lon_scale * rng.uniform(-1, 1, 6),
                              c.lat_offset + 0.3 * c.lat_scale * rng.uniform(-1, 1, 6),
                              c.height_offset + rng.uniform(-50, 50, 6)])
    views = [[0, 1, 2], [2, 0], [1, 2], [0, 1, 2], [0, 2], [2, 1, 0]]
    point = np.concatenate([[k] * len(v) for k, v in enumerate(views)])
    image = np.concatenate(views)
    measured = np.array([rpcs[j].ground_to_image(ground[k]) for k, j in zip(point, image)]) + rng.normal(0, 0.3, (len(point), 2))
    covariance = np.array([models[j].random_covariance + 0.09 * np.eye(2) for j in image])
    batch = BatchObservations(models, point, image, measured, covariance, image_ids=["a", "b", "c"])
    result = geoposition_many(batch)
    assert np.all(result.ok)
    assert_same_as_geoposition(batch, result, range(6))


def test_linearized_sensors_ragged_subsets_of_the_testbed(testbed):
    """The authors' testbed (linearized sensors in UTM, zero C_m): every point a different
    ragged subset of 2..9 images, so both starts and the generic frame Jacobian are exercised."""
    batch = subsets_of_testbed(testbed)
    result = geoposition_many(batch)
    assert np.all(result.ok)
    assert set(result.points["initial_method"]) == {"ray intersection"}
    assert_same_as_geoposition(batch, result, range(len(SUBSET_SIZES)))


def test_physical_pushbroom_models():
    """The synthetic WorldView-1-like pushbroom testbed (18 parameters each, ECEF frame).

    The model's partials are central differences of an iterated line time (converged to 1e-7
    lines), so they carry ~1e-9 of relative noise of their own that depends on where the
    iteration starts. The two-image point has one degree of freedom and a poorly determined
    height (286 m^2), which amplifies that noise: geoposition() itself, started from points
    1 mm to 20 m off, gives covariances that differ by up to 2.3e-8 of their largest entry, and
    the batch differs from it by 1.6e-8. So the routes are held equal at 5e-8, above that floor.
    """
    testbed = SyntheticTestbed.generate(2017)
    picks = [[5, 405, 610, 880], [7, 207]]
    used = sorted({i for p in picks for i in p})
    observations = testbed.observations(np.array(used))
    image = np.array([used.index(i) for p in picks for i in p])
    point = np.repeat(np.arange(len(picks)), [len(p) for p in picks])
    measured = np.array([observations[j].measurement for j in image])
    batch = BatchObservations([o.sensor for o in observations], point, image, measured, np.zeros((len(image), 2, 2)))
    result = geoposition_many(batch)
    assert_same_as_geoposition(batch, result, range(len(picks)), rtol=5e-8)


def test_snooping_statistics_and_a_planted_blunder(block):
    batch, _, clean = block
    k, bad_row = 7, int(np.nonzero(batch.point_index == 7)[0][2])
    shifted = batch.measurements.copy()
    shifted[bad_row] += [24.0, -16.0]  # pixels; W^-1 holds the ERR_BIAS of 1 m, ~2 px
    blundered = BatchObservations(batch.sensors, batch.point_index, batch.image_index, shifted,
                                  batch.measurement_covariances)
    result = geoposition_many(blundered)
    assert result.points["worst_observation"][k] == bad_row
    assert result.points["worst_p_value"][k] < 1e-6 and result.suspect[k]
    assert result.points["identifiable"][k]
    assert np.sum(result.suspect) <= 2  # the clean points (at alpha = 0.001) stay clean
    # The statistics are block_statistics of the per-point solution (Q_v = W^-1 - B C^g B').
    single = geoposition(observations_of(blundered, k))
    linearization = ObservationSet(observations_of(blundered, k)).linearize(single.frame, np.zeros(3))
    b = linearization.ground_partials
    expected = snooping.block_statistics(single.residuals, linearization.image_covariance,
                                         b @ single.covariance_enu @ np.transpose(b, (0, 2, 1)))
    rows = result.observations[result.observations["point"] == k]
    np.testing.assert_allclose(rows["statistic"], expected.statistic, rtol=1e-7)
    np.testing.assert_allclose(rows["redundancy"], expected.redundancy, rtol=1e-7)
    assert abs(np.sum(rows["redundancy"]) - (2 * 5 - 3)) < 1e-6  # the redundancy numbers add up to the dof


def test_chunking_does_not_change_the_results(block):
    batch, _, result = block
    again = geoposition_many(batch, chunk_size=7)
    for name in ("point", "covariance", "ce90", "worst_observation", "iterations"):
        np.testing.assert_allclose(again.points[name], result.points[name], rtol=1e-12,
                                   atol=1e-12 * np.abs(result.points[name]).max())
    np.testing.assert_allclose(again.observations["statistic"], result.observations["statistic"], rtol=1e-9, atol=1e-12)


def test_progress_is_reported_per_chunk(block):
    batch, _, _ = block
    calls = []
    geoposition_many(batch, chunk_size=15, progress=lambda done, total, label: calls.append((done, total)))
    assert calls == [(15, 40), (30, 40), (40, 40)]


# --- bad input: per-call errors for the call, per-point errors for points -----------------------


def _small(block):
    batch, _, result = block
    rows = batch.point_index < 6
    return BatchObservations(batch.sensors, batch.point_index[rows], batch.image_index[rows],
                             batch.measurements[rows], batch.measurement_covariances[rows]), result


def test_ragged_arrays_that_do_not_add_up(block):
    batch, _ = _small(block)
    with pytest.raises(ShapeError, match="add up to 31, but there are 30 rows"):
        BatchObservations.from_counts(batch.sensors, [5, 5, 5, 5, 5, 6], batch.image_index,
                                      batch.measurements, batch.measurement_covariances)
    with pytest.raises(ShapeError, match="measurements must have shape"):
        BatchObservations(batch.sensors, batch.point_index, batch.image_index, batch.measurements[:-1],
                          batch.measurement_covariances)
    with pytest.raises(ShapeError, match="image_index must be in 0..4"):
        BatchObservations(batch.sensors, batch.point_index, batch.image_index + 1, batch.measurements,
                          batch.measurement_covariances)
    with pytest.raises(ShapeError, match="must hold integers"):
        BatchObservations(batch.sensors, batch.point_index.astype(float), batch.image_index, batch.measurements,
                          batch.measurement_covariances)
    with pytest.raises(ShapeError, match="initial must have shape"):
        geoposition_many(batch, initial=np.zeros((5, 3)))
    with pytest.raises(InputError, match="chunk_size"):
        geoposition_many(batch, chunk_size=0)


@pytest.mark.parametrize("settings, message", [
    ({"max_iterations": 0}, "max_iterations"), ({"max_iterations": -3}, "max_iterations"), ({"max_iterations": 2.5}, "max_iterations"),
    ({"step_tolerance": float("nan")}, "step_tolerance"), ({"step_tolerance": 0.0}, "step_tolerance"),
    ({"max_condition": float("nan")}, "max_condition"), ({"max_condition": 0.5}, "max_condition"),
])
def test_solver_settings_are_checked_as_geoposition_checks_them(block, settings, message):
    """One validation: what geoposition refuses, geoposition_many refuses with the same message."""
    batch, _ = _small(block)
    with pytest.raises(InputError, match=message) as single:
        geoposition(observations_of(batch, 0), **settings)
    with pytest.raises(InputError, match=message) as many:
        geoposition_many(batch, **settings)
    assert str(single.value) == str(many.value)


@pytest.mark.parametrize("value", [-1, 1.5, "2", True])
def test_max_rejections_is_checked_as_snoop_checks_it(block, value):
    batch, _ = _small(block)
    with pytest.raises(InputError, match="max_rejections must be an integer >= 0"):
        geoposition_many(batch, max_rejections=value)
    with pytest.raises(InputError, match="max_rejections must be an integer >= 0"):
        snooping.snoop(lambda mask: None, 3, max_rejections=value)


def test_bad_points_are_reported_per_point_and_do_not_stop_the_batch(block):
    batch, full = _small(block)
    keep = ~((batch.point_index == 1) & (batch.image_index > 0))  # point 1: one image left
    measurements = batch.measurements[keep].copy()
    point, image = batch.point_index[keep], batch.image_index[keep]
    measurements[np.nonzero(point == 3)[0][1]] = np.nan  # point 3: a NaN row
    covariances = batch.measurement_covariances[keep].copy()
    covariances[np.nonzero(point == 4)[0][0]] = [[1.0, 2.0], [2.0, 1.0]]  # point 4: not a covariance
    # point 5: all five rows from one image -> five identical (parallel) rays
    image = image.copy()
    same = np.nonzero(point == 5)[0]
    image[same], measurements[same] = 0, measurements[same[0]]
    bad = BatchObservations(batch.sensors, point, image, measurements, covariances)
    result = geoposition_many(bad, chunk_size=4)
    assert list(result.points["status"]) == ["ok", "TooFewImagesError", "ok", "NonFiniteError", "CovarianceError",
                                             "DegenerateGeometryError"]
    assert "at least 2 images, got 1" in result.errors[1]
    assert "NaN" in result.errors[3]
    assert "parallel" in result.errors[5]
    assert np.all(np.isnan(result.points["covariance"][~result.ok]))
    assert not np.any(result.points["converged"][~result.ok])
    for k in (0, 2):  # the good points are untouched by their bad neighbours
        np.testing.assert_allclose(result.points["point"][k], full.points["point"][k], rtol=1e-13)
        expected = full.points["covariance"][k]
        np.testing.assert_allclose(result.points["covariance"][k], expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_a_sensor_failing_on_one_point_fails_only_that_point(block):
    batch, full = _small(block)
    strict = [BiasedRPCModel(RPCModel(s.rpc.coefficients, validity="raise", name=s.rpc.name), assumed_bias_m=1.0)
              for s in batch.sensors]
    measurements = batch.measurements.copy()
    measurements[batch.point_index == 2] += 3e4  # far outside every image's validity box
    result = geoposition_many(BatchObservations(strict, batch.point_index, batch.image_index, measurements,
                                                batch.measurement_covariances))
    assert result.points["status"][2] in ("OutsideImageError", "ConvergenceError", "DegenerateGeometryError")
    assert 2 in result.errors
    others = np.arange(6) != 2
    assert np.all(result.ok[others])
    np.testing.assert_allclose(result.points["point"][others], full.points["point"][:6][others], rtol=1e-13)


def test_chunks_bound_the_memory(block):
    batch, _, _ = block
    pieces = chunks(batch, 16)
    assert [len(p.n_images) for p in pieces] == [16, 16, 8]
    assert max(len(p.rows) for p in pieces) == 16 * 5
    assert sorted(np.concatenate([p.rows for p in pieces])) == list(range(len(batch)))


def test_vectorised_ce90_equals_the_scalar_one():
    from gtsam_mig.estimation import accuracy

    rng = np.random.default_rng(2)
    a = rng.normal(size=(60, 2, 2))
    covariances = a @ np.transpose(a, (0, 2, 1)) + 1e-4 * np.eye(2)
    covariances[:3] = [np.eye(2), np.diag([1.0, 1e-8]), np.diag([4.0, 3.999999])]
    expected = [accuracy.ce90(c) for c in covariances]
    np.testing.assert_allclose(accuracy.ce90_many(covariances), expected, rtol=1e-11)


def test_rejection_removes_the_planted_blunder_and_refits(block):
    batch, _, clean = block
    k = 11
    bad_row = int(np.nonzero(batch.point_index == k)[0][1])
    shifted = batch.measurements.copy()
    shifted[bad_row] += [-20.0, 25.0]
    blundered = BatchObservations(batch.sensors, batch.point_index, batch.image_index, shifted,
                                  batch.measurement_covariances)
    result = geoposition_many(blundered, max_rejections=2, chunk_size=16)
    assert result.observations["rejected"][bad_row]
    row = result.points[k]
    assert row["n_rejected"] == 1 and row["n_images"] == 4 and not result.suspect[k]
    kept = [o for o, r in zip(observations_of(blundered, k), np.nonzero(batch.point_index == k)[0]) if r != bad_row]
    single = geoposition(kept)
    np.testing.assert_allclose(row["covariance_enu"], single.covariance_enu, rtol=0,
                               atol=1e-9 * np.abs(single.covariance_enu).max())
    assert np.linalg.norm(LocalFrame.at(single.point, single.crs).from_crs(row["point"], result.crs)) < 1e-7
    untouched = (result.points["n_rejected"] == 0)
    np.testing.assert_array_equal(result.points["point"][untouched], clean.points["point"][untouched])
    assert np.sum(result.observations["rejected"]) == np.sum(result.points["n_rejected"])


def test_condition_limit_fails_exactly_the_ill_conditioned_points(block):
    """The condition-number bound that skips most eigenvalue calls decides as the eigenvalues do."""
    batch, _, full = block
    eigenvalues = np.linalg.eigvalsh(full.points["covariance_enu"])  # C^g = N^-1: the same condition number
    condition = eigenvalues[:, -1] / eigenvalues[:, 0]
    limit = float(np.median(condition))
    result = geoposition_many(batch, max_condition=limit)
    failed = result.points["status"] == "DegenerateGeometryError"
    np.testing.assert_array_equal(failed, condition > limit)
    assert all("condition number" in result.errors[k] for k in np.nonzero(failed)[0])


def test_rows_in_any_order(block):
    """Rows need not be grouped by point: the same results, in the caller's row order."""
    batch, _, full = block
    order = np.random.default_rng(3).permutation(len(batch))
    shuffled = BatchObservations(batch.sensors, batch.point_index[order], batch.image_index[order],
                                 batch.measurements[order], batch.measurement_covariances[order])
    result = geoposition_many(shuffled, chunk_size=16)
    np.testing.assert_array_equal(result.observations["point"], batch.point_index[order])
    np.testing.assert_array_equal(result.observations["image"], batch.image_index[order])
    for name in ("residual", "statistic", "p_value"):
        np.testing.assert_allclose(result.observations[name], full.observations[name][order], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(result.points["point"], full.points["point"], rtol=1e-15)
    np.testing.assert_array_equal(order[result.points["worst_observation"]], full.points["worst_observation"])


def test_numpy_huge_page_setting_is_restored(block):
    multiarray = pytest.importorskip("numpy._core.multiarray")
    if not hasattr(multiarray, "_set_madvise_hugepage"):
        pytest.skip("this numpy does not advise huge pages")
    batch, _, _ = block
    before = multiarray._get_madvise_hugepage()
    geoposition_many(batch)
    assert multiarray._get_madvise_hugepage() == before
