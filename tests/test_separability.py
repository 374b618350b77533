"""Separability: robust MIG never rejects the wrong image with confidence, and says when it cannot choose."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.robust import geoposition_robust
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io.observation_file import observation_document


def _whitened_design(observations):
    bundle = ObservationSet(observations)
    result = geoposition(bundle)
    lin = bundle.linearize(result.frame, np.zeros(3))
    lower = np.linalg.cholesky(lin.image_covariance)
    a = np.concatenate([np.linalg.solve(lower[k], lin.ground_partials[k]) for k in range(len(observations))])
    return lower, np.eye(len(a)) - a @ np.linalg.solve(a.T @ a, a.T)


def _shared_direction_blunder(observations, blunder_image, other_image, sigmas):
    """A bias in `blunder_image` whose residual signature lies in `other_image`'s residual space."""
    lower, projector = _whitened_design(observations)
    columns = np.eye(len(projector))
    s_other = np.linalg.qr(projector @ columns[:, 2 * other_image : 2 * other_image + 2])[0]
    s_blunder = projector @ columns[:, 2 * blunder_image : 2 * blunder_image + 2]
    direction = np.linalg.svd((np.eye(len(projector)) - s_other @ s_other.T) @ s_blunder)[2][-1]
    return lower[blunder_image] @ direction * sigmas


def _with_bias(observations, k, bias):
    out = list(observations)
    out[k] = dataclasses.replace(out[k], measurement=out[k].measurement + bias)
    return out


@pytest.mark.parametrize("loss", [None, "cauchy"])
def test_a_blunder_along_the_shared_direction_is_not_pinned_on_a_clean_image(testbed, loss):
    observations = testbed.observations([0, 100, 200])
    blundered = _with_bias(observations, 1, _shared_direction_blunder(observations, 1, 0, 30.0))
    robust = geoposition_robust(blundered, loss=loss)
    assert robust.report.rejected == []
    assert set(robust.report.unresolved) == {0, 1}
    assert not robust.report.clean and robust.to_dict()["robust"]["clean"] is False
    assert "cannot be told apart" in robust.report.stopped
    # without the separability test the same data reject an image with nothing said
    assert len(geoposition_robust(blundered, loss=loss, separation=None).report.rejected) == 1


def test_the_cli_says_unresolved(testbed, tmp_path, capsys):
    observations = testbed.observations([0, 100, 200])
    blundered = _with_bias(observations, 1, _shared_direction_blunder(observations, 1, 0, 30.0))
    path = tmp_path / "three.json"
    path.write_text(json.dumps(observation_document(blundered, blundered[0].sensor.crs)))
    assert main(["locate", str(path), "--robust"]) == 0
    assert "UNRESOLVED" in capsys.readouterr().out
    assert main(["locate", str(path), "--robust", "--json"]) == 0
    robust = json.loads(capsys.readouterr().out)["robust"]
    assert robust["clean"] is False and len(robust["unresolved"]) == 2


def test_confident_rejections_are_right(testbed):
    """60 random 8-sigma blunders in 4-image subsets: no confident wrong rejection (the rate the
    margin allows is ~0.1%), and the margin does refuse some choices."""
    rng = np.random.default_rng(3)
    wrong = unresolved = right = 0
    for _ in range(60):
        images = rng.choice(1000, 4, replace=False).tolist()
        observations = testbed.observations(images)
        lower, _ = _whitened_design(observations)
        k = int(rng.integers(4))
        direction = rng.normal(size=2)
        bias = lower[k] @ (8.0 * direction / np.linalg.norm(direction))
        report = geoposition_robust(_with_bias(observations, k, bias), loss=None).report
        if report.unresolved:
            unresolved += 1
            assert k in report.unresolved or report.rejected
        elif report.rejected:
            wrong += report.rejected[0].index != k
            right += report.rejected[0].index == k
    assert wrong == 0 and right > 40


def test_a_failing_global_test_is_said(testbed):
    """Small blunders on a third of 12 images pass every image test but not the global one."""
    observations = testbed.observations(list(range(0, 1000, 84)))
    lower, _ = _whitened_design(observations)
    rng = np.random.default_rng(20)  # a draw where no image fails alone and none is ambiguous
    blundered = list(observations)
    for k in range(0, 12, 3):
        blundered = _with_bias(blundered, k, lower[k] @ rng.normal(size=2) * 2.5)
    report = geoposition_robust(blundered, loss=None).report
    assert report.rejected == [] and report.unresolved == ()
    assert not report.global_test_passed and not report.clean
    assert "global test still fails" in report.stopped


def test_bundle_never_keeps_a_blunder_while_a_clean_view_of_its_point_goes():
    """20 images x 600 points (visibility 0.15: 2-5 views), 3% of the measurements moved 5-100 px:
    no point keeps a blunder while one of its clean views is rejected (without the separability
    margin one does here: a Cauchy fit hands a 6 px blunder of a twice-seen point to its clean
    view); the points that cannot be told apart are unresolved, out of the fit."""
    from gtsam_mig.estimation.bundle import adjust_rejecting_outliers
    from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, with_blunders

    problem, _ = rpc_bundle_testbed(n_images=20, n_points=600, visibility=0.15, seed=3)
    bad, moved = with_blunders(problem, fraction=0.03, pixels=(5.0, 100.0), seed=3)
    blundered = np.zeros(bad.n_observations, dtype=bool)
    blundered[moved] = True

    def wrong_and_kept(result):
        wrong = np.zeros(bad.n_points, dtype=bool)
        wrong[bad.point_index[~result.inlier & ~blundered]] = True  # a clean view went
        kept = np.zeros(bad.n_points, dtype=bool)
        kept[bad.point_index[result.inlier & blundered]] = True  # a blunder stayed
        return int(np.sum(wrong & kept))

    result = adjust_rejecting_outliers(bad)
    assert wrong_and_kept(result) == 0 and len(result.unresolved_points) > 0
    assert wrong_and_kept(adjust_rejecting_outliers(bad, separation=None)) > 0
