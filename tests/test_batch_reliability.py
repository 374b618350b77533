"""Reliability of batch geopositioning equals that of one MIG fit per point."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.reliability import batch_reliability, mig_reliability
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet


def _observations_of(batch: BatchObservations, k: int) -> list[ImageObservation]:
    rows = np.flatnonzero(batch.point_index == k)
    return [ImageObservation(batch.sensors[batch.image_index[r]], batch.measurements[r], batch.measurement_covariances[r],
                             str(batch.image_index[r])) for r in rows]


def test_batch_reliability_is_per_point_mig_reliability():
    batch, _ = rpc_block(20, n_images=5, seed=5)
    keep = ~((batch.point_index == 3) & (batch.image_index >= 2))  # point 3 keeps two views: untestable
    thinned = BatchObservations(batch.sensors, batch.point_index[keep], batch.image_index[keep], batch.measurements[keep],
                                batch.measurement_covariances[keep])
    result = geoposition_many(thinned)
    rel = batch_reliability(thinned, result)
    for k in (0, 3, 11):
        observations = ObservationSet(_observations_of(thinned, k))
        single = geoposition(observations, crs=result.crs)
        blocks, point = mig_reliability(observations, single)
        rows = np.flatnonzero(thinned.point_index == k)
        np.testing.assert_allclose(rel.rows.redundancy[rows], blocks.redundancy, rtol=1e-6, atol=1e-9)
        finite = np.isfinite(blocks.mdb)
        np.testing.assert_allclose(rel.rows.mdb[rows][finite], blocks.mdb[finite], rtol=1e-6)
        assert rel.testable[k] == (not point.untestable)
        if np.isfinite(point.max_shift):
            assert rel.max_shift[k] == pytest.approx(point.max_shift, rel=1e-6)
        else:
            assert np.isinf(rel.max_shift[k])
    assert not rel.testable[3] and rel.testable[0]
