"""benchmarks/rounding_floor.py: its last-place change moves every measurement by exactly one double, and
the batch's points by rounding only."""

from __future__ import annotations

import numpy as np
import pytest
from benchmark_modules import benchmark_module

from gtsam_mig.experiments.synthetic import rpc_block


@pytest.fixture(scope="module")
def rounding_floor():
    yield from benchmark_module("rounding_floor")


def test_every_measurement_moves_to_a_neighbouring_double(rounding_floor):
    batch, _ = rpc_block(40, 3, seed=2)
    moved = rounding_floor.last_place_moved(batch, seed=5).measurements
    given = batch.measurements
    assert np.all(moved != given)
    # one step each way and no further: back to the given value in one step towards it
    assert np.array_equal(np.nextafter(moved, given), given)
    assert 0.2 < np.mean(moved > given) < 0.8
    assert np.array_equal(rounding_floor.last_place_moved(batch, seed=5).measurements, moved)


def test_a_last_place_change_moves_the_points_by_rounding_only(rounding_floor):
    batch, _ = rpc_block(200, 3, seed=2)
    given, moved = rounding_floor.moves(batch, seed=5)
    assert given.shape == (200, 3) and np.all(np.isfinite(given))
    assert np.all(moved >= 0) and moved.max() < 1e-7
