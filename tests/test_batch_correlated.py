"""Batch geopositioning with correlated images equals MIG's correlated route, point by point."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.plumbing.errors import ShapeError


def _observations_of(batch, k):
    rows = np.flatnonzero(batch.point_index == k)
    return [ImageObservation(batch.sensors[batch.image_index[r]], batch.measurements[r], batch.measurement_covariances[r],
                             str(batch.image_index[r])) for r in rows], batch.image_index[rows]


def test_batch_with_a_joint_covariance_equals_correlated_mig():
    batch, _ = rpc_block(12, n_images=5, seed=9)
    keep = ~((batch.point_index == 4) & (batch.image_index == 3))  # one point with 4 views: two view counts
    batch = BatchObservations(batch.sensors, batch.point_index[keep], batch.image_index[keep], batch.measurements[keep],
                              batch.measurement_covariances[keep])
    joint = JointParameterCovariance.same_pass([s.parameter_covariance for s in batch.sensors], [0, 0, 0, 1, 1], 0.6)
    independent = geoposition_many(batch)
    result = geoposition_many(batch, correlation=joint)
    for k in (0, 4, 7):
        observations, images = _observations_of(batch, k)
        single = geoposition(observations, crs=result.crs, correlation=joint.subset(images))
        frame = LocalFrame.at(single.point, single.crs)
        # the point to the solvers' stopping tolerance (both stop at 1e-6 m steps), the rest to 1e-9
        assert np.linalg.norm(frame.from_crs(result.points["point"][k], result.crs)) < 1e-6
        scale = np.max(np.abs(single.covariance_enu))
        assert np.max(np.abs(result.points["covariance_enu"][k] - single.covariance_enu)) < 1e-9 * scale
        assert result.points["chi_square"][k] == pytest.approx(single.reference_variance.chi_square, abs=1e-9)
        assert result.points["ce90"][k] == pytest.approx(single.ce90, rel=1e-9)
    # the shared errors do not average out: every covariance grows
    assert np.all(result.points["ce90"] > independent.points["ce90"])
    with pytest.raises(ShapeError, match="images"):
        geoposition_many(batch, correlation=joint.subset([0, 1, 2]))
