"""Batch geopositioning and the paper experiment on a Dask LocalCluster of 2 worker processes
give the results of one process."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation.batch import geoposition_many
from gtsam_mig.experiments.settergren2017 import ExperimentConfig, run
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.plumbing import distributed
from gtsam_mig.plumbing.errors import MigError

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def client():
    with distributed.dask_client(workers=2) as c:
        yield c


def test_batch_on_two_workers_equals_one_process(client):
    batch, _ = rpc_block(120, seed=4)
    here = geoposition_many(batch, chunk_size=30)
    seen = []
    there = geoposition_many(batch, chunk_size=30, client=client, progress=lambda d, t, _: seen.append(d))
    assert len(client.scheduler_info()["workers"]) == 2
    assert sorted(seen)[-1] == 120 and len(seen) == 4
    for name in here.points.dtype.names:
        np.testing.assert_array_equal(there.points[name], here.points[name], err_msg=name)
    np.testing.assert_array_equal(there.observations, here.observations)


def test_back_to_back_calls_with_the_same_sensors(client, monkeypatch):
    """Each call scatters its sensors under a fresh key: under dask's content hash the calls
    shared one, and the first call's release could delete the data under the second's tasks
    ("lost dependencies": 1 in 20 such pairs failed)."""
    small, _ = rpc_block(2, seed=5)
    batch, _ = rpc_block(60, seed=5)  # the same sensors
    hashes = []
    scatter = client.scatter

    def spy(*args, **kwargs):
        hashes.append(kwargs.get("hash", True))
        return scatter(*args, **kwargs)

    monkeypatch.setattr(client, "scatter", spy)
    expected = geoposition_many(batch, chunk_size=15)
    for _ in range(8):
        geoposition_many(small, client=client)
        again = geoposition_many(batch, chunk_size=15, client=client)
        np.testing.assert_array_equal(again.points["covariance"], expected.points["covariance"])
    assert hashes and not any(hashes)


def test_experiment_on_two_workers_equals_one_process(client):
    config = ExperimentConfig(sizes=(4, 10), k=2, self_projected_sizes=(100,), repetitions=1, subsamples=4, workers=1)
    here, there = run(config), run(config, client=client)
    assert there.subsets == here.subsets
    assert there.self_projected == here.self_projected


def test_a_scheduler_without_dask_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(distributed, "dask_available", lambda: False)
    batch, _ = rpc_block(4)
    with pytest.raises(MigError, match=r"pip install gtsam-mig\[dask\]"):
        geoposition_many(batch, scheduler="tcp://127.0.0.1:8786")
    with pytest.warns(RuntimeWarning, match="one process"):
        result = geoposition_many(batch, workers=2)
    assert np.all(result.ok)
