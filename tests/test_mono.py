"""Single-image geopositioning at a known height, and MIG on the real WorldView-1 models."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io import datasets
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd


@pytest.fixture(scope="module")
def image():
    return read_digitalglobe_isd(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))


def test_known_height_covariance_is_the_horizontal_block_with_height_removed(image):
    """Monte Carlo: perturb the parameters by C_p, intersect at the known height, compare scatter."""
    model = image.model()
    pixel = np.array([17000.0, 12000.0])
    result = locate_at_height(ImageObservation(model, pixel), 83.0)
    rng = np.random.default_rng(0)
    covariance = image.parameter_covariance
    draws = rng.multivariate_normal(np.zeros(18), covariance, size=200)
    from gtsam_mig.geodesy.frames import LocalFrame

    frame = LocalFrame.at(result.point, model.crs)
    # with the truth moved by the parameter errors, the measured pixel maps to a displaced ground point
    points = np.array([frame.from_ecef(model.image_to_ground(pixel, 83.0, p)) for p in draws])
    scatter = np.cov(points[:, :2], rowvar=False)
    np.testing.assert_allclose(scatter, result.covariance_horizontal, rtol=0.25, atol=0.05 * np.trace(scatter))
    assert result.point_geodetic[2] == pytest.approx(83.0, abs=1e-6)


def test_json_with_digitalglobe_isd_models(image, tmp_path, capsys):
    """`locate` on two physical models from an ISD file: the image as delivered, and the same
    image rolled by -20 mrad (a second view ~1 deg apart), both seeing one ground point."""
    model = image.model()
    pixel = np.array([8000.0, 12000.0])
    ground = model.image_to_ground(pixel, 83.0)
    rolled = np.zeros(18)
    rolled[9] = -0.02
    pixel2 = model.with_parameters(rolled).ground_to_image(ground)
    assert 0 < pixel2[0] < 35180
    isd = str(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))
    document = {
        "format": "gtsam-mig-observations",
        "version": 1,
        "crs": "EPSG:4978",
        "images": [
            {"id": "a", "measurement": pixel.tolist(), "sensor": {"type": "digitalglobe_isd", "path": isd}},
            {"id": "b", "measurement": pixel2.tolist(),
             "sensor": {"type": "digitalglobe_isd", "path": isd, "parameters": rolled.tolist()}},
        ],
    }
    path = tmp_path / "obs.json"
    path.write_text(json.dumps(document))
    assert main(["locate", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(result["point"], ground, atol=1e-3)
    assert result["n_images"] == 2 and result["converged"], result["convergence_reason"]
