"""The linear Landsat factors: their whitened rows against eq (1)-(3), (18), and noise_model=."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_mig.factors.landsat import control_point_factor, control_point_rate_factor, deviation_prior
from gtsam_mig.plumbing.errors import CovarianceError, InputError, ShapeError

MU = np.array([[0.1, 0.72, 0.01, -0.12], [-0.71, 0.0, 0.09, 0.0]])
DX = np.array([31.0, -12.0])
SIGMAS = np.array([10.0, 12.0])


def _error(factor, **values):
    vv = gtsam.VectorValues()
    for key, value in values.items():
        vv.insert(int(key[1:]), np.asarray(value, dtype=float))
    return factor.error(vv)


def test_factor_error_is_the_likelihood_term():
    """error = 1/2 |Delta X - mu delta|^2_R: one term of -L(delta), eq (5)."""
    delta = np.array([3.0, -2.0, 40.0, 10.0])
    factor = control_point_factor(MU, DX, SIGMAS, 0)
    e = (DX - MU @ delta) / SIGMAS
    assert _error(factor, k0=delta) == pytest.approx(0.5 * e @ e, rel=1e-12)
    beta = np.array([0.1, 0.2, -0.3, 0.05])
    rate = control_point_rate_factor(MU, 7.5, DX, SIGMAS, 0, 1)
    e = (DX - MU @ (delta + 7.5 * beta)) / SIGMAS
    assert _error(rate, k0=delta, k1=beta) == pytest.approx(0.5 * e @ e, rel=1e-12)
    prior = deviation_prior([350.0, 350.0, 350.0, 37.0], 0)
    assert _error(prior, k0=delta) == pytest.approx(0.5 * np.sum((delta / [350.0, 350.0, 350.0, 37.0]) ** 2))


@pytest.mark.parametrize("model", [
    gtsam.noiseModel.Diagonal.Sigmas(SIGMAS),
    gtsam.noiseModel.Isotropic.Sigma(2, 10.0),
    gtsam.noiseModel.Unit.Create(2),
])
def test_noise_model_replaces_the_sigmas(model):
    delta = np.array([3.0, -2.0, 40.0, 10.0])
    sigmas = np.sqrt(np.diag(model.covariance()))
    by_model = control_point_factor(MU, DX, None, 0, noise_model=model)
    np.testing.assert_allclose(_error(by_model, k0=delta), _error(control_point_factor(MU, DX, sigmas, 0), k0=delta), rtol=1e-12)
    rate = control_point_rate_factor(MU, 3.0, DX, None, 0, 1, noise_model=model)
    np.testing.assert_allclose(
        _error(rate, k0=delta, k1=delta), _error(control_point_rate_factor(MU, 3.0, DX, sigmas, 0, 1), k0=delta, k1=delta), rtol=1e-12)
    prior = deviation_prior(None, 0, noise_model=model)
    assert _error(prior, k0=delta[:2]) == pytest.approx(0.5 * np.sum((delta[:2] / sigmas) ** 2))


def test_robust_and_full_models_are_refused():
    robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), gtsam.noiseModel.Unit.Create(2))
    with pytest.raises(InputError, match="robust kernel cannot ride on a linear JacobianFactor"):
        control_point_factor(MU, DX, None, 0, noise_model=robust)
    with pytest.raises(InputError, match="robust"):
        deviation_prior(None, 0, noise_model=robust)
    full = gtsam.noiseModel.Gaussian.Covariance(np.array([[100.0, 20.0], [20.0, 144.0]]))
    with pytest.raises(InputError, match="Diagonal"):
        control_point_rate_factor(MU, 1.0, DX, None, 0, 1, noise_model=full)
    with pytest.raises(InputError, match="Diagonal"):
        control_point_factor(MU, DX, None, 0, noise_model=gtsam.noiseModel.Constrained.All(2))
    with pytest.raises(ShapeError):
        control_point_factor(MU, DX, None, 0, noise_model=gtsam.noiseModel.Unit.Create(3))
    with pytest.raises(InputError, match="not both"):
        control_point_factor(MU, DX, SIGMAS, 0, noise_model=gtsam.noiseModel.Unit.Create(2))
    with pytest.raises(InputError, match="give sigmas or noise_model"):
        control_point_factor(MU, DX, None, 0)
    with pytest.raises(CovarianceError):
        control_point_factor(MU, DX, [10.0, -1.0], 0)
