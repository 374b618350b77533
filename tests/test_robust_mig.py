"""Robust MIG and data snooping: statistics, rates, power, blunders, GTSAM robust factors, GNC."""

from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest
from factor_checks import assert_factor_jacobians
from scipy import stats

from gtsam_mig.estimation.mig import build_graph, geoposition
from gtsam_mig.estimation.robust import fit_diagnostics, geoposition_robust, robust_solve
from gtsam_mig.estimation.snooping import block_statistics
from gtsam_mig.experiments import blunders
from gtsam_mig.factors import explicit_projection_factor, linearized_projection_factor, projection_factor
from gtsam_mig.factors.losses import DEFAULT_THRESHOLDS, RobustLoss
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import InputError, TooFewImagesError


def _blundered(testbed, indices, bad, pixels, seed=0):
    rng = np.random.default_rng(seed)
    clean = testbed.observations(indices)
    return clean, blunders.with_blunders(clean, bad, np.asarray(pixels, dtype=float), rng)


def _statistics(bundle, result):
    d = fit_diagnostics(bundle, result)
    return block_statistics(d.residuals, d.measurement_covariances, d.explained_covariances), d


def test_in_fit_statistic_is_the_leave_one_out_prediction_test(testbed):
    """v' (W^-1 - B C B')^-1 v inside the fit equals v' (W^-1 + B C B')^-1 v against the fit without the image."""
    bundle = ObservationSet(testbed.observations(np.arange(0, 1000, 77)))
    inside, d = _statistics(bundle, geoposition(bundle))
    assert inside.redundancy.sum() == pytest.approx(2 * len(bundle) - 3, rel=1e-9)
    assert d.dof == 2 * len(bundle) - 3 and np.all(inside.dof == 2)
    for k in (0, 5, len(bundle) - 1):
        mask = np.ones(len(bundle), bool)
        mask[k] = False
        d = fit_diagnostics(bundle, geoposition(bundle.subset(np.flatnonzero(mask))))
        left = block_statistics(d.residuals, d.measurement_covariances, d.explained_covariances, mask)
        assert left.statistic[k] == pytest.approx(inside.statistic[k], rel=1e-6)
        assert left.redundancy[k] > 2 > inside.redundancy[k]


def test_false_rejection_rate_on_clean_testbed_subsets(testbed):
    """Clean 6-image subsets (redundancy 9, r_i ~ 1.5): the rejected fraction is alpha.

    Band: 3 binomial sd of the 900 tests (fewer than the testbed's 1000 images every subset
    draws from), [0.028, 0.072]. Leaving out the explained covariance B C^g B' (Q_v = W^-1) would
    reject 0.025 here; the leave-one-out test above pins Q_v itself. The level is that of the
    tests, so the separability margin (which keeps a clean image that fails but does not stand
    out) is off here.
    """
    study = blunders.false_rejection_study(testbed, 6, 150, alpha=0.05, separation=None)
    assert abs(study.z) < 3.0, study


def test_power_matches_noncentral_chi_square(testbed):
    """Simulated Gaussian measurements on four testbed models; no blunder, and 3 sigma on one image.

    The band is 3 binomial sd of 300 trials (the benchmark runs 4000 per k: within 3 points).
    lambda = b' W Q_v W b is 0.67 k^2 here (power 0.58); the naive lambda = k^2 predicts 0.77.
    """
    clean, blundered = blunders.power_study(testbed, (0.0, 3.0), 300, 0.05, images=[0, 100, 400, 700])
    assert clean.predicted == pytest.approx(0.05)
    assert abs(clean.detected - 0.05) < 3 * clean.binomial_sd
    assert blundered.noncentrality < 0.8 * 9.0
    assert abs(blundered.detected - blundered.predicted) < 3 * blundered.binomial_sd
    naive = stats.ncx2.sf(stats.chi2.isf(0.05, 2), 2, 9.0)
    assert abs(naive - blundered.predicted) > 5 * blundered.binomial_sd


def test_ten_percent_blunders_point_and_coverage(testbed):
    """2 of 20 images blundered by 10-100 px, 80 subsets (the benchmark: 1000).

    Coverage band +-3 binomial sd (0.10); the plain fit of the blundered data covers ~0.2-0.35,
    a covariance twice too large (the robust fit's Marginals can be) ~0.99.
    """
    study = blunders.blunder_study(testbed, 20, 80, seed=3)
    assert abs(study.coverage_ce90["final"].mean() - 0.9) < 0.10
    assert abs(study.coverage_le90["final"].mean() - 0.9) < 0.10
    assert study.coverage_ce90["plain"].mean() < 0.6
    final, oracle, plain = (study.worst_axis(k) for k in ("final", "oracle", "plain"))
    assert np.median(study.mahalanobis("final")) < 1.0 < np.median(study.mahalanobis("plain"))
    assert np.mean(final <= 1.0) >= np.mean(oracle <= 1.0) - 0.06
    assert np.mean(plain <= 1.0) < 0.2
    assert study.precision >= 0.95 and study.recall >= 0.85
    # What snooping misses is small: a 7-sigma blunder goes undetected with probability ~1e-3.
    assert study.blunder_sigmas[~study.blunder_rejected].max() < 7.0


def test_blunders_rejected_in_order_with_global_tests(testbed):
    clean, bad = _blundered(testbed, np.arange(5, 1000, 50), [3, 11], [35.0, 98.0], seed=1)
    robust = geoposition_robust(bad)
    assert set(robust.rejected_image_ids) == {bad[3].image_id, bad[11].image_id}
    statistics = [r.statistic for r in robust.report.rejected]
    assert statistics == sorted(statistics, reverse=True)
    assert robust.report.global_before.p_value < 1e-10 < 1e-3 < robust.report.global_after.p_value
    assert robust.report.global_before.dof == 37 and robust.result.reference_variance.dof == 33
    inliers = [o for i, o in enumerate(bad) if i not in (3, 11)]
    np.testing.assert_allclose(robust.result.point, geoposition(inliers).point, atol=1e-6)
    np.testing.assert_allclose(robust.result.covariance, geoposition(inliers).covariance, rtol=1e-8)
    rows = robust.images
    assert [r.inlier for r in rows].count(False) == 2 and all(r.dof == 2 for r in rows)
    assert max(rows[3].robust_weight, rows[11].robust_weight) < 0.2 < min(r.robust_weight for r in rows if r.inlier)
    document = json.loads(json.dumps(robust.to_dict()))
    assert [r["image_id"] for r in document["robust"]["rejected"]] == robust.rejected_image_ids
    assert len(document["robust"]["images"]) == 20
    # Plain snooping (no loss) finds the same two here; a cap of one keeps the worst.
    assert set(geoposition_robust(bad, loss=None).rejected_image_ids) == set(robust.rejected_image_ids)
    capped = geoposition_robust(bad, max_rejections=1)
    assert capped.rejected_image_ids == [bad[11].image_id] and capped.report.global_after.p_value < 1e-3


def test_solvers_agree_numpy_irls_and_gtsam_robust_factors(testbed):
    """The numpy IRLS (batched) and GTSAM's noiseModel.Robust on per-image / explicit factors."""
    _, bad = _blundered(testbed, np.arange(7, 1000, 80), [2, 9], [60.0, 80.0], seed=2)
    bad = [ImageObservation(o.sensor, o.measurement, 0.25 * np.eye(2), o.image_id) for o in bad]  # explicit needs C_m
    results = {form: geoposition_robust(bad, factor=form) for form in ("batched", "per_image", "explicit")}
    reference = results["batched"]
    np.testing.assert_allclose(results["per_image"].robust_point, reference.robust_point, atol=1e-6)
    np.testing.assert_allclose(results["per_image"].robust_weights, reference.robust_weights, atol=1e-8)
    # The explicit form's kernel sees only the C_m-whitened residual (the parameter corrections
    # absorb the rest): another robust estimate, but the same rejections and the same final fit.
    for form, result in results.items():
        assert result.rejected_image_ids == reference.rejected_image_ids, form
        np.testing.assert_allclose(result.result.point, reference.result.point, atol=1e-5, err_msg=form)
        np.testing.assert_allclose(result.result.covariance, reference.result.covariance, rtol=1e-6, err_msg=form)


@pytest.mark.parametrize("kind", sorted(DEFAULT_THRESHOLDS))
def test_robust_point_does_not_depend_on_the_pulled_start(testbed, kind):
    """30% blunders pull the Hourglass start by several sigma; every kernel still lands at the
    point it reaches from the clean solution."""
    clean, bad = _blundered(testbed, np.arange(3, 1000, 50), [1, 4, 8, 12, 15, 19], [90, 70, 100, 60, 80, 95], seed=4)
    reference = geoposition(clean)
    point, _, _, start, method = robust_solve(bad, kind)
    assert method == "hourglass"
    inverse = np.linalg.inv(reference.covariance_enu)
    pulled = reference.frame.from_crs(start, reference.crs)
    assert np.sqrt(pulled @ inverse @ pulled) > 3.0
    from_clean = robust_solve(bad, kind, reference.point)[0]
    d = reference.frame.from_crs(point, reference.crs) - reference.frame.from_crs(from_clean, reference.crs)
    assert np.sqrt(d @ inverse @ d) < 1e-4


def test_two_images_report_the_global_test_and_reject_none(testbed):
    _, bad = _blundered(testbed, [0, 500], [0], [80.0])
    robust = geoposition_robust(bad)
    assert robust.report.rejected == [] and not robust.report.identifiable
    assert robust.report.global_after.dof == 1 and robust.report.global_after.p_value < 1e-6
    assert "cannot be identified" in robust.report.stopped
    # Three images: redundancy 3 > 2, the blunder is named; the two left can test no further.
    _, three = _blundered(testbed, [0, 300, 500], [0], [80.0])
    robust = geoposition_robust(three, alpha=0.01)
    assert robust.report.rejected_indices == [0] and robust.report.global_after.dof == 1


# --- GTSAM-facing: robust factors in a user's own graph, GNC on build_graph ---------------------------------------


def _user_graph(observations, frame, key, loss):
    graph = gtsam.NonlinearFactorGraph()
    for o in observations:
        graph.add(projection_factor(o, frame, key, loss=loss))
    return graph


def test_per_image_robust_factors_down_weight_the_blunder_in_a_user_graph(testbed):
    clean, bad = _blundered(testbed, np.arange(0, 1000, 100), [6], [70.0])
    reference = geoposition(clean)
    frame = LocalFrame.at(reference.point, reference.crs)
    key = gtsam.symbol("x", 7)
    values = gtsam.Values()
    values.insertPoint3(key, np.array([3.0, -2.0, 5.0]))
    solutions = {}
    for name, loss in (("plain", None), ("cauchy", "cauchy"), ("huber", RobustLoss("huber", 2.0))):
        graph = _user_graph(bad, frame, key, loss)
        solutions[name] = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize().atPoint3(key)
    inverse = np.linalg.inv(reference.covariance_enu)
    distance = {k: float(np.sqrt(x @ inverse @ x)) for k, x in solutions.items()}
    assert distance["plain"] > 3.0
    assert distance["cauchy"] < 1.0 and distance["huber"] < distance["plain"] / 2
    s = np.linalg.norm(ObservationSet(bad).linearize(frame, solutions["cauchy"]).whitened_residual, axis=1)
    weights = RobustLoss("cauchy").weights(s)
    assert weights[6] < 0.05 and np.delete(weights, 6).min() > 0.2


@pytest.mark.parametrize("kind", sorted(DEFAULT_THRESHOLDS))
def test_robust_linearisation_is_gtsams_robust_whitening(testbed, kind):
    """Robust factor: A = sqrt(w(s)) A_plain, b = sqrt(w(s)) b_plain, error = rho(s), with A_plain
    checked against numerical derivatives."""
    observation = testbed.observations([42])[0]
    frame = LocalFrame.at(datasets.REFERENCE_TRUTH, testbed.crs)
    key = gtsam.symbol("x", 7)
    values = gtsam.Values()
    values.insertPoint3(key, np.array([6.0, -4.5, 12.0]))  # a few sigma of the image off
    loss = RobustLoss(kind, 1.0)
    plain, robust = projection_factor(observation, frame, key), projection_factor(observation, frame, key, loss=loss)
    assert_factor_jacobians(plain, values, delta=1e-2)
    a, b = plain.linearize(values).jacobian()
    ar, br = robust.linearize(values).jacobian()
    s = float(np.linalg.norm(plain.whitenedError(values)))
    assert s > loss.threshold  # in the kernel's non-quadratic part
    root = np.sqrt(loss.estimator().weight(s))
    np.testing.assert_allclose(ar, root * a, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(br, root * b, rtol=1e-9, atol=1e-12)
    assert robust.error(values) == pytest.approx(float(loss.loss(s)), rel=1e-9)
    # The explicit form wraps its C_m model the same way.
    cm = ImageObservation(observation.sensor, observation.measurement, 4.0 * np.eye(2), "cm")
    pkey = gtsam.symbol("p", 7)
    values.insert(pkey, np.full(18, 1e-3))
    e_plain, e_robust = explicit_projection_factor(cm, frame, key, pkey), explicit_projection_factor(cm, frame, key, pkey, loss=loss)
    s = float(np.linalg.norm(e_plain.whitenedError(values)))
    ae, be = e_plain.linearize(values).jacobian()
    aer, ber = e_robust.linearize(values).jacobian()
    np.testing.assert_allclose(aer, np.sqrt(loss.weights(s)) * ae, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ber, np.sqrt(loss.weights(s)) * be, rtol=1e-9, atol=1e-12)


def test_linearized_factor_is_the_per_image_factor_at_its_point(testbed):
    """The clonable PriorFactorPoint3 form: same whitened error and Jacobian as projection_factor at `at`."""
    observation = testbed.observations([42])[0]
    frame = LocalFrame.at(datasets.REFERENCE_TRUTH, testbed.crs)
    key = gtsam.symbol("x", 7)
    at = np.array([1.0, -2.0, 3.0])
    values = gtsam.Values()
    values.insertPoint3(key, at)
    folded = projection_factor(observation, frame, key)
    linear = linearized_projection_factor(observation, frame, key, at)
    np.testing.assert_allclose(linear.whitenedError(values)[:2], folded.whitenedError(values), rtol=1e-9, atol=1e-9)
    assert linear.whitenedError(values)[2] == 0.0
    a, _ = folded.linearize(values).jacobian()
    al, _ = linear.linearize(values).jacobian()
    np.testing.assert_allclose(al[:2], a, rtol=1e-9, atol=1e-12)
    assert linear.error(values) == pytest.approx(folded.error(values), rel=1e-9)
    assert_factor_jacobians(linear, values, delta=1e-2)
    # For a linearized sensor model only the map projection's curvature separates them elsewhere.
    elsewhere = gtsam.Values()
    elsewhere.insertPoint3(key, at + [5.0, 4.0, -7.0])
    assert linear.error(elsewhere) == pytest.approx(folded.error(elsewhere), rel=1e-5)


def test_gnc_on_build_graph_identifies_the_blundered_image(testbed):
    """GTSAM's GNC (truncated least squares) on build_graph's 'linearized' form, the user's key.

    (GNC re-weights by cloning factors; GTSAM's CustomFactor cannot be cloned, hence this form.)
    """
    clean, bad = _blundered(testbed, np.arange(10, 1000, 100), [4], [60.0])
    reference = geoposition(clean)
    frame = LocalFrame.at(reference.point, reference.crs)
    key = gtsam.symbol("x", 7)
    graph, _ = build_graph(ObservationSet(bad), frame, key, "linearized")
    values = gtsam.Values()
    values.insertPoint3(key, np.array([4.0, 3.0, -6.0]))
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    optimizer = gtsam.GncLMOptimizer(graph, values, params)
    optimizer.setInlierCostThresholds(0.5 * stats.chi2.isf(0.001, 2))  # 2 dof per image
    solution = optimizer.optimize().atPoint3(key)
    weights = np.asarray(optimizer.getWeights())
    assert weights[4] < 0.01 and np.delete(weights, 4).min() > 0.99
    inverse = np.linalg.inv(reference.covariance_enu)
    assert np.sqrt(solution @ inverse @ solution) < 1.0


def test_build_graph_loss_option(testbed):
    bundle = ObservationSet(testbed.observations([0, 100, 200]))
    frame = LocalFrame.at(datasets.REFERENCE_TRUTH, testbed.crs)
    graph, values = build_graph(bundle, frame, gtsam.symbol("x", 7), "per_image", loss="tukey")
    assert graph.size() == 3 and all(isinstance(graph.at(i).noiseModel(), gtsam.noiseModel.Robust) for i in range(3))
    with pytest.raises(InputError, match="batched"):
        build_graph(bundle, frame, gtsam.symbol("x", 7), "batched", loss="cauchy")


# --- bad input -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.5, 1.5, float("nan"), "often"])
def test_alpha_outside_unit_interval(testbed, alpha):
    with pytest.raises(InputError, match="alpha"):
        geoposition_robust(testbed.observations([0, 100, 200]), alpha=alpha)


@pytest.mark.parametrize("loss", [RobustLoss, "l1", 3.0])
def test_bad_losses(testbed, loss):
    observations = testbed.observations([0, 100, 200])
    with pytest.raises(InputError):
        geoposition_robust(observations, loss=loss("cauchy", -1.0) if loss is RobustLoss else loss)
    with pytest.raises(InputError, match="threshold"):
        geoposition_robust(observations, loss=RobustLoss("huber", float("nan")))


def test_too_little_redundancy(testbed):
    with pytest.raises(TooFewImagesError):
        geoposition_robust(testbed.observations([0]))
    with pytest.raises(TooFewImagesError):
        robust_solve(testbed.observations([0]))
    with pytest.raises(InputError, match="needs a loss"):
        robust_solve(testbed.observations([0, 100]), None)
