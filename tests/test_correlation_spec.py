"""The JSON correlation document (:mod:`gtsam_mig.io.correlation_spec`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig.geometry.correlation import (
    FourParameterCorrelation,
    ImageAcquisition,
    JointParameterCovariance,
    ParameterGroup,
)
from gtsam_mig.io import datasets
from gtsam_mig.io.correlation_spec import read_correlation_spec
from gtsam_mig.plumbing.errors import CovarianceError, FileFormatError, InputError


@pytest.fixture(scope="module")
def observations(testbed):
    return testbed.observations(datasets.balanced_subset(20)[:6])


def _write(tmp_path, document):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"format": "gtsam-mig-correlation", "version": 1} | document))
    return path


def test_same_pass_with_passes_from_the_document(tmp_path, observations):
    ids = [o.image_id for o in observations]
    images = {name: {"pass": "A" if i < 3 else "B"} for i, name in enumerate(ids)}
    joint = read_correlation_spec(_write(tmp_path, {"model": "same_pass", "rho": 0.3, "images": images}), observations)
    expected = JointParameterCovariance.same_pass([o.sensor.parameter_covariance for o in observations],
                                                  ["A"] * 3 + ["B"] * 3, 0.3, ids)
    np.testing.assert_array_equal(joint.dense(), expected.dense())


def test_same_pass_with_passes_from_acquisitions(tmp_path, observations):
    """Sensor and time from the image files (here given), grouped into passes by time."""
    ids = [o.image_id for o in observations]
    t0 = np.datetime64("2017-05-25T13:37:40", "ns")
    acquisitions = [ImageAcquisition(name, "WV01", t0 + np.timedelta64(int(i > 2) * 6000 + i, "s")) for i, name in enumerate(ids)]
    joint = read_correlation_spec(_write(tmp_path, {"model": "same_pass", "rho": 0.5}), observations, acquisitions)
    assert [list(g.images) for g in joint.groups] == [[0, 1, 2], [3, 4, 5]]


def test_temporal_document(tmp_path, observations):
    ids = [o.image_id for o in observations]
    images = {name: {"sensor": "WV01", "time": f"2017-05-25T13:37:{10 * i:02d}Z"} for i, name in enumerate(ids)}
    groups = [{"parameters": [0], "a": 1.0, "alpha": 0.2, "beta": 0.5, "tau": 30.0}]
    joint = read_correlation_spec(_write(tmp_path, {"model": "temporal", "images": images, "parameter_groups": groups}), observations)
    model = FourParameterCorrelation(1.0, 0.2, 0.5, 30.0)
    expected = JointParameterCovariance.temporal([o.sensor.parameter_covariance for o in observations], ["WV01"] * 6,
                                                 [10.0 * i for i in range(6)], [ParameterGroup((0,), model)], ids)
    np.testing.assert_allclose(joint.dense(), expected.dense(), rtol=1e-14)


def test_blocks_document(tmp_path, observations):
    c0, c1 = (o.sensor.parameter_covariance for o in observations[:2])
    w0, v0 = np.linalg.eigh(c0)
    w1, v1 = np.linalg.eigh(c1)
    block = 0.2 * ((v0 * np.sqrt(np.clip(w0, 0, None))) @ v0.T) @ ((v1 * np.sqrt(np.clip(w1, 0, None))) @ v1.T)
    document = {"model": "blocks", "cross_covariances": [{"images": [observations[0].image_id, 1], "matrix": block.tolist()}],
                "shared_fraction": 0.2}
    joint = read_correlation_spec(_write(tmp_path, document), observations)
    np.testing.assert_array_equal(joint.block(0, 1), block)
    assert joint.replicas is not None


@pytest.mark.parametrize(("document", "error", "match"), [
    ({"model": "same_pass"}, FileFormatError, '"rho" must be a number'),
    ({"model": "same_pass", "rho": 0.5, "rhoo": 1}, FileFormatError, "did you mean 'rho'"),
    ({"model": "nope"}, FileFormatError, '"model" must be one of'),
    ({"model": "same_pass", "rho": 1.5, "images": "one pass"}, InputError, r"rho must be in \[0, 1\]"),
    ({"model": "same_pass", "rho": 0.5}, InputError, "no sensor id"),
    ({"model": "temporal", "parameter_groups": [{"parameters": [0], "a": 1, "alpha": 0.5, "beta": 0, "tau": -1}],
      "images": {}}, InputError, "tau"),
    ({"model": "blocks", "cross_covariances": [{"images": [0, 1], "matrix": (3 * np.eye(18)).tolist()}]},
     CovarianceError, "not positive semi-definite"),
])
def test_bad_documents_are_refused_naming_the_file(tmp_path, observations, document, error, match):
    if document.get("images") == "one pass":
        document = document | {"images": {o.image_id: {"pass": "a"} for o in observations}}
    with pytest.raises(error, match=match) as info:
        read_correlation_spec(_write(tmp_path, document), observations)
    assert "spec.json" in str(info.value)


def test_missing_time_is_an_error_not_zero(tmp_path, observations):
    ids = [o.image_id for o in observations]
    images = {name: {"sensor": "WV01", "time": 5.0 * i} for i, name in enumerate(ids) if i != 4}
    images[ids[4]] = {"sensor": "WV01"}
    groups = [{"parameters": [0], "a": 1.0, "alpha": 0.2, "beta": 0.5, "tau": 30.0}]
    with pytest.raises(InputError, match=f"{ids[4]}.*no acquisition time"):
        read_correlation_spec(_write(tmp_path, {"model": "temporal", "images": images, "parameter_groups": groups}), observations)
