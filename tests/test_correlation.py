"""Known correlations between images: the joint C_p, MIG with it, Theorem 1 with it.

The reference is dense generalised least squares written here from the equations: the testbed's
linearized models are x_i = x0_i + B_i (X - X0_i) + A_i p_i in UTM, so with Sigma = C_m + A C_p A'
(2n x 2n, A = diag(A_i)) the estimate is X = (B' Sigma^-1 B)^-1 B' Sigma^-1 (x - x0 + B X0) and its
covariance (B' Sigma^-1 B)^-1 -- in UTM, the model's own frame, where Gauss-Newton is exact.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from factor_checks import assert_factor_jacobians
from scipy import linalg

from gtsam_mig.estimation.mig import build_graph, geoposition
from gtsam_mig.factors import (
    correlated_projection_factor,
    explicit_projection_factor,
    joint_parameter_prior,
    parameter_key,
)
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.correlation import (
    FourParameterCorrelation,
    ImageAcquisition,
    JointParameterCovariance,
    ParameterGroup,
    pass_labels,
)
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import CovarianceError, InputError, ShapeError
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd


@pytest.fixture(scope="module")
def observations(testbed):
    """20 testbed images, 2 perturbations of each real image, with 0.3 px measurement noise."""
    chosen = datasets.balanced_subset(20)
    return [dataclasses.replace(o, measurement_covariance=0.09 * np.eye(2)) for o in testbed.observations(chosen)]


def _covariances(observations):
    return [o.sensor.parameter_covariance for o in observations]


def _ids(observations):
    return [o.image_id for o in observations]


def _passes(observations):
    return [i // 2 for i in range(len(observations))]  # balanced_subset(20): images 2b, 2b+1 of base b


def _root(c):
    w, v = np.linalg.eigh(c)
    return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def _dense_gls(observations, joint):
    """(X, C) in UTM from the equations of the module docstring."""
    x = np.concatenate([o.measurement for o in observations])
    x0 = np.concatenate([o.sensor.image_point for o in observations])
    B = np.vstack([o.sensor.ground_partials for o in observations])
    X0 = np.array([o.sensor.ground_point for o in observations])
    A = linalg.block_diag(*[o.sensor.sensor_partials for o in observations])
    sigma = linalg.block_diag(*[o.measurement_covariance for o in observations]) + A @ joint.dense() @ A.T
    reduced = x - x0 + np.einsum("nij,nj->ni", B.reshape(-1, 2, 3), X0).ravel()
    information = B.T @ np.linalg.solve(sigma, B)
    covariance = np.linalg.inv(information)
    return covariance @ B.T @ np.linalg.solve(sigma, reduced), covariance, sigma


# ---------------------------------------------------------------------- the CSM model


def test_four_parameter_model_is_csm_formula():
    model = FourParameterCorrelation(a=0.9, alpha=0.3, beta=2.0, tau=50.0)
    dt = np.array([0.0, 10.0, -10.0, 1e6])
    expected = 0.9 * (0.3 + 0.7 * 3.0 / (2.0 + np.exp(np.abs(dt) / 50.0)))
    np.testing.assert_allclose(model(dt), expected, rtol=1e-15)
    assert model(0.0) == pytest.approx(0.9)  # rho(0) = a
    assert model(1e9) == pytest.approx(0.9 * 0.3)  # the far asymptote a alpha, without overflow


@pytest.mark.parametrize("bad", [{"a": 1.1}, {"a": -0.1}, {"alpha": 1.5}, {"alpha": -0.01}, {"beta": -1.0},
                                 {"tau": 0.0}, {"tau": -3.0}, {"a": float("nan")}])
def test_four_parameter_model_refuses_parameters_outside_their_domain(bad):
    params = {"a": 0.5, "alpha": 0.5, "beta": 1.0, "tau": 10.0} | bad
    with pytest.raises(InputError):
        FourParameterCorrelation(**params)


# ---------------------------------------------------------------------- building the joint


def test_same_pass_shares_rho_of_each_parameter(observations):
    joint = JointParameterCovariance.same_pass(_covariances(observations), _passes(observations), 0.4, _ids(observations))
    assert len(joint.groups) == 10
    c0, c1 = observations[0].sensor.parameter_covariance, observations[1].sensor.parameter_covariance
    s0, s1 = linalg.sqrtm(c0).real, linalg.sqrtm(c1).real
    np.testing.assert_allclose(joint.block(0, 1), 0.4 * s0 @ s1.T, atol=1e-12 * np.abs(c0).max())
    np.testing.assert_array_equal(joint.block(0, 2), 0.0)  # other pass
    np.testing.assert_array_equal(joint.block(3, 3), observations[3].sensor.parameter_covariance)
    equal = JointParameterCovariance.same_pass([c0, c0, c0], ["p", "p", None], 0.25)
    np.testing.assert_allclose(equal.block(0, 1), 0.25 * c0, rtol=1e-10, atol=1e-14 * np.abs(c0).max())
    assert np.linalg.eigvalsh(joint.dense())[0] > -1e-12 * np.abs(joint.dense()).max()


def test_from_blocks_in_python_and_by_image_id(observations):
    c = _covariances(observations[:3])
    block = 0.3 * _root(c[0]) @ _root(c[2])
    by_index = JointParameterCovariance.from_blocks(c, {(0, 2): block}, _ids(observations[:3]))
    by_id = JointParameterCovariance.from_blocks(c, {(observations[2].image_id, observations[0].image_id): block.T},
                                                 _ids(observations[:3]))
    np.testing.assert_array_equal(by_index.dense(), by_id.dense())
    np.testing.assert_array_equal(by_index.block(2, 0), block.T)
    assert [list(g.images) for g in by_index.groups] == [[0, 2]]


def test_not_positive_semidefinite_names_the_images(observations):
    c = _covariances(observations[:4])
    sigma = [np.sqrt(np.diag(ci)) for ci in c]
    too_much = 1.5 * np.diag(sigma[1] * sigma[3])  # correlation 1.5
    ids = _ids(observations[:4])
    with pytest.raises(CovarianceError, match=f"{ids[1]}.*{ids[3]}|{ids[3]}.*{ids[1]}"):
        JointParameterCovariance.from_blocks(c, {(1, 3): too_much}, ids)


def test_from_blocks_refuses_bad_blocks(observations):
    c = _covariances(observations[:3])
    with pytest.raises(ShapeError):
        JointParameterCovariance.from_blocks(c, {(0, 1): np.zeros((3, 3))})
    with pytest.raises(InputError, match="unknown image"):
        JointParameterCovariance.from_blocks(c, {("nope", 1): np.zeros((18, 18))}, _ids(observations[:3]))
    with pytest.raises(InputError, match="diagonal"):
        JointParameterCovariance.from_blocks(c, {(1, 1): np.zeros((18, 18))})


def test_temporal_model_builds_csm_cross_covariance(observations):
    c = _covariances(observations[:4])
    model = FourParameterCorrelation(0.8, 0.2, 1.0, 30.0)
    groups = [ParameterGroup((0,), model), ParameterGroup((4,), model)]
    times = [0.0, 12.0, 5.0, 40.0]
    joint = JointParameterCovariance.temporal(c, ["wv1", "wv1", "wv2", "wv1"], times, groups)
    assert [list(g.images) for g in joint.groups] == [[0, 1, 3]]  # wv2 correlates with nothing
    rho = model(28.0)
    expected = np.zeros((18, 18))
    for m in (0, 4):
        expected[m, m] = rho * np.sqrt(c[1][m, m] * c[3][m, m])
    np.testing.assert_allclose(joint.block(1, 3), expected, rtol=1e-13)
    np.testing.assert_array_equal(joint.block(0, 2), 0.0)


def test_temporal_model_needs_every_time(observations):
    c = _covariances(observations[:3])
    groups = [ParameterGroup((0,), FourParameterCorrelation(1.0, 0.5, 0.0, 10.0))]
    with pytest.raises(InputError, match=f"image 1 .*{observations[1].image_id}.*no acquisition time"):
        JointParameterCovariance.temporal(c, ["s", "s", "s"], [0.0, None, 3.0], groups, _ids(observations[:3]))
    # a sensor with one image needs no time
    JointParameterCovariance.temporal(c, ["s", "t", "s"], [0.0, None, 3.0], groups)


def test_temporal_group_of_several_parameters_can_fail_psd(observations):
    """CSM's rho sigma_m sigma_m' across the parameters of one group exceeds what uncorrelated
    parameters within an image allow when images are close in time: refused, not used."""
    c = [np.diag(np.diag(ci)) for ci in _covariances(observations[:2])]
    groups = [ParameterGroup((0, 1, 2), FourParameterCorrelation(1.0, 0.9, 0.0, 100.0))]
    with pytest.raises(CovarianceError, match="not positive semi-definite"):
        JointParameterCovariance.temporal(c, ["s", "s"], [0.0, 1.0], groups)


def test_memory_limit_refuses_with_the_size(observations):
    c = [observations[0].sensor.parameter_covariance] * 1000
    with pytest.raises(InputError, match=r"18000 x 18000 doubles = 2\.41 GiB"):
        JointParameterCovariance.same_pass(c, ["one pass"] * 1000, 0.5)


def test_subset_keeps_the_blocks(observations):
    joint = JointParameterCovariance.same_pass(_covariances(observations), _passes(observations), 0.6)
    chosen = [5, 3, 4, 0, 12, 13]
    rows = np.concatenate([np.arange(18 * i, 18 * i + 18) for i in chosen])
    np.testing.assert_array_equal(joint.subset(chosen).dense(), joint.dense()[np.ix_(rows, rows)])


def test_acquisitions_from_isd_and_passes():
    image = read_digitalglobe_isd(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))
    acquisition = ImageAcquisition.from_digitalglobe(image)
    assert acquisition.sensor_id == "WV01"
    assert str(acquisition.time).startswith("2017-05-25T13:37")
    later = dataclasses.replace(acquisition, image_id="b", time=acquisition.time + np.timedelta64(40, "s"))
    next_orbit = dataclasses.replace(acquisition, image_id="c", time=acquisition.time + np.timedelta64(95, "m"))
    labels = pass_labels([acquisition, later, next_orbit])
    assert labels[0] == labels[1] != labels[2]
    with pytest.raises(InputError, match="no acquisition time"):
        pass_labels([ImageAcquisition("x", "WV01")])


# ---------------------------------------------------------------------- MIG with it


def _joints(observations):
    c, ids = _covariances(observations), _ids(observations)
    times = [float(i) * 7.0 for i in range(len(observations))]
    sensors = ["wv1" if i < 10 else "wv2" for i in range(len(observations))]
    position = FourParameterCorrelation(1.0, 0.3, 0.5, 60.0)
    attitude = FourParameterCorrelation(0.9, 0.1, 0.0, 20.0)
    block = 0.5 * _root(c[0]) @ _root(c[7])
    return {
        "same_pass": JointParameterCovariance.same_pass(c, _passes(observations), 0.7, ids),
        "temporal": JointParameterCovariance.temporal(
            c, sensors, times, [ParameterGroup((m,), position) for m in range(3)] + [ParameterGroup((9,), attitude)], ids
        ),
        "blocks": JointParameterCovariance.from_blocks(c, {(0, 7): block, (3, 7): 0.4 * _root(c[3]) @ _root(c[7])}, ids),
    }


@pytest.mark.parametrize("kind", ["same_pass", "temporal", "blocks"])
@pytest.mark.parametrize("form", ["batched", "explicit"])
def test_mig_equals_dense_generalised_least_squares(observations, kind, form):
    joint = _joints(observations)[kind]
    point, covariance, sigma = _dense_gls(observations, joint)
    result = geoposition(observations, factor=form, correlation=joint, step_tolerance=1e-9)
    # the point to the solver's convergence (1e-6 of a sigma per step, a further step's worth of
    # the ENU -> UTM curvature: ~4e-8 m); covariance and chi-square to 1e-9
    np.testing.assert_allclose(result.point, point, rtol=0, atol=1e-7)
    np.testing.assert_allclose(result.covariance, covariance, rtol=1e-9, atol=1e-9 * np.abs(covariance).max())
    x = np.concatenate([o.measurement for o in observations])
    predicted = np.concatenate([o.sensor.ground_to_image(result.point) for o in observations])
    r = x - predicted
    assert result.reference_variance.chi_square == pytest.approx(r @ np.linalg.solve(sigma, r), rel=1e-9)


def test_correlation_changes_the_answer(observations):
    """The same images with and without the declared correlation: a different point and a larger covariance."""
    joint = _joints(observations)["same_pass"]
    correlated = geoposition(observations, correlation=joint)
    independent = geoposition(observations)
    assert np.linalg.norm(correlated.point - independent.point) > 1e-3
    assert np.trace(correlated.covariance_enu) > 1.5 * np.trace(independent.covariance_enu)
    np.testing.assert_allclose(correlated.correlation.independent_covariance_enu, independent.covariance_enu, rtol=1e-3)


def test_independent_joint_is_todays_mig(observations):
    joint = JointParameterCovariance.independent(_covariances(observations), _ids(observations))
    with_joint = geoposition(observations, correlation=joint)
    plain = geoposition(observations)
    np.testing.assert_allclose(with_joint.point, plain.point, atol=1e-8)
    np.testing.assert_allclose(with_joint.covariance, plain.covariance, rtol=1e-9)


def test_correlated_factor_is_gaussian_noise_model_on_the_raw_error(observations):
    joint = _joints(observations)["temporal"]
    bundle = ObservationSet(observations)
    frame = LocalFrame.at(observations[0].sensor.ground_point, observations[0].sensor.crs)
    factor = correlated_projection_factor(bundle, joint, frame, 1)
    _, _, sigma = _dense_gls(observations, joint)
    values = gtsam.Values()
    at = np.array([3.0, -2.0, 5.0])
    values.insert(1, at)
    raw = bundle.linearize(frame, at).residual.ravel()
    reference = gtsam.noiseModel.Gaussian.Covariance(sigma)
    assert factor.error(values) == pytest.approx(0.5 * reference.squaredMahalanobisDistance(raw), rel=1e-10)
    assert_factor_jacobians(factor, values, 0.1)


def test_wrong_joint_is_refused(observations):
    joint = _joints(observations)["same_pass"]
    with pytest.raises(ShapeError):
        geoposition(observations[:10], correlation=joint)
    with pytest.raises(InputError, match="per image"):
        geoposition(observations, correlation=joint, factor="per_image")
    other = [observations[0].sensor.parameter_covariance * 2.0] + _covariances(observations)[1:]
    with pytest.raises(CovarianceError, match="diagonal block"):
        geoposition(observations, correlation=JointParameterCovariance.same_pass(other, _passes(observations), 0.5))


def test_joint_prior_composes_with_a_users_graph(observations):
    """The explicit graph plus a user's own prior on one image's parameters: dense GLS with that prior."""
    joint = _joints(observations)["same_pass"]
    frame = LocalFrame.at(observations[0].sensor.ground_point, observations[0].sensor.crs)
    graph, values = build_graph(observations, frame, gtsam.symbol("g", 0), "explicit", correlation=joint)
    # the user knows image 4's first three parameters (position) to 0.2 m
    user = np.zeros((3, 18))
    user[:, :3] = np.eye(3)
    graph.add(gtsam.CustomFactor(
        gtsam.noiseModel.Isotropic.Sigma(3, 0.2), [parameter_key(4)],
        lambda this, v, jac: (jac.__setitem__(0, user) if jac is not None else None) or user @ v.atVector(parameter_key(4)),
    ))
    marginal = gtsam.Marginals(graph, values).marginalCovariance(gtsam.symbol("g", 0))
    # dense: condition the joint C_p on the user's measurement H p = 0 with noise 0.04 I
    dense = joint.dense()
    H = np.zeros((3, dense.shape[0]))
    H[:, 4 * 18 : 4 * 18 + 3] = np.eye(3)
    gain = dense @ H.T @ np.linalg.inv(H @ dense @ H.T + 0.04 * np.eye(3))
    conditioned = dense - gain @ H @ dense
    conditioned_joint = JointParameterCovariance.from_blocks(
        [conditioned[18 * i : 18 * i + 18, 18 * i : 18 * i + 18] for i in range(20)],
        {(i, j): conditioned[18 * i : 18 * i + 18, 18 * j : 18 * j + 18] for i in range(20) for j in range(i + 1, 20)
         if np.any(conditioned[18 * i : 18 * i + 18, 18 * j : 18 * j + 18])},
    )
    lin = ObservationSet(observations).linearize(frame, np.zeros(3))
    A = linalg.block_diag(*lin.sensor_partials)
    sigma = linalg.block_diag(*lin.image_covariance * 0 + 0.09 * np.eye(2)) + A @ conditioned_joint.dense() @ A.T
    B = lin.ground_partials.reshape(-1, 3)
    np.testing.assert_allclose(marginal, np.linalg.inv(B.T @ np.linalg.solve(sigma, B)), rtol=1e-8)
    assert joint_parameter_prior(joint, 0, [parameter_key(0), parameter_key(1)]).keys() == [parameter_key(0), parameter_key(1)]
    explicit_projection_factor  # noqa: B018 -- the graph's projection factors are the package's own


# ---------------------------------------------------------------------- Theorem 1 with correlation


def _replicated(testbed, m):
    """Two real images' models, each repeated m times, C_m = 0: C^g = (rho + (1 - rho)/m) C_2 in closed form."""
    a, b = testbed.observations([0, 100])
    obs = [dataclasses.replace(a, image_id=f"a{k}") for k in range(m)] + [dataclasses.replace(b, image_id=f"b{k}") for k in range(m)]
    return obs, ["a"] * m + ["b"] * m


@pytest.mark.parametrize("rho", [0.0, 0.3, 0.8])
def test_floor_and_effective_images_in_closed_form(testbed, rho):
    m = 25
    obs, passes = _replicated(testbed, m)
    joint = JointParameterCovariance.same_pass(_covariances(obs), passes, rho, _ids(obs))
    result = geoposition(obs, correlation=joint)
    two = geoposition(obs[m - 1 : m + 1])  # one image of each: C_2
    c2 = two.covariance_enu
    frame_fix = np.allclose(result.point, two.point, atol=1e-6)
    assert frame_fix
    np.testing.assert_allclose(result.covariance_enu, (rho + (1 - rho) / m) * c2, rtol=1e-6)
    diagnostic = result.correlation
    assert diagnostic.effective_images == pytest.approx(2 * m / (1 + (m - 1) * rho), rel=1e-6)
    np.testing.assert_allclose(diagnostic.floor_enu, rho * c2, rtol=1e-6, atol=1e-12)


def test_independent_images_have_no_floor_and_the_papers_rate(testbed):
    """rho = 0: the floor is zero, n_eff = n and CE90 falls like 1/sqrt(n) (Theorem 1)."""
    ce90 = {}
    for m in (5, 20, 80):
        obs, passes = _replicated(testbed, m)
        result = geoposition(obs, correlation=JointParameterCovariance.same_pass(_covariances(obs), passes, 0.0))
        assert result.correlation.effective_images == pytest.approx(2 * m, rel=1e-9)
        np.testing.assert_allclose(result.correlation.floor_enu, 0.0, atol=1e-15)
        ce90[m] = result.ce90
    assert ce90[20] / ce90[5] == pytest.approx(0.5, rel=1e-6)
    assert ce90[80] / ce90[20] == pytest.approx(0.5, rel=1e-6)


def test_covariance_never_below_the_floor(observations):
    for kind in ("same_pass", "temporal"):
        result = geoposition(observations, correlation=_joints(observations)[kind])
        gap = np.linalg.eigvalsh(result.covariance_enu - result.correlation.floor_enu)
        assert gap[0] >= -1e-12 * np.trace(result.covariance_enu)
    assert geoposition(observations, correlation=_joints(observations)["blocks"]).correlation.floor_enu is None


def test_json_carries_floor_and_effective_images(observations):
    out = geoposition(observations, correlation=_joints(observations)["same_pass"]).to_dict()
    assert out["correlation"]["effective_images"] < 20
    assert out["correlation"]["floor_ce90"] > 0
    assert geoposition(observations).to_dict()["correlation"] is None


# ---------------------------------------------------------------------- robust MIG and data snooping


def _dense_snoop(observations, joint, alpha):
    """Baarda's iterative snooping from the equations: the residual covariance of every image is
    the marginal block of M Sigma M', M = I - B G P_F the linear map from the errors e to the
    residuals v = x - g(X_F) of a fit of the images F (G its GLS gain, P_F the selection of F)."""
    from scipy import stats

    n = len(observations)
    x = np.concatenate([o.measurement for o in observations])
    x0 = np.concatenate([o.sensor.image_point for o in observations])
    B = np.vstack([o.sensor.ground_partials for o in observations])
    X0 = np.array([o.sensor.ground_point for o in observations])
    A = linalg.block_diag(*[o.sensor.sensor_partials for o in observations])
    sigma = linalg.block_diag(*[o.measurement_covariance for o in observations]) + A @ joint.dense() @ A.T
    reduced = x - x0 + np.einsum("nij,nj->ni", B.reshape(-1, 2, 3), X0).ravel()
    mask = np.ones(n, dtype=bool)
    while True:
        rows = np.repeat(mask, 2)
        information = B[rows].T @ np.linalg.solve(sigma[np.ix_(rows, rows)], B[rows])
        gain = np.zeros((3, 2 * n))
        gain[:, rows] = np.linalg.solve(information, B[rows].T @ np.linalg.inv(sigma[np.ix_(rows, rows)]))
        X = gain @ reduced
        v = (reduced - B @ X).reshape(n, 2)
        M = np.eye(2 * n) - B @ gain
        Q = (M @ sigma @ M.T).reshape(n, 2, n, 2)[np.arange(n), :, np.arange(n), :]
        C = sigma.reshape(n, 2, n, 2)[np.arange(n), :, np.arange(n), :]
        T = np.einsum("ni,nij,nj->n", v, np.linalg.inv(Q), v)
        r = np.einsum("nij,nji->n", np.linalg.inv(C), Q)
        failing = mask & (stats.chi2.sf(T, 2) < alpha)
        if not failing.any():
            return X, T, r, mask
        mask[int(np.argmax(np.where(failing, T, -np.inf)))] = False


@pytest.mark.parametrize("loss", [None, "cauchy"])
def test_robust_mig_with_correlation_equals_dense_snooping(observations, loss):
    from gtsam_mig.estimation.robust import geoposition_robust

    blundered = list(observations)
    for i, shift in ((3, [25.0, -10.0]), (12, [-40.0, 60.0])):
        blundered[i] = dataclasses.replace(blundered[i], measurement=blundered[i].measurement + np.array(shift))
    joint = _joints(observations)["same_pass"]
    point, T, r, mask = _dense_snoop(blundered, joint, 0.001)
    assert sorted(np.flatnonzero(~mask)) == [3, 12]
    robust = geoposition_robust(blundered, loss=loss, correlation=joint, step_tolerance=1e-9)
    np.testing.assert_array_equal(robust.inlier, mask)
    np.testing.assert_allclose(robust.result.point, point, atol=1e-7)
    statistics = robust.report.statistics
    # the redundancies do not depend on the point: to 1e-9; the statistics through a point good to 1e-7 m
    np.testing.assert_allclose(statistics.redundancy, r, rtol=1e-9)
    np.testing.assert_allclose(statistics.statistic, T, rtol=1e-6)
    assert robust.result.correlation is not None


def test_withheld_statistic_needs_the_cross_covariance(observations):
    """The same snooping with independence assumed in the withheld test gives other statistics:
    the correlation term is not negligible (so the test above can fail)."""
    from gtsam_mig.estimation.robust import fit_diagnostics

    joint = _joints(observations)["same_pass"]
    mask = np.ones(len(observations), dtype=bool)
    mask[[3, 12]] = False
    bundle = ObservationSet(observations)
    result = geoposition(bundle.subset(np.flatnonzero(mask)), correlation=joint.subset(np.flatnonzero(mask)))
    with_cross = fit_diagnostics(bundle, result, joint, mask).explained_covariances
    without = fit_diagnostics(bundle, result).explained_covariances
    assert np.abs(with_cross[3] - without[3]).max() > 0.1 * np.abs(without[3]).max()
    np.testing.assert_array_equal(with_cross[mask], without[mask])
