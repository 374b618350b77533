"""Every bad input gets its own clear exception, never a silent NaN."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geodesy.frames import ECEF, LocalFrame, utm_crs
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.plumbing.errors import (
    CovarianceError,
    DegenerateGeometryError,
    InputError,
    MigError,
    NonFiniteError,
    ShapeError,
    TooFewImagesError,
)
from gtsam_mig.sensors.linearized import LinearizedSensorModel

UTM = utm_crs(11)
X0 = np.array([455000.0, 3984000.0, 1700.0])


def _model(b=((1.0, 0.0, 0.3), (0.0, 1.0, -0.2)), a=None, cp=None):
    a = np.eye(2) if a is None else a
    cp = np.eye(np.asarray(a).shape[1]) if cp is None else cp
    return LinearizedSensorModel([100.0, 200.0], X0, b, a, cp, UTM)


def _observation(model=None, x=(100.0, 200.0), cm=None):
    return ImageObservation(model or _model(), x, np.zeros((2, 2)) if cm is None else cm)


def test_errors_share_one_hierarchy():
    for error in (CovarianceError, DegenerateGeometryError, NonFiniteError, ShapeError, TooFewImagesError):
        assert issubclass(error, MigError)
    assert issubclass(ShapeError, ValueError)


def test_nan_and_inf_measurements():
    with pytest.raises(NonFiniteError, match="measurement"):
        _observation(x=(np.nan, 1.0))
    with pytest.raises(NonFiniteError):
        _observation(x=(np.inf, 1.0))


def test_wrong_shapes():
    with pytest.raises(ShapeError, match=r"measurement must have shape \(2\)"):
        _observation(x=(1.0, 2.0, 3.0))
    with pytest.raises(ShapeError, match="ground_partials"):
        _model(b=np.ones((3, 3)))
    with pytest.raises(ShapeError, match="parameter_covariance"):
        _model(a=np.ones((2, 4)), cp=np.eye(3))
    with pytest.raises(ShapeError, match="numeric"):
        _observation(x=("a", "b"))
    with pytest.raises(ShapeError, match="sensor parameters"):
        _model().project(X0[None, :], np.zeros(5))
    with pytest.raises(ShapeError, match="SensorModel"):
        ImageObservation("not a sensor", np.zeros(2))  # type: ignore[arg-type]


def test_non_positive_definite_covariances():
    with pytest.raises(CovarianceError, match="measurement_covariance"):
        _observation(cm=np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(CovarianceError, match="symmetric"):
        _observation(cm=np.array([[1.0, 0.2], [0.1, 1.0]]))
    with pytest.raises(CovarianceError, match="parameter_covariance"):
        _model(cp=np.diag([1.0, -1.0]))
    with pytest.raises(CovarianceError, match="parameter_covariance"):
        _model(cp=np.array([[1.0, 1.0], [1.0, 1.0]]))


def test_singular_combined_image_covariance():
    """A = 0 and C_m = 0: the image carries no weight, W does not exist."""
    flat = _observation(_model(a=np.zeros((2, 2))))
    frame = LocalFrame.at(X0, UTM)
    with pytest.raises(CovarianceError, match="image 0"):
        ObservationSet([flat]).linearize(frame, np.zeros(3))


def test_fewer_than_two_images():
    with pytest.raises(TooFewImagesError, match="at least 2"):
        geoposition([_observation()])
    with pytest.raises(ShapeError, match="at least one"):
        geoposition([])


def test_parallel_rays():
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        geoposition([_observation(), _observation(x=(100.5, 200.0))], X0)


def test_near_parallel_rays():
    tilted = _model(b=((1.0, 0.0, 0.3 + 1e-7), (0.0, 1.0, -0.2)))
    with pytest.raises(DegenerateGeometryError, match="condition number"):
        geoposition([_observation(), _observation(tilted)], X0)
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        RayBundle.from_observations([_observation(), _observation(tilted)]).closest_point()


def test_horizontal_ray():
    horizontal = _model(b=((1.0, 0.0, 0.3), (2.0, 0.0, -0.2)))
    with pytest.raises(DegenerateGeometryError, match="horizontal"):
        horizontal.image_to_ground([100.0, 200.0], 1700.0)


def test_bad_initial_point_and_options():
    good = [_observation(), _observation(_model(b=((1.0, 0.0, -0.4), (0.0, 1.0, 0.5))))]
    with pytest.raises(NonFiniteError, match="initial"):
        geoposition(good, [np.nan, 0.0, 0.0])
    with pytest.raises(ShapeError, match="initial"):
        geoposition(good, [1.0, 2.0])
    with pytest.raises(InputError, match="factor form"):
        geoposition(good, X0, factor="magic")  # type: ignore[arg-type]
    result = geoposition(good, X0)
    assert np.all(np.isfinite(result.covariance))


def test_linearized_model_needs_a_height_axis():
    with pytest.raises(InputError, match="ellipsoidal height"):
        LinearizedSensorModel([0, 0], [0, 0, 0], np.ones((2, 3)), np.eye(2), np.eye(2), ECEF)


def test_replace_keeps_validation():
    with pytest.raises(NonFiniteError):
        dataclasses.replace(_observation(), measurement=np.array([np.nan, 0.0]))
