"""The MSS control-point filter through GTSAM against a direct numpy solve of eq (9)-(25),
Monte Carlo checks of its covariances, outliers, and the estimate sets of sec II."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.landsat.filter import FOUR_ESTIMATES, ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES, MSSGeometry
from gtsam_mig.landsat.som import SceneFrame
from gtsam_mig.plumbing.errors import (
    CovarianceError,
    DegenerateGeometryError,
    InputError,
    MigError,
    NonFiniteError,
    OutsideImageError,
    ShapeError,
    TooFewImagesError,
)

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
        statistics.append(solution.statistics().statistic)
        new_dx = mu_new @ truth + rng.normal(0, [S1, S2])
        predictions.append(new_dx - mu_new @ solution.alpha)
    errors = np.array(errors)
    in_fit = solution.measurement_covariances() - solution.explained_covariances()
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * np.sqrt(np.diag(solution.covariance) / 1500))
    np.testing.assert_allclose(np.cov(errors, rowvar=False), solution.covariance, rtol=0.12, atol=0.05 * np.abs(solution.covariance).max())
    for samples, expected in (
        (np.array(residuals), in_fit[0]),
        (np.array(predictions), solution.prediction_covariance(new_point)[0]),
    ):
        # 1500 draws: variances to ~4% (1 sd), covariances to sqrt(s11 s22 / 1500)
        np.testing.assert_allclose(np.cov(samples, rowvar=False), expected, rtol=0.12, atol=3 * np.sqrt(np.prod(np.diag(expected)) / 1500))
    # in-fit and left-out covariances differ by 2 mu C mu': the distinction matters
    assert np.all(np.diag(solution.prediction_covariance(layout[:1])[0] - in_fit[0]) > 5.0)
    stats = np.concatenate(statistics)
    assert stats.mean() == pytest.approx(2.0, abs=0.1)
    assert np.mean(stats > 9.21) == pytest.approx(0.01, abs=0.004)


def _blundered(geometry, locations, seed, blunder_at=7, filt=None, blunder=(90.0, -70.0)):
    rng = np.random.default_rng(seed)
    filt = filt or ControlPointFilter(geometry, S1, S2)
    dx = geometry.partials(locations, FOUR_ESTIMATES) @ np.array([40.0, -25.0, 150.0, 20.0])
    dx = dx + rng.normal(0, [S1, S2], size=(len(locations), 2))
    dx[blunder_at] += blunder  # a bad measurement
    return filt, _points(locations, dx)


def test_outlier_rejection(geometry, layout):
    filt, points = _blundered(geometry, layout, 5)
    result = filt.fit_rejecting_outliers(points)
    assert [cp.location.tolist() for cp in result.rejected] == [layout[7].tolist()]
    assert len(result.solution.residuals) == len(layout) - 1
    assert result.report.identifiable and result.report.rejected[0].statistic > 9.21
    assert result.report.global_before.p_value < 1e-3 < result.report.global_after.p_value
    assert result.threshold == pytest.approx(9.21)
    # alpha = 0.01 is the same test as the 99% threshold 9.21
    by_alpha = filt.fit_rejecting_outliers(points, alpha=0.01)
    assert by_alpha.report.rejected_indices == result.report.rejected_indices
    assert by_alpha.threshold == pytest.approx(9.2103, abs=1e-4)


def test_in_fit_statistic_is_the_leave_one_out_prediction_statistic(geometry, layout):
    """Linear model: e_k' (R - J C J')^-1 e_k from the full fit equals the statistic of point k
    withheld from the fit of the others, (Delta X_k - J x_(-k))' (R + J C_(-k) J')^-1 (...) (eq 17)."""
    filt, points = _blundered(geometry, layout, 5)
    full = filt.fit(points)
    inside = full.statistics().statistic
    for k in (0, 7, 11):
        others = filt.fit(points[:k] + points[k + 1:])
        cp = points[k]
        e = cp.displacement - others.correction(cp.location)[0]
        q = others.prediction_covariance(cp.location)[0]
        assert float(e @ np.linalg.solve(q, e)) == pytest.approx(inside[k], rel=1e-8)


@pytest.mark.parametrize("n,names", [(3, FOUR_ESTIMATES), (2, ("P", "R"))])
def test_outliers_are_not_identifiable_at_redundancy_two(geometry, layout, n, names):
    """2N - p = 2: every in-fit statistic equals the global chi-square; nothing is removed and
    the global test still reports the blunder (the issue's N = 3 P,R,Y,RAD and N = 2 P,R)."""
    locations = layout[[0, 4, 9][:n]]
    filt = ControlPointFilter(geometry, S1, S2, names)
    probe = filt.fit(_points(locations, np.zeros((n, 2))))
    q = (probe.measurement_covariances() - probe.explained_covariances())[1]
    checked = np.linalg.eigh(q)[1][:, -1]  # the direction the other points check
    filt, points = _blundered(geometry, locations, 8, blunder_at=1, filt=filt, blunder=150.0 * checked)
    result = filt.fit_rejecting_outliers(points)
    stats = result.report.statistics.statistic
    np.testing.assert_allclose(stats, result.solution.chi_square, rtol=1e-6)
    assert result.rejected == [] and not result.report.identifiable
    assert "global test only" in result.report.stopped
    assert result.report.global_after.p_value < 0.01
    assert np.abs(result.solution.residuals).max() > 10.0  # the blunder is still visible
    with pytest.raises(TooFewImagesError, match="no redundancy"):
        ControlPointFilter(geometry, S1, S2).fit_rejecting_outliers(points[:2])


def test_ties_are_resolved_by_the_lowest_index(geometry, layout):
    """Two blundered points 1 pm apart tie (an identical record is refused as a repeat): the
    first goes, the tie is recorded, then the other."""
    filt, points = _blundered(geometry, layout, 9, blunder_at=3)
    twin = ControlPoint(points[3].location, points[3].displacement + 1e-12, "twin")
    result = filt.fit_rejecting_outliers(points[:9] + [twin] + points[9:])
    assert result.report.rejected_indices[:2] == [3, 9]
    assert result.report.rejected[0].tied_with == (9,)
    refused = filt.fit_rejecting_outliers(points[:9] + [twin] + points[9:], refuse_ties=True)
    assert refused.rejected == [] and "tie" in refused.report.stopped


@pytest.mark.parametrize("bad", [np.nan, -1.0, 0.0, np.inf])
def test_outlier_thresholds_are_validated(geometry, layout, bad):
    filt, points = _blundered(geometry, layout, 5)
    with pytest.raises(InputError):
        filt.fit_rejecting_outliers(points, bad)
    with pytest.raises(InputError):
        filt.fit_rejecting_outliers(points, alpha=bad)
    with pytest.raises(InputError, match="not both"):
        filt.fit_rejecting_outliers(points, 9.21, alpha=0.01)


def test_global_test_and_variance_factor_monte_carlo(geometry, layout):
    """chi-square of the fit ~ chi-square(2N - p); with sigmas half the truth sigma0^2 ~ 4 and the
    scaled covariance is the estimates' actual scatter."""
    rng = np.random.default_rng(11)
    filt = ControlPointFilter(geometry, S1, S2)
    mu, times = filt.design(layout)
    truth = np.array([40.0, -25.0, 150.0, 20.0])
    chi2, factors, errors = [], [], []
    wrong = ControlPointFilter(geometry, S1 / 2, S2 / 2)
    for _ in range(400):
        dx = mu @ truth + rng.normal(0, [S1, S2], size=(len(layout), 2))
        solution = filt.solve(_points(layout, dx), mu, times)
        chi2.append(solution.chi_square)
        low = wrong.solve(_points(layout, dx), mu, times)
        factors.append(low.variance_factor)
        errors.append(low.alpha - truth)
    dof = 2 * len(layout) - 4
    assert solution.dof == dof
    e = solution.residuals / solution.design.sigmas
    assert solution.chi_square == pytest.approx(np.sum(e**2), rel=1e-9)
    assert stats.kstest(chi2, stats.chi2(dof).cdf).pvalue > 0.01
    assert np.mean(factors) == pytest.approx(4.0, rel=0.05)
    assert not low.global_test().passed and solution.global_test(0.001).passed
    scaled = low.scaled()
    np.testing.assert_allclose(scaled.covariance, low.covariance * low.variance_factor)
    empirical = np.cov(np.array(errors), rowvar=False)
    np.testing.assert_allclose(np.diag(empirical), np.diag(low.covariance) * np.mean(factors), rtol=0.2)
    assert np.all(np.diag(empirical) > 3 * np.diag(low.covariance))  # the a-priori covariance is too small
    assert ControlPointFilter(geometry, S1 / 2, S2 / 2, scale_covariance=True).solve(
        _points(layout, dx), mu, times).variance_factor_applied
    lo, hi = solution.global_test(0.1).interval
    assert stats.chi2(dof).cdf(lo * dof) == pytest.approx(0.05) and stats.chi2(dof).cdf(hi * dof) == pytest.approx(0.95)


def test_automatic_selection_inside_the_filter(geometry):
    from gtsam_mig.experiments.levine1981 import LAYOUTS_KM

    narrow = np.array(LAYOUTS_KM["A"]) * 1e3
    wide = np.array(LAYOUTS_KM["E"]) * 1e3
    auto = ControlPointFilter(geometry, 10.0, 10.0, "auto")
    a = auto.fit(_points(narrow, np.zeros((3, 2))))
    e = auto.fit(_points(wide, np.zeros((4, 2))))
    assert a.names == ("P", "R") and e.names == ("P", "R", "Y")
    assert e.selection.rule == "exact" and len(e.selection.reasons) == 3
    assert "Y estimated" in e.selection.reasons[1] and "RAD not estimated" in e.selection.reasons[2]
    rule36 = ControlPointFilter(geometry, 10.0, 10.0, "auto", selection_rule="eq36").fit(_points(wide, np.zeros((4, 2))))
    assert rule36.names == e.names
    # eq (36) overestimates the exact quantile by a few percent
    assert 1.0 < rule36.selection.gamma2_with_y / e.selection.gamma2_with_y < 1.08
    one = auto.fit(_points(wide[:1], np.zeros((1, 2))))
    assert one.names == ("P", "R") and "one control point" in one.selection.reasons[0]
    with pytest.raises(InputError, match="rates"):
        ControlPointFilter(geometry, estimate="auto", rates=True)
    with pytest.raises(InputError, match="selection_rule"):
        ControlPointFilter(geometry, estimate="auto", selection_rule="eq37")


def test_heights_in_the_filter(geometry, layout):
    """CPs at 0-2000 m: displacements from the intersection itself; the filter with heights
    recovers the deviations, the h = 0 filter is off by the relief and fails the global test."""
    rng = np.random.default_rng(12)
    heights = rng.uniform(0.0, 2000.0, len(layout))
    delta = np.zeros(6)
    delta[[0, 1, 2, 5]] = [40.0, -25.0, 150.0, 20.0]
    t, theta = geometry.time_and_angle(layout, heights, delta)
    dx = geometry.image(t, theta) - layout + rng.normal(0, [S1, S2], size=(len(layout), 2))
    filt = ControlPointFilter(geometry, S1, S2)
    with_h = filt.fit([ControlPoint(p, d, height=h) for p, d, h in zip(layout, dx, heights)])
    flat = filt.fit(_points(layout, dx))
    z = (with_h.alpha - delta[[0, 1, 2, 5]]) / with_h.standard_deviations
    assert np.all(np.abs(z) < 4)
    assert with_h.global_test(0.001).passed and not flat.global_test(0.001).passed
    # the heights may come from a DEM-like callable instead
    lonlat = geometry.scene.from_local(layout)
    table = dict(zip(map(tuple, np.round(lonlat, 9)), heights))
    dem = ControlPointFilter(geometry, S1, S2, height_at=lambda lon, lat: [table[(round(a, 9), round(b, 9))] for a, b in zip(lon, lat)])
    np.testing.assert_allclose(dem.fit(_points(layout, dx)).alpha, with_h.alpha, rtol=1e-9)
    with pytest.raises(NonFiniteError, match="height_at"):  # a DEM without coverage must not pass for 0 m
        ControlPointFilter(geometry, S1, S2, height_at=lambda lon, lat: np.full(len(lon), np.nan)).fit(_points(layout, dx))


def test_per_point_sigmas(geometry, layout):
    rng = np.random.default_rng(13)
    dx = rng.normal(0, 30, (len(layout), 2))
    own = np.where(np.arange(len(layout))[:, None] % 2, [S1, S2], [3 * S1, 2 * S2])
    solution = ControlPointFilter(geometry, S1, S2).fit(
        [ControlPoint(p, d, sigmas=s) for p, d, s in zip(layout, dx, own)])
    a = solution.mu.reshape(-1, 4)
    w = own.ravel() ** -2.0
    normal = a.T @ (a * w[:, None])
    np.testing.assert_allclose(solution.alpha, np.linalg.solve(normal, a.T @ (w * dx.ravel())), rtol=1e-8)
    np.testing.assert_allclose(solution.covariance, np.linalg.inv(normal), rtol=1e-8)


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
        filt.fit(_points(np.tile(layout[0], (4, 1)), np.arange(8.0).reshape(4, 2)))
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


def _cps(layout, n=8, **kwargs):
    return [ControlPoint(p, [3.0 * k, -2.0 * k], f"C{k}", **kwargs) for k, p in enumerate(layout[:n])]


def _filter(geometry, **kwargs):
    return ControlPointFilter(geometry, S1, S2, **kwargs)


SIX = ("P", "R", "Y", "AT", "CT", "RAD")
#: Malformed arguments to the public Landsat API (issue 12): each used to escape as a generic
#: Python exception (TypeError, AttributeError, ValueError, LinAlgError, CRSError) or to be
#: accepted; each must now be the package's own error, with a message saying what is wrong.
MALFORMED = {
    "geometry not an MSSGeometry": (lambda g, L: ControlPointFilter("scene"), InputError, "MSSGeometry"),
    "boolean sigma": (lambda g, L: ControlPointFilter(g, True, S2), InputError, "numbers"),
    "estimate None": (lambda g, L: _filter(g, estimate=None), InputError, "estimate"),
    "estimate unhashable": (lambda g, L: _filter(g, estimate=[["P"]]), InputError, "estimate"),
    "rates not a bool": (lambda g, L: _filter(g, rates="yes"), InputError, "rates"),
    "scale_covariance not a bool": (lambda g, L: _filter(g, scale_covariance="no"), InputError, "scale_covariance"),
    "prior not a mapping": (lambda g, L: _filter(g, prior=3.0), InputError, "mapping"),
    "prior misspelled key": (lambda g, L: _filter(g, prior={**TABLE2_DEVIATIONS, "RADD": 1.0}), InputError, "RADD"),
    "prior zero sigma": (lambda g, L: _filter(g, prior={**TABLE2_DEVIATIONS, "P": 0.0}), CovarianceError, "positive"),
    "prior NaN sigma": (lambda g, L: _filter(g, prior={**TABLE2_DEVIATIONS, "Y": np.nan}), NonFiniteError, "NaN"),
    "rate prior negative": (lambda g, L: _filter(g, rates=True, rate_prior={**TABLE2_RATES, "R": -1.0}), CovarianceError, "positive"),
    "points None": (lambda g, L: _filter(g).fit(None), InputError, "sequence of ControlPoint"),
    "points an array": (lambda g, L: _filter(g).fit(L), InputError, "sequence of ControlPoint"),
    "non-ControlPoint item": (lambda g, L: _filter(g).fit(_cps(L)[:3] + [(0.0, 0.0)]), InputError, "control point 3 is a tuple"),
    "non-ControlPoint in outliers": (lambda g, L: _filter(g).fit_rejecting_outliers([1, 2, 3]), InputError, "not a ControlPoint"),
    "non-ControlPoint in solve": (lambda g, L: _filter(g).solve([1], np.zeros((1, 2, 4)), np.zeros(1)), InputError, "not a ControlPoint"),
    "name not a string": (lambda g, L: ControlPoint([0, 0], [0, 0], 7), InputError, "name"),
    "absurd displacement": (lambda g, L: ControlPoint([0, 0], [1e300, 0]), InputError, "exceeds"),
    "repeated record": (lambda g, L: _filter(g).fit(_cps(L) + _cps(L)[:1]), InputError, "repeat one record"),
    "repeated name": (lambda g, L: _filter(g).fit(_cps(L)[:4] + [ControlPoint(L[9], [1, 1], "C0")]), InputError, "same name"),
    "overflowing normal matrix": (lambda g, L: _filter(g).fit(_cps(L, sigmas=[1e-300, 1e-300])), NonFiniteError, "overflows"),
    "solve: mu of the wrong width": (lambda g, L: _filter(g).solve(_cps(L), np.ones((8, 2, 3)), np.zeros(8)), ShapeError, r"\(8, 2, 4\)"),
    "solve: fewer mu than points": (lambda g, L: _filter(g).solve(_cps(L), np.ones((7, 2, 4)), np.zeros(8)), ShapeError, "shape"),
    "solve: times mismatch": (lambda g, L: _filter(g).solve(_cps(L), np.ones((8, 2, 4)), np.zeros(7)), ShapeError, "times"),
    "solve: inf partials": (lambda g, L: _filter(g).solve(_cps(L), np.full((8, 2, 4), np.inf), np.zeros(8)), NonFiniteError, "partials"),
    "solve: 1e200 partials": (lambda g, L: _filter(g).solve(_cps(L), np.full((8, 2, 4), 1e200), np.zeros(8)), NonFiniteError, "overflows"),
    "solve with estimate=auto": (lambda g, L: _filter(g, estimate="auto").solve(_cps(L), np.ones((8, 2, 4)), np.zeros(8)), InputError, "fit"),
    "auto on coincident points": (lambda g, L: _filter(g, estimate="auto").fit(
        [ControlPoint(L[0], [k, 0.0]) for k in range(5)]), DegenerateGeometryError, "singular"),
    "one CP, rates with a deviation prior only": (lambda g, L: _filter(g, rates=True, prior=TABLE2_DEVIATIONS).fit(_cps(L, 1)),
                                                  DegenerateGeometryError, "one control point"),
    "six deviations, ML, coincident": (lambda g, L: _filter(g, estimate=SIX).fit([ControlPoint(L[0], [k, 1.0]) for k in range(4)]),
                                       DegenerateGeometryError, "coincide"),
    "max_rejections not an integer": (lambda g, L: _filter(g).fit_rejecting_outliers(_cps(L), max_rejections=1.5), InputError, "max_rejections"),
    "max_rejections a string": (lambda g, L: _filter(g).fit_rejecting_outliers(_cps(L), max_rejections="2"), InputError, "max_rejections"),
    "boolean threshold": (lambda g, L: _filter(g).fit_rejecting_outliers(_cps(L), threshold=True), InputError, "threshold"),
    "height_at raising": (lambda g, L: _filter(g, height_at=lambda lon, lat: 1 / 0).fit(_cps(L)), InputError, "ZeroDivisionError"),
    "height_at wrong length": (lambda g, L: _filter(g, height_at=lambda lon, lat: [1.0, 2.0]).fit(_cps(L)), InputError, "one height per point"),
    "height_at strings": (lambda g, L: _filter(g, height_at=lambda lon, lat: "high").fit(_cps(L)), InputError, "numbers"),
    "height_at NaN names the points": (lambda g, L: _filter(g, height_at=lambda lon, lat: np.where(lon > lon.min(), 0.0, np.nan)).fit(_cps(L)),
                                       NonFiniteError, r"C\d"),
    "deviation(t) of a string": (lambda g, L: _filter(g, rates=True).fit(_cps(L)).deviation("t"), InputError, "time"),
    "deviation_covariance(NaN)": (lambda g, L: _filter(g, rates=True).fit(_cps(L)).deviation_covariance(np.nan), NonFiniteError, "time"),
    "MSSGeometry scene a string": (lambda g, L: MSSGeometry(scene="44/34"), InputError, "SceneFrame"),
    "MSSGeometry zero swath": (lambda g, L: MSSGeometry(swath=0.0), InputError, "swath"),
    "MSSGeometry NaN length": (lambda g, L: MSSGeometry(length=np.nan), NonFiniteError, "length"),
    "MSSGeometry grid of 0": (lambda g, L: g.grid(0), InputError, "grid"),
    "SceneFrame path 1.5": (lambda g, L: SceneFrame(5, 1.5, 34), InputError, "path must be an integer"),
    "SceneFrame path a string": (lambda g, L: SceneFrame(5, "44", 34), InputError, "path must be an integer"),
    "SceneFrame path None": (lambda g, L: SceneFrame(5, None, 34), InputError, "path"),
    "SceneFrame lsat 5.0": (lambda g, L: SceneFrame(5.0, 44, 34), InputError, "lsat"),
    "SceneFrame path True": (lambda g, L: SceneFrame(5, True, 34), InputError, "path"),
    "SceneFrame row NaN": (lambda g, L: SceneFrame(5, 44, np.nan), InputError, "row"),
    "to_local of NaN": (lambda g, L: g.scene.to_local(np.nan, 37.0), NonFiniteError, "longitudes"),
    "to_local of strings": (lambda g, L: g.scene.to_local("a", "b"), ShapeError, "numeric"),
    "from_local off the Earth": (lambda g, L: g.scene.from_local([[1e9, 1e9]]), OutsideImageError, "off the Earth"),
    "scene_report of None": (lambda g, L: _report(None), InputError, "FilterSolution"),
    "scene_report grid a string": (lambda g, L: _report(_filter(g).fit(_cps(L)), grid="15"), InputError, "grid"),
    "scene_report float samples": (lambda g, L: _report(_filter(g).fit(_cps(L)), samples=1000.5), InputError, "samples"),
    "scene_report probability a string": (lambda g, L: _report(_filter(g).fit(_cps(L)), probability="0.9"), InputError, "probability"),
    "scene_report heights per wrong grid": (lambda g, L: _report(_filter(g).fit(_cps(L)), grid=5, heights=np.zeros(3)), ShapeError, "25"),
    "plot_error_map of None": (lambda g, L: _plot(None, "map.png"), InputError, "SceneReport"),
    "select_estimates mu of 3 columns": (lambda g, L: _select(np.ones((3, 2, 3)), [10.0, 12.0], [1.0] * 4, {}), ShapeError, "4"),
    "select_estimates zero sigma": (lambda g, L: _select(np.ones((3, 2, 4)), [0.0, 12.0], [1.0] * 4, {}), CovarianceError, "positive"),
    "select_estimates negative truth": (lambda g, L: _select(np.ones((3, 2, 4)), [10.0, 12.0], [1.0, -1.0, 1.0, 1.0], {}), CovarianceError, "non-negative"),
    "maximal_errors without corners": (lambda g, L: _maximal(np.eye(4), {}), InputError, "corner_partials"),
}


def _report(*args, **kwargs):
    from gtsam_mig.landsat.report import scene_report

    return scene_report(*args, **kwargs)


def _plot(*args):
    from gtsam_mig.landsat.report import plot_error_map

    return plot_error_map(*args)


def _select(*args):
    from gtsam_mig.landsat.maximal import select_estimates

    return select_estimates(*args)


def _maximal(*args):
    from gtsam_mig.landsat.maximal import maximal_errors

    return maximal_errors(*args)


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_malformed_landsat_inputs_raise_mig_errors(geometry, layout, case):
    call, error, match = MALFORMED[case]
    with pytest.raises(error, match=match) as caught:
        call(geometry, layout)
    assert isinstance(caught.value, MigError)


def test_numpy_integers_and_degenerate_reports_still_work(geometry, layout):
    """What the checks must not refuse: numpy integer scene numbers, coincident-location CPs with
    different displacements beside others, a one-CP MAP fit and its scene report."""
    from gtsam_mig.landsat.report import scene_report

    assert SceneFrame(np.int64(5), np.int32(44), np.int16(34)) == SceneFrame(5, 44, 34)
    points = _cps(layout) + [ControlPoint(layout[0], [1.0, 1.0], "C0-again")]
    assert _filter(geometry).fit(points).dof == 2 * 9 - 4
    single = _filter(geometry, prior=TABLE2_DEVIATIONS).fit(_cps(layout, 1))
    report = scene_report(single, grid=5, samples=200)
    assert np.isfinite(report.worst90["dist"]) and report.worst90["dist"] > report.scene90["dist"]


def test_global_test_dof_counts_the_prior_rows(geometry, layout):
    """With a prior on every estimate and truth drawn from it, data + prior terms are chi-square(2N + l - p) = chi-square(2N):
    Monte Carlo (kills the dof that leaves out the prior rows, 2N - p)."""
    rng = np.random.default_rng(21)
    filt = ControlPointFilter(geometry, S1, S2, FOUR_ESTIMATES, prior=TABLE2_DEVIATIONS)
    mu, times = filt.design(layout)
    prior_sd = np.array([TABLE2_DEVIATIONS[n] for n in FOUR_ESTIMATES])
    chi2 = []
    for _ in range(300):
        dx = mu @ rng.normal(0, prior_sd) + rng.normal(0, [S1, S2], size=(len(layout), 2))
        solution = filt.solve(_points(layout, dx), mu, times)
        chi2.append(solution.chi_square)
    assert stats.kstest(chi2, stats.chi2(2 * len(layout)).cdf).pvalue > 0.01
    assert stats.kstest(chi2, stats.chi2(2 * len(layout) - 4).cdf).pvalue < 1e-6  # the test can tell the two apart
    assert solution.dof == 2 * len(layout)
    assert solution.global_test().reference_variance.dof == 2 * len(layout)


def test_automatic_selection_on_control_points_along_one_line(geometry):
    """5 CPs at x = 0: Y and RAD are barely determined (their maximal errors are ~1000x the others); the selection
    leaves them out instead of ending in a traceback of the quantile's root search."""
    ys = np.linspace(-0.8, 0.8, 5) * geometry.half_size[1]
    points = [ControlPoint([0.0, y], [3.0 * k, -2.0 * k], f"C{k}") for k, y in enumerate(ys)]
    solution = ControlPointFilter(geometry, S1, S2, "auto").fit(points)
    s = solution.selection
    assert solution.names == ("P", "R") and s.gamma1_with_rad > 100 * s.gamma1_without_rad


def test_the_global_test_is_two_sided(geometry, layout):
    """Sigmas stated twice too large give sigma0^2 ~ 0.25 and fail (they passed a one-sided test); with the right sigmas
    each tail rejects alpha / 2 of the runs (Monte Carlo)."""
    rng = np.random.default_rng(8)
    right, loose = ControlPointFilter(geometry, S1, S2), ControlPointFilter(geometry, 2 * S1, 2 * S2)
    mu, times = right.design(layout)
    truth = np.array([40.0, -25.0, 150.0, 20.0])
    high = low = 0
    for _ in range(400):
        dx = mu @ truth + rng.normal(0, [S1, S2], size=(len(layout), 2))
        test = right.solve(_points(layout, dx), mu, times).global_test(0.2)
        high += test.p_value_high < 0.1
        low += test.p_value_low < 0.1
        assert test.passed == (test.interval[0] <= test.reference_variance.value <= test.interval[1])
    assert abs(high / 400 - 0.1) < 0.045 and abs(low / 400 - 0.1) < 0.045
    too_large = loose.solve(_points(layout, dx), mu, times).global_test()
    assert too_large.reference_variance.value < 0.5 and not too_large.passed
    assert too_large.verdict == "REJECTED: residuals too small (sigmas too large)"
    assert too_large.reference_variance.p_value > 0.9  # the upper tail alone passed it
