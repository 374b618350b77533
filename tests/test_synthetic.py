"""The synthetic 1000-image testbed on physical pushbroom models (Settergren & Merickel 2017, sec 2.3)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.experiments.synthetic import N_PER_BASE, SyntheticTestbed, balanced_indices
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io.datasets import PAPER_CE90_N1000, PAPER_LE90_N1000
from gtsam_mig.plumbing.errors import FileFormatError, InputError


@pytest.fixture(scope="module")
def testbed():
    return SyntheticTestbed.generate(2017)


@pytest.fixture(scope="module")
def bundle(testbed):
    return testbed.observation_set()


def test_seeded_and_saved(testbed, tmp_path):
    again = SyntheticTestbed.generate(2017)
    np.testing.assert_array_equal(again.measurements, testbed.measurements)
    assert not np.array_equal(SyntheticTestbed.generate(1).errors, testbed.errors)
    path = tmp_path / "testbed.npz"
    testbed.save(path)
    assert path.stat().st_size < 500_000
    loaded = SyntheticTestbed.load(path)
    np.testing.assert_array_equal(loaded.truth_parameters, testbed.truth_parameters)
    np.testing.assert_array_equal(loaded.measurements, testbed.measurements)
    (tmp_path / "bad.npz").write_bytes(b"nothing")
    with pytest.raises(FileFormatError):
        SyntheticTestbed.load(tmp_path / "bad.npz")


def test_truth_models_intersect_at_truth(testbed):
    """Rays of the truth models through the truth measurements meet exactly at the truth point."""
    indices = np.arange(0, 1000, 37)
    observations = [ImageObservation(testbed.truth_model(int(i)), testbed.measurements[i]) for i in indices]
    result = geoposition(observations)
    truth = LocalFrame(testbed.truth_ecef)
    np.testing.assert_allclose(truth.from_ecef(result.point_ecef), 0.0, atol=1e-4)
    assert result.reference_variance.value < 1e-6


def test_perturbations_are_large_and_inside_the_images(testbed):
    base = testbed.measurements[::N_PER_BASE]
    spread = np.ptp(testbed.measurements.reshape(10, N_PER_BASE, 2), axis=1)
    assert np.all(spread > 300)  # hundreds of pixels between the truth models of one base image
    assert np.all(np.abs(base - [17590, 13440]) < 10)  # the truth point sits at each base image's centre


def test_single_image_ce90_is_six_to_eight_metres(testbed):
    """The paper: the error model gives a CE90 of about 6-8 m for the original 10 images."""
    truth = LocalFrame(testbed.truth_ecef)
    lat, lon, h = truth.origin_lonlath[[1, 0, 2]]
    values = []
    for b in range(10):
        i = b * N_PER_BASE
        result = locate_at_height(ImageObservation(testbed.perturbed_model(i), testbed.measurements[i]), h)
        values.append(result.ce90)
    assert 6.0 <= min(values) and max(values) <= 8.0, values


def test_mig_over_all_1000(testbed, bundle):
    result = geoposition(bundle)
    assert result.converged and result.initial_method == "hourglass"
    assert result.ce90 == pytest.approx(PAPER_CE90_N1000, rel=0.25)
    assert result.le90 == pytest.approx(PAPER_LE90_N1000, rel=0.25)
    error = LocalFrame(testbed.truth_ecef).from_ecef(result.point_ecef)
    assert np.all(np.abs(error) < 3 * result.sigmas_enu)
    assert result.reference_variance.value == pytest.approx(1.0, abs=0.1)


def test_reference_variance_near_one_over_subsets(testbed, bundle):
    rng = np.random.default_rng(3)
    values = [geoposition(bundle.subset(np.sort(rng.choice(1000, 40, replace=False)))).reference_variance.value for _ in range(12)]
    assert np.mean(values) == pytest.approx(1.0, abs=0.15)


def test_balanced_indices():
    assert list(balanced_indices(10)) == list(range(0, 1000, 100))
    with pytest.raises(InputError):
        balanced_indices(15)


def test_cli_synthetic_and_locate(tmp_path, capsys):
    path = tmp_path / "syn.npz"
    assert main(["synthetic", "--save", str(path)]) == 0
    out = capsys.readouterr().out
    assert "synthetic WorldView-1 testbed" in out and len([l for l in out.splitlines() if l.strip().startswith(("10 ", "100 ", "1000 "))]) == 3
    assert main(["locate", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n_images"] == 1000 and result["converged"]
