"""benchmarks/floor_second_opinion.py: an independent fused floor, held to geoposition_many's answer.

Its timings mean something only if it computes what the batch computes: these tests hold its
points (1e-7 m), covariances (1e-10 relative) and iterations to the batch's, its generated RPC
function to ``RPCModel.project`` and to central differences, its start to the batch's Newton
tolerance (1e-6 px), and its trig-free series and ECEF -> geodetic to numpy and pyproj.
"""

from __future__ import annotations

import numpy as np
import pytest
from benchmark_modules import benchmark_module

from gtsam_mig.estimation.batch import geoposition_many
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geodesy.bodies import WGS84
from gtsam_mig.geodesy.frames import GEODETIC, transform
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

pytestmark = pytest.mark.skipif(not compiled.available(), reason="the second-opinion floor needs numba")


@pytest.fixture(scope="module")
def floor():
    yield from benchmark_module("floor_second_opinion")


@pytest.fixture(scope="module")
def block():
    return rpc_block(300, 5, seed=1)  # 300 points: one full block of 256 and a partial one


@pytest.fixture(autouse=True)
def compiled_batch(monkeypatch):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")


def _held_to_the_batch(found, points):
    assert np.all(points["status"] == "ok")
    assert np.abs(found.ecef - points["point_ecef"]).max() <= 1e-7
    reference = points["covariance_enu"]
    scale = np.abs(reference).max(axis=(1, 2), keepdims=True)
    assert (np.abs(found.covariance_enu - reference) / scale).max() <= 1e-10
    assert np.array_equal(found.iterations, points["iterations"])


def test_floor_gets_the_batchs_answer_on_its_fast_path(floor, block):
    batch, truth = block
    found = floor.second_opinion_floor(batch)
    assert found.off_path == 0  # every point on the fast path: the answer is the floor's own
    _held_to_the_batch(found, geoposition_many(batch).points)
    geodetic = transform(found.ecef, WGS84.geocentric, GEODETIC)
    assert np.abs(geodetic[:, :2] - truth[:, :2]).max() < 1e-4  # near the simulated truth, not only the batch


@pytest.mark.parametrize("images", [2, 3, 8])
def test_other_numbers_of_images(floor, images):
    batch, _ = rpc_block(120, images, seed=5)
    found = floor.second_opinion_floor(batch)
    assert found.off_path == 0
    _held_to_the_batch(found, geoposition_many(batch).points)


@pytest.mark.parametrize("tolerance", [0.0, 3e-5])
def test_points_off_the_fast_path_get_the_batchs_answer(floor, block, tolerance):
    batch, _ = block
    guessed, _ = floor.start_residuals(batch)
    off = np.count_nonzero((guessed >= tolerance).any(axis=0))  # points with a guess not trusted at `tolerance`
    found = floor.second_opinion_floor(batch, start_tolerance=tolerance)
    assert found.off_path == off and (off == batch.n_points if tolerance == 0.0 else 0 < off < batch.n_points)
    _held_to_the_batch(found, geoposition_many(batch).points)


def test_start_is_within_the_batchs_newton_tolerance(floor, block):
    batch, _ = block
    guessed, stepped = floor.start_residuals(batch)
    assert guessed.max() <= 1e-3  # px: the cubic inverse's guesses are all on the fast path ...
    assert stepped.max() < 1e-6  # ... and one Newton step from them is within RPCModel.image_to_ground_many's tolerance


def test_recording_counts_three_evaluations_per_observation(floor, block):
    batch, _ = block
    found = floor.second_opinion_floor(batch, record=True)
    assert found.recorded.shape == (5, 3, 3 * batch.n_points) and np.all(np.isfinite(found.recorded))
    assert np.all(found.evaluations == 3 * batch.n_points)
    t = floor.tables_of(batch.sensors)
    total = floor.replay_evaluations(t.C, t.D, t.meta, found.recorded, found.evaluations)
    assert np.isfinite(total)


def test_generated_rpc_equals_project_and_central_differences(floor, block):
    batch, _ = block
    sensors = list(batch.sensors)
    sensors[1] = BiasedRPCModel(sensors[1].rpc, parameters=[0.7, -1.3])  # the image offsets are added
    t = floor.tables_of(sensors)
    rng = np.random.default_rng(4)
    m = 40
    ground = np.empty((len(sensors), 3, m))
    for j, sensor in enumerate(sensors):
        c = sensor.rpc.coefficients
        ground[j] = [c.lon_offset + c.lon_scale * rng.uniform(-1, 1, m), c.lat_offset + c.lat_scale * rng.uniform(-1, 1, m),
                     c.height_offset + c.height_scale * rng.uniform(-1, 1, m)]

    def evaluate(j, points):
        out = np.empty(8 * floor.BLOCK)
        floor.evaluate_rows(t.C, t.D, t.meta, j, points, 0, out, m)
        return out.reshape(8, floor.BLOCK)[:, :m]

    for j, sensor in enumerate(sensors):
        mine = evaluate(j, ground)
        projection = sensor.project(ground[j].T)
        np.testing.assert_allclose(mine[:2].T, projection.image, rtol=1e-12, atol=0)
        np.testing.assert_allclose(mine[2:].T.reshape(-1, 2, 3), projection.ground_partials, rtol=1e-9,
                                   atol=1e-9 * np.abs(projection.ground_partials).max())
        for axis, step in enumerate((1e-7, 1e-7, 1e-3)):  # degrees, degrees, metres
            shift = np.zeros((len(sensors), 3, 1))
            shift[:, axis] = step
            central = (evaluate(j, ground + shift)[:2] - evaluate(j, ground - shift)[:2]) / (2 * step)
            np.testing.assert_allclose(mine[[2 + axis, 5 + axis]], central, rtol=1e-6, atol=1e-6 * np.abs(mine[2:]).max())


def test_series_are_exact_to_rounding(floor):
    d = np.linspace(-floor.SERIES_LIMIT, floor.SERIES_LIMIT, 2001)
    s, c = np.array([floor.small_sin_cos(x) for x in d]).T
    np.testing.assert_allclose(s, np.sin(d), rtol=4e-16, atol=1e-300)
    np.testing.assert_allclose(c, np.cos(d), rtol=4e-16, atol=0)
    np.testing.assert_allclose([floor.small_atan(x) for x in d], np.arctan(d), rtol=4e-16, atol=1e-300)


def test_geodetic_of_is_pyprojs(floor):
    rng = np.random.default_rng(7)
    geodetic = np.column_stack([rng.uniform(-180, 180, 200), rng.uniform(-85, 85, 200), rng.uniform(-500, 9000, 200)])
    ecef = transform(geodetic, GEODETIC, WGS84.geocentric)
    found = np.array([floor.geodetic_of(*p, WGS84.semi_major_m, WGS84.eccentricity_squared) for p in ecef])
    lon, lat = np.radians(geodetic[:, 0]), np.radians(geodetic[:, 1])
    np.testing.assert_allclose(found[:, :4], np.column_stack([np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)]),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(found[:, 4], geodetic[:, 2], rtol=0, atol=1e-6)


def test_floor_refuses_what_it_does_not_model(floor, block):
    batch, _ = block
    with pytest.raises(InputError, match="offsets"):
        floor.tables_of([BiasedRPCModel(batch.sensors[0].rpc, affine=True), *batch.sensors[1:]])
    shuffled = type(batch)(batch.sensors, batch.point_index[::-1].copy(), batch.image_index[::-1].copy(),
                           batch.measurements[::-1].copy(), batch.measurement_covariances[::-1].copy())
    with pytest.raises(InputError, match="every point seen by every image"):
        floor.second_opinion_floor(shuffled)
