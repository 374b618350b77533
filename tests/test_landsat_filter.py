"""The MSS control-point filter through GTSAM against a direct numpy solve of eq (9)-(25),
Monte Carlo checks of its covariances, outliers, and the estimate sets of sec II."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.errors import (
    CovarianceError,
    DegenerateGeometryError,
    InputError,
    NonFiniteError,
    OutsideImageError,
    TooFewImagesError,
)
from gtsam_mig.landsat.filter import FOUR_ESTIMATES, ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES, MSSGeometry

S1, S2 = 10.0, 12.0


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry()


@pytest.fixture(scope="module")
def layout(geometry):
    rng = np.random.default_rng(3)
    return rng.uniform(-0.9, 0.9, (12, 2)) * geometry.half_size


def _points(locations, displacements):
    return [ControlPoint(p, d) for p, d in zip(locations, displacements)]


def _numpy_eq9_14(mu, dx):
    """Eq (13)-(14): m_ij = sum(mu1i mu1j + s1^2/s2^2 mu2i mu2j), y_i likewise; delta = M^-1 Y (11), cov s1^2 M^-1 (12)."""
    ratio = S1**2 / S2**2
    m = np.einsum("ni,nj->ij", mu[:, 0], mu[:, 0]) + ratio * np.einsum("ni,nj->ij", mu[:, 1], mu[:, 1])
    y = np.einsum("ni,n->i", mu[:, 0], dx[:, 0]) + ratio * np.einsum("ni,n->i", mu[:, 1], dx[:, 1])
    return np.linalg.solve(m, y), S1**2 * np.linalg.inv(m)


def test_ml_estimate_matches_eq_9_to_14(geometry, layout):
    rng = np.random.default_rng(0)
    dx = rng.normal(0, 30, (len(layout), 2))
    solution = ControlPointFilter(geometry, S1, S2).fit(_points(layout, dx))
    delta, cov = _numpy_eq9_14(solution.mu, dx)
    np.testing.assert_allclose(solution.alpha, delta, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(solution.covariance, cov, rtol=1e-9)


def test_rate_model_matches_eq_19_to_25(geometry, layout):
    rng = np.random.default_rng(1)
    dx = rng.normal(0, 30, (len(layout), 2))
    solution = ControlPointFilter(geometry, S1, S2, rates=True).fit(_points(layout, dx))
    mu, t = solution.mu, solution.times
    ratio = S1**2 / S2**2

    def moment(power):  # eq (13), (21), (22): sum (...) t^power
        return np.einsum("n,ni,nj->ij", t**power, mu[:, 0], mu[:, 0]) + ratio * np.einsum("n,ni,nj->ij", t**power, mu[:, 1], mu[:, 1])

    m1 = np.block([[moment(0), moment(1)], [moment(1), moment(2)]])
    y = np.einsum("ni,n->i", mu[:, 0], dx[:, 0]) + ratio * np.einsum("ni,n->i", mu[:, 1], dx[:, 1])
    y1 = np.einsum("ni,n->i", mu[:, 0], dx[:, 0] * t) + ratio * np.einsum("ni,n->i", mu[:, 1], dx[:, 1] * t)  # eq (20)
    estimate = np.linalg.solve(m1, np.concatenate([y, y1]))  # eq (19)
    np.testing.assert_allclose(np.concatenate([solution.alpha, solution.beta]), estimate, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(solution.covariance, S1**2 * np.linalg.inv(m1), rtol=1e-8)  # eq (23)


def test_eq24_needs_the_symmetric_cross_term(geometry, layout):
    """cov(alpha + beta t) = C + t (C' + C'^T) + t^2 C'': exact; the printed 2 t C' is not."""
    solution = ControlPointFilter(geometry, S1, S2, rates=True).fit(_points(layout, np.zeros((len(layout), 2))))
    l = len(FOUR_ESTIMATES)
    t = 9.0
    transform = np.hstack([np.eye(l), t * np.eye(l)])
    direct = transform @ solution.covariance @ transform.T
    np.testing.assert_allclose(solution.deviation_covariance(t), direct, rtol=1e-10, atol=1e-12)
    c, c1, c2 = solution.covariance[:l, :l], solution.covariance[:l, l:], solution.covariance[l:, l:]
    assert not np.allclose(c1, c1.T)
    assert not np.allclose(c + 2 * t * c1 + t * t * c2, direct)


def test_map_estimate_with_table2_priors(geometry, layout):
    rng = np.random.default_rng(2)
    dx = rng.normal(0, 30, (len(layout), 2))
    filt = ControlPointFilter(geometry, S1, S2, DEVIATIONS, prior=TABLE2_DEVIATIONS)
    solution = filt.fit(_points(layout, dx))
    a = solution.mu.reshape(-1, 6)
    w = np.tile([S1**-2, S2**-2], len(layout))
    normal = a.T @ (a * w[:, None]) + np.diag([TABLE2_DEVIATIONS[d] ** -2 for d in DEVIATIONS])
    np.testing.assert_allclose(solution.alpha, np.linalg.solve(normal, a.T @ (w * dx.ravel())), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(solution.covariance, np.linalg.inv(normal), rtol=1e-8)
    # the prior makes the full six-deviation set estimable: no sd exceeds its initial uncertainty
    assert np.all(solution.standard_deviations <= np.array([TABLE2_DEVIATIONS[d] for d in DEVIATIONS]))
    rates = ControlPointFilter(geometry, S1, S2, FOUR_ESTIMATES, rates=True, prior=TABLE2_DEVIATIONS, rate_prior=TABLE2_RATES)
    assert rates.fit(_points(layout, dx)).covariance.shape == (8, 8)


def test_monte_carlo_estimate_and_residual_covariances(geometry, layout):
    """The ML estimate is unbiased with covariance eq (12); in-fit residuals have R - mu C mu',
    a left-out point eq (17)'s R + mu C mu'; the in-fit statistic is chi-square(2)."""
    rng = np.random.default_rng(4)
    filt = ControlPointFilter(geometry, S1, S2)
    mu, times = filt.design(layout)
    new_point = np.array([[30e3, 20e3]])
    mu_new = geometry.partials(new_point, FOUR_ESTIMATES)[0]
    truth = np.array([40.0, -25.0, 150.0, 20.0])
    errors, residuals, predictions, statistics = [], [], [], []
    for _ in range(1500):
        dx = mu @ truth + rng.normal(0, [S1, S2], size=(len(layout), 2))
        solution = filt.solve(_points(layout, dx), mu, times)
        errors.append(solution.alpha - truth)
        residuals.append(solution.residuals[0])
        statistics.append(solution.outlier_statistics())
        new_dx = mu_new @ truth + rng.normal(0, [S1, S2])
        predictions.append(new_dx - mu_new @ solution.alpha)
    errors = np.array(errors)
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * np.sqrt(np.diag(solution.covariance) / 1500))
    np.testing.assert_allclose(np.cov(errors, rowvar=False), solution.covariance, rtol=0.12, atol=0.05 * np.abs(solution.covariance).max())
    for samples, expected in (
        (np.array(residuals), solution.residual_covariance_in_fit()[0]),
        (np.array(predictions), solution.prediction_covariance(new_point)[0]),
    ):
        # 1500 draws: variances to ~4% (1 sd), covariances to sqrt(s11 s22 / 1500)
        np.testing.assert_allclose(np.cov(samples, rowvar=False), expected, rtol=0.12, atol=3 * np.sqrt(np.prod(np.diag(expected)) / 1500))
    # in-fit and left-out covariances differ by 2 mu C mu': the distinction matters
    assert np.all(np.diag(solution.prediction_covariance(layout[:1])[0] - solution.residual_covariance_in_fit()[0]) > 5.0)
    stats = np.concatenate(statistics)
    assert stats.mean() == pytest.approx(2.0, abs=0.1)
    assert np.mean(stats > 9.21) == pytest.approx(0.01, abs=0.004)


@pytest.mark.parametrize("leave_one_out", [False, True])
def test_outlier_rejection(geometry, layout, leave_one_out):
    rng = np.random.default_rng(5)
    filt = ControlPointFilter(geometry, S1, S2)
    dx = filt.design(layout)[0] @ np.array([40.0, -25.0, 150.0, 20.0]) + rng.normal(0, [S1, S2], size=(len(layout), 2))
    dx[7] += [90.0, -70.0]  # a bad measurement
    points = _points(layout, dx)
    solution, rejected = filt.fit_rejecting_outliers(points, leave_one_out=leave_one_out)
    assert [cp.location.tolist() for cp in rejected] == [layout[7].tolist()]
    assert len(solution.residuals) == len(layout) - 1


def test_six_deviations_are_nearly_inseparable(geometry):
    """Sec II / Table 1: R ~ CT and P ~ AT make M nearly singular; the estimates are useless."""
    rng = np.random.default_rng(6)
    locations = rng.uniform(-0.95, 0.95, (50, 2)) * geometry.half_size
    solution = ControlPointFilter(geometry, S1, S2, DEVIATIONS).fit(_points(locations, np.zeros((50, 2))))
    sd = dict(zip(DEVIATIONS, solution.standard_deviations))
    corr = solution.covariance / np.outer(solution.standard_deviations, solution.standard_deviations)
    i = {d: k for k, d in enumerate(DEVIATIONS)}
    assert abs(corr[i["P"], i["AT"]]) > 0.999 and abs(corr[i["R"], i["CT"]]) > 0.999
    assert sd["P"] > TABLE2_DEVIATIONS["P"] and sd["AT"] > TABLE2_DEVIATIONS["AT"]
    assert sd["CT"] > TABLE2_DEVIATIONS["CT"]
    assert solution.condition > 1e6
    four = ControlPointFilter(geometry, S1, S2).fit(_points(locations, np.zeros((50, 2))))
    assert four.condition < 100


def test_four_estimates_absorb_cross_and_along_track_offsets(geometry, layout):
    """A pure CT/AT offset is removed by fictitious R and P: what remains is a few percent."""
    delta = np.zeros(6)
    delta[DEVIATIONS.index("CT")] = 110.0
    delta[DEVIATIONS.index("AT")] = 550.0
    mu6 = geometry.partials(layout)
    solution = ControlPointFilter(geometry, S1, S2).fit(_points(layout, mu6 @ delta))
    grid = geometry.grid(11)
    displacement = geometry.partials(grid) @ delta
    residual = displacement - solution.correction(grid)
    assert np.linalg.norm(displacement, axis=1).min() > 500
    assert np.linalg.norm(residual, axis=1).max() < 0.02 * np.linalg.norm(displacement, axis=1).min()


def test_bad_inputs(geometry, layout):
    filt = ControlPointFilter(geometry, S1, S2)
    with pytest.raises(TooFewImagesError, match="at least one"):
        filt.fit([])
    with pytest.raises(TooFewImagesError, match="needs at least 2"):
        filt.fit(_points(layout[:1], np.zeros((1, 2))))
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        filt.fit(_points(np.tile(layout[0], (4, 1)), np.zeros((4, 2))))
    along = np.column_stack([np.full(5, 30e3), np.linspace(-70e3, 70e3, 5)])
    with pytest.raises(DegenerateGeometryError, match="along-track line"):
        filt.fit(_points(along, np.zeros((5, 2))))
    with pytest.raises(OutsideImageError):
        filt.fit(_points([[200e3, 0.0], [0.0, 0.0]], np.zeros((2, 2))))
    with pytest.raises(CovarianceError):
        ControlPointFilter(geometry, -1.0, S2)
    with pytest.raises(NonFiniteError):
        ControlPointFilter(geometry, S1, np.nan)
    with pytest.raises(InputError, match="estimate"):
        ControlPointFilter(geometry, S1, S2, ("P", "Q"))
    with pytest.raises(CovarianceError):
        ControlPointFilter(geometry, S1, S2, prior={"P": 1, "R": 1, "Y": -1, "RAD": 1})
    with pytest.raises(InputError, match="rates=True"):
        ControlPointFilter(geometry, S1, S2, rate_prior=TABLE2_RATES)
