"""benchmarks/bench_batch_floor.py's floors: the same answer as geoposition_many, from the same RPC.

The floors are a benchmark's minimal geopositioning (one fused compiled loop; vectorised numpy);
their timings mean something only if they compute what the batch computes: these tests hold their
points, covariances and iterations to the batch's, the compiled floor's inline RPC to
``RPCModel.project`` and its partials to central differences, and the numpy floor's evaluations
to the batch's calls. The numpy floor's tests run without numba.
"""

from __future__ import annotations

import numpy as np
import pytest
from benchmark_modules import benchmark_module

from gtsam_mig.estimation.batch import geoposition_many
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geodesy.bodies import WGS84
from gtsam_mig.geodesy.frames import GEODETIC, ecef_to_geodetic_arrays, to_geocentric, transform
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

needs_numba = pytest.mark.skipif(not compiled.available(), reason="the compiled floor needs numba")


@pytest.fixture(scope="module")
def floor():
    yield from benchmark_module("bench_batch_floor")


@pytest.fixture(scope="module")
def block():
    return rpc_block(300, 5, seed=1)


@pytest.fixture(autouse=True)
def compiled_batch(monkeypatch):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")


@needs_numba
def test_floor_agrees_with_the_batch(floor, block):
    batch, truth = block
    tables = floor.rpc_tables(batch.sensors)
    found = floor.geoposition_floor(batch, tables, chunk=128)  # several calls of the compiled loop
    points = geoposition_many(batch).points
    assert np.all(found.status == floor.OK) and np.all(points["status"] == "ok")
    assert np.abs(found.ecef - points["point_ecef"]).max() <= 1e-6
    reference = points["covariance_enu"]
    scale = np.abs(reference).max(axis=(1, 2), keepdims=True)
    assert (np.abs(found.covariance_enu - reference) / scale).max() <= 1e-6
    assert np.array_equal(found.iterations, points["iterations"])
    # the counts are the batch's: 2 evaluations per observation in the iteration, 2 conversions per point
    assert found.counts[1] == 2 * len(batch) and found.counts[2] == 2 * batch.n_points
    # one 3x3 factorisation for the start, one per iteration, one for C^g
    assert found.counts[3] == np.sum(found.iterations + 2)
    # the solutions are near the truth the block was simulated from (not merely equal to the batch)
    assert np.abs(points["point_geodetic"][:, :2] - truth[:, :2]).max() < 1e-4


@needs_numba
def test_start_is_the_batchs(floor, block):
    batch, _ = block
    start = floor.geoposition_floor(batch, floor.rpc_tables(batch.sensors), start_only=True)
    points = geoposition_many(batch).points
    initial = to_geocentric(points["initial_point"], GEODETIC, WGS84)
    assert np.all(start.status == floor.OK) and np.all(start.iterations == 0)
    assert np.abs(start.ecef - initial).max() <= 1e-6


@needs_numba
def test_recording_replays_the_same_evaluations(floor, block):
    batch, _ = block
    tables = floor.rpc_tables(batch.sensors)
    counts = floor.geoposition_floor(batch, tables).counts
    recorded = floor.geoposition_floor(batch, tables, counts=counts)
    assert np.array_equal(recorded.counts, counts)
    assert len(recorded.rpc_image) == counts[0] + counts[1] and np.all(np.isfinite(recorded.rpc_ground))
    # the first conversion of each point is at the origin of its start frame
    first = np.flatnonzero(np.r_[True, recorded.enu_frame[1:] != recorded.enu_frame[:-1]])
    assert np.array_equal(recorded.enu_frame[first], np.arange(batch.n_points))
    assert np.all(recorded.enu_point[first] == 0.0)
    by_image = [recorded.rpc_ground[recorded.rpc_image == j] for j in range(len(batch.sensors))]
    expected = sum(float(s.rpc.project(g).image.sum() + s.rpc.project(g).ground_partials.sum())
                   for s, g in zip(batch.sensors, by_image))
    assert floor.compiled_replay(by_image, tables, step=500) == pytest.approx(expected, rel=1e-12)


def _evaluations(floor, tables, j, ground):
    return np.array([floor.rpc_point(tables.coefficients, tables.normalisation, tables.bias, j, *g) for g in ground])


@needs_numba
def test_inline_rpc_equals_project_and_central_differences(floor, block):
    batch, _ = block
    sensors = list(batch.sensors)
    sensors[1] = BiasedRPCModel(sensors[1].rpc, parameters=[0.7, -1.3])  # the image bias is added
    tables = floor.rpc_tables(sensors)
    rng = np.random.default_rng(4)
    for j, sensor in enumerate(sensors):
        c = sensor.rpc.coefficients
        ground = np.column_stack([c.lon_offset + c.lon_scale * rng.uniform(-1, 1, 20),
                                  c.lat_offset + c.lat_scale * rng.uniform(-1, 1, 20),
                                  c.height_offset + c.height_scale * rng.uniform(-1, 1, 20)])
        mine = _evaluations(floor, tables, j, ground)
        projection = sensor.project(ground)
        np.testing.assert_allclose(mine[:, :2], projection.image, rtol=1e-12, atol=0)
        np.testing.assert_allclose(mine[:, 2:].reshape(-1, 2, 3), projection.ground_partials, rtol=1e-9,
                                   atol=1e-9 * np.abs(projection.ground_partials).max())
        steps = np.array([1e-7, 1e-7, 1e-3])  # degrees, degrees, metres
        for axis in range(3):
            shift = np.zeros(3)
            shift[axis] = steps[axis]
            central = (_evaluations(floor, tables, j, ground + shift)[:, :2]
                       - _evaluations(floor, tables, j, ground - shift)[:, :2]) / (2 * steps[axis])
            np.testing.assert_allclose(mine[:, 2 + axis::3], central, rtol=1e-6,
                                       atol=1e-6 * np.abs(mine[:, 2:]).max())


@needs_numba
def test_stand_in_partials_are_its_central_differences(floor, block):
    batch, _ = block
    tables = floor.rpc_tables(batch.sensors)
    c = batch.sensors[0].rpc.coefficients
    point = np.array([c.lon_offset + 0.003, c.lat_offset - 0.002, 1750.0])
    value = np.array(floor.stand_in_point(tables.first, tables.normalisation, tables.bias, 0, *point,
                                          tables.reference_height))
    for axis, step in enumerate((1e-6, 1e-6, 1.0)):
        shift = np.zeros(3)
        shift[axis] = step
        up, down = (np.array(floor.stand_in_point(tables.first, tables.normalisation, tables.bias, 0, *(point + s),
                                                  tables.reference_height)) for s in (shift, -shift))
        np.testing.assert_allclose(value[2 + axis::3], (up[:2] - down[:2]) / (2 * step), rtol=1e-6)


def test_floor_refuses_what_it_does_not_model(floor, block):
    batch, _ = block
    affine = BiasedRPCModel(batch.sensors[0].rpc, affine=True)
    with pytest.raises(InputError, match="offsets"):
        floor.rpc_tables([affine, *batch.sensors[1:]])



def test_numpy_floor_agrees_with_the_numpy_batch(floor, block, monkeypatch):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "0")
    batch, _ = block
    tables = floor.rpc_tables(batch.sensors)
    points = geoposition_many(batch, chunk_size=128).points
    assert np.all(points["status"] == "ok")
    reference = points["covariance_enu"]
    scale = np.abs(reference).max(axis=(1, 2), keepdims=True)
    batch_rows = floor.batch_evaluations(batch, 128)  # the batch's RPCModel.project rows per phase
    for geodesy in ("closed", "frames"):
        calls = []
        ecef, covariance, iterations, counts = floor.geoposition_numpy_floor(batch, tables, chunk=128,
                                                                            geodesy=geodesy, calls=calls)
        assert np.abs(ecef - points["point_ecef"]).max() <= 1e-6
        assert (np.abs(covariance - reference) / scale).max() <= 1e-6
        assert np.array_equal(iterations, points["iterations"])
        assert (counts[0], counts[1]) == (batch_rows["start"], batch_rows["iteration"])
        assert sum(len(g) for _, g in calls) == counts[0] + counts[1]
        assert counts[2] == 2 * batch.n_points and counts[3] == 4 * batch.n_points
    assert floor.compiled.enabled() is False  # the numpy floor leaves the caller's setting as it found it


def test_numpy_conversions_are_pyprojs(floor):
    rng = np.random.default_rng(7)
    geodetic = np.column_stack([rng.uniform(-180, 180, 200), rng.uniform(-89, 89, 200), rng.uniform(-500, 9000, 200)])
    ecef = transform(geodetic, GEODETIC, WGS84.geocentric)
    x, y, z, sl, cl, sp, cp = floor._ecef_numpy(*geodetic.T, WGS84.semi_major_m, WGS84.eccentricity_squared)
    np.testing.assert_allclose(np.column_stack([x, y, z]), ecef, rtol=0, atol=1e-8)
    ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_arrays(*ecef.T, WGS84.semi_major_m, WGS84.eccentricity_squared)
    assert ok.all()
    pyprojs = transform(ecef, WGS84.geocentric, GEODETIC)  # PROJ's one-step formula, not the exact inverse (~1e-6 m)
    np.testing.assert_allclose(np.degrees(lon), pyprojs[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.degrees(lat), pyprojs[:, 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(h, pyprojs[:, 2], rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.column_stack([sin_phi, cos_phi]), np.column_stack([np.sin(lat), np.cos(lat)]),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.column_stack([sl, cl, sp, cp]), np.column_stack(
        [np.sin(np.radians(geodetic[:, 0])), np.cos(np.radians(geodetic[:, 0])), np.sin(np.radians(geodetic[:, 1])),
         np.cos(np.radians(geodetic[:, 1]))]), rtol=0, atol=0)


def test_numpy_floor_refuses_other_layouts(floor, block):
    batch, _ = block
    shuffled = type(batch)(batch.sensors, batch.point_index[::-1].copy(), batch.image_index[::-1].copy(),
                           batch.measurements[::-1].copy(), batch.measurement_covariances[::-1].copy())
    with pytest.raises(InputError, match="every point seen by every image"):
        floor.grid_layout(shuffled)
