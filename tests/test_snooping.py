"""The shared data-snooping core and the robust losses, against independent facts."""

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.estimation.snooping import FitDiagnostics, block_statistics, check_alpha, snoop
from gtsam_mig.factors.losses import DEFAULT_THRESHOLDS, RobustLoss
from gtsam_mig.plumbing.errors import InputError


def linear_problem(rng, n=12, d=2, p=3):
    """y_i = J_i x + e_i with correlated 2x2 block covariances."""
    jac = rng.normal(size=(n, d, p))
    roots = rng.normal(size=(n, d, d)) * 0.3 + np.eye(d)
    cov = roots @ np.swapaxes(roots, 1, 2)
    x = rng.normal(size=p)
    y = np.einsum("nij,j->ni", jac, x) + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, d)))
    return jac, cov, y


def make_fit(jac, cov, y):
    """A plain weighted least-squares fit of the blocks in a mask (the oracle the estimators mimic)."""
    weight = np.linalg.inv(cov)

    def fit(mask):
        normal = np.einsum("nji,njk,nkl->il", jac[mask], weight[mask], jac[mask])
        rhs = np.einsum("nji,njk,nk->i", jac[mask], weight[mask], y[mask])
        cx = np.linalg.inv(normal)
        x = cx @ rhs
        v = y - np.einsum("nij,j->ni", jac, x)
        chi2 = float(np.einsum("ni,nij,nj->", v[mask], weight[mask], v[mask]))
        explained = jac @ cx @ np.swapaxes(jac, 1, 2)
        return x, FitDiagnostics(v, cov, explained, chi2, int(2 * mask.sum() - len(x)))

    return fit


def test_in_fit_statistic_equals_leave_one_out_prediction():
    rng = np.random.default_rng(1)
    jac, cov, y = linear_problem(rng)
    fit = make_fit(jac, cov, y)
    everything = np.ones(len(y), bool)
    _, diag = fit(everything)
    inside = block_statistics(diag.residuals, diag.measurement_covariances, diag.explained_covariances)
    for k in range(len(y)):
        mask = everything.copy()
        mask[k] = False
        _, left = fit(mask)
        withheld = block_statistics(left.residuals, left.measurement_covariances, left.explained_covariances, mask)
        assert withheld.statistic[k] == pytest.approx(inside.statistic[k], rel=1e-9)
        assert not withheld.in_fit[k]
    # Redundancy numbers add up to the redundancy of the fit.
    assert inside.redundancy.sum() == pytest.approx(diag.dof, rel=1e-9)
    assert np.all(inside.dof == 2)


def test_statistics_are_chi_square_under_the_null():
    rng = np.random.default_rng(2)
    values = []
    for _ in range(400):
        jac, cov, y = linear_problem(rng, n=6)
        _, diag = make_fit(jac, cov, y)(np.ones(6, bool))
        values.append(block_statistics(diag.residuals, diag.measurement_covariances, diag.explained_covariances).statistic)
    assert stats.kstest(np.concatenate(values), stats.chi2(2).cdf).pvalue > 1e-3


def test_snoop_removes_the_blunder_and_reports_order():
    rng = np.random.default_rng(3)
    jac, cov, y = linear_problem(rng, n=15)
    y[4] += [30.0, -20.0]
    y[9] += [0.0, 12.0]
    x, report = snoop(make_fit(jac, cov, y), len(y), alpha=0.001)
    assert report.rejected_indices[:2] == [4, 9]
    assert not report.inlier[4] and not report.inlier[9]
    assert report.global_before.p_value < 1e-6 < report.global_after.p_value
    # Rejected blocks carry withheld statistics against the final fit; they still fail.
    assert not report.statistics.in_fit[4] and report.statistics.p_value[4] < 1e-6


def test_low_redundancy_reports_the_global_test_only():
    rng = np.random.default_rng(4)
    jac, cov, y = linear_problem(rng, n=2, p=2)  # 4 rows, 2 unknowns: redundancy 2
    y[0] += 50.0
    _, report = snoop(make_fit(jac, cov, y), 2)
    assert report.rejected == [] and not report.identifiable
    assert report.global_after.p_value < 1e-6
    _, diag = make_fit(jac, cov, y)(np.ones(2, bool))
    s = block_statistics(diag.residuals, diag.measurement_covariances, diag.explained_covariances).statistic
    assert s == pytest.approx([diag.chi_square, diag.chi_square], rel=1e-9)


def test_ties_are_deterministic_or_refused():
    # Five identical blocks of one unknown mean: a blunder shared by two cannot be told apart.
    jac = np.tile(np.eye(2), (5, 1, 1))
    cov = np.tile(np.eye(2), (5, 1, 1))
    y = np.zeros((5, 2))
    y[1] = y[2] = [40.0, 0.0]
    fit = make_fit(jac, cov, y)
    _, report = snoop(fit, 5)
    assert report.rejected[0].index == 1 and report.rejected[0].tied_with == (2,)
    _, refused = snoop(fit, 5, refuse_ties=True)
    assert refused.rejected == [] and "tie" in refused.stopped


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, float("nan"), "x"])
def test_alpha_outside_unit_interval(alpha):
    with pytest.raises(InputError):
        check_alpha(alpha)


@pytest.mark.parametrize("kind", sorted(DEFAULT_THRESHOLDS))
def test_losses_match_gtsam(kind):
    loss = RobustLoss(kind, 1.7)
    estimator = loss.estimator()
    s = np.linspace(0.0, 12.0, 97)
    assert loss.weights(s) == pytest.approx([estimator.weight(v) for v in s], abs=1e-14)
    assert loss.loss(s) == pytest.approx([estimator.loss(v) for v in s], abs=1e-12)
    # w = rho'(s) / s: check against a numerical derivative of the loss.
    h = 1e-6
    inner = s[(s > 0.1) & (np.abs(s - 1.7) > 1e-3)]
    derivative = (loss.loss(inner + h) - loss.loss(inner - h)) / (2 * h)
    assert derivative / inner == pytest.approx(loss.weights(inner), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("threshold", [0.0, -1.0, float("nan"), float("inf"), "a"])
def test_bad_threshold(threshold):
    with pytest.raises(InputError):
        RobustLoss("huber", threshold)
    with pytest.raises(InputError):
        RobustLoss("l1")


def test_closed_form_2x2_spectrum_equals_lapack():
    """The elementwise 2x2 route of block_statistics against the general Cholesky + eigh route,
    on full-rank, rank-one (one redundancy below the floor) and withheld blocks."""
    from gtsam_mig.estimation.snooping import REDUNDANCY_FLOOR, _statistics_2x2, _whitened_spectrum

    rng = np.random.default_rng(7)
    jac, cov, y = linear_problem(rng, n=300)
    _, diag = make_fit(jac, cov, y)(np.ones(300, dtype=bool))
    direction = rng.normal(size=(300, 2))
    rank_one = np.einsum("ni,nj->nij", direction, direction)
    scale = np.einsum("ni,nij,nj->n", direction, np.linalg.inv(cov), direction)[:, None, None]
    q_cases = [cov - diag.explained_covariances, cov + diag.explained_covariances, rank_one / scale]
    for q in q_cases:
        fast = _statistics_2x2(cov, q, diag.residuals)
        eigenvalues, along, trace = _whitened_spectrum(cov, q, diag.residuals)
        keep = eigenvalues > REDUNDANCY_FLOOR
        statistic = np.sum(np.where(keep, along**2 / np.where(keep, eigenvalues, 1.0), 0.0), axis=1)
        np.testing.assert_allclose(fast[0], eigenvalues, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast[1], statistic, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fast[2], trace, rtol=1e-12)
    assert keep[:, 1].all() and not keep[:, 0].any()  # the rank-one case: the eigenvector route
    assert _statistics_2x2(-cov, q_cases[0], diag.residuals) is None


def test_chi_square_tail_closed_forms_equal_scipy():
    from scipy import stats

    from gtsam_mig.estimation.snooping import chi_square_sf

    statistic = np.concatenate([[0.0, 1e-12, 0.5, 3.0, 13.8, 60.0, 700.0, 1400.0]] * 4)
    dof = np.repeat([0, 1, 2, 5], 8)
    expected = np.where(dof > 0, stats.chi2.sf(statistic, np.maximum(dof, 1)), 1.0)
    np.testing.assert_allclose(chi_square_sf(statistic, dof), expected, rtol=1e-12, atol=0)


def test_compiled_2x2_statistics_equal_the_numpy_ones(monkeypatch):
    pytest.importorskip("numba")
    from gtsam_mig.estimation.snooping import block_statistics

    rng = np.random.default_rng(5)
    n = 400
    root = rng.normal(size=(n, 2, 2))
    c = root @ np.swapaxes(root, 1, 2) + 0.1 * np.eye(2)
    share = rng.uniform(0.0, 0.9, size=n)
    p = share[:, None, None] * c
    lower = np.linalg.cholesky(c[:100])
    angle = rng.uniform(0, np.pi, 100)
    rotation = np.stack([np.stack([np.cos(angle), -np.sin(angle)], 1), np.stack([np.sin(angle), np.cos(angle)], 1)], 1)
    whitened = rotation @ (np.array([0.5, 1e-9])[None, :, None] * np.swapaxes(rotation, 1, 2))
    p[:100] = c[:100] - lower @ whitened @ np.swapaxes(lower, 1, 2)  # one direction untested
    p[100:150] = c[100:150]  # nothing left to test
    v = rng.normal(size=(n, 2))
    in_fit = rng.random(n) < 0.7
    in_fit[:150] = True
    results = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("GTSAM_MIG_NUMBA", flag)
        results[flag] = block_statistics(v, c, p, in_fit)
    plain, fast = results["0"], results["1"]
    np.testing.assert_array_equal(plain.dof, fast.dof)
    assert set(plain.dof[:100]) == {1} and set(plain.dof[100:150]) == {0}
    for name in ("statistic", "p_value", "redundancy"):
        np.testing.assert_allclose(getattr(fast, name), getattr(plain, name), rtol=1e-10, atol=1e-300)
