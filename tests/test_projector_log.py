"""The projector-log reader on the real reference files, and its errors on malformed ones."""

from __future__ import annotations

import lzma
import re

import numpy as np
import pytest

from gtsam_mig.io import datasets
from gtsam_mig.io.projector_log import REFERENCE_PARAMETER_SIGMAS, read_projector_log
from gtsam_mig.plumbing.errors import FileFormatError, InputError


def test_ten_image_log(log10):
    assert len(log10) == 10
    assert log10.n_evaluations == 3
    assert log10.images[0].name == "07DEC19182720_ERROR00"
    assert log10.images[9].base_name == "08MAR06183125"
    np.testing.assert_allclose(log10.start_point, [455001.7088126740, 3984001.5163266771, 1698.3374055267])
    np.testing.assert_allclose(log10.corrections[0], [-2.1225350344, -0.4156706971, 3.7236879932])
    assert log10.solution is not None
    assert log10.solution.reference_variance == pytest.approx(1.1380126766)
    np.testing.assert_allclose(log10.solution.covariance, log10.solution.covariance.T)


def test_thousand_image_log(testbed):
    assert len(testbed) == 1000
    assert testbed.solution is None
    assert testbed.images[200].name == "08AUG03184951_ERROR00"
    assert {im.base_name for im in testbed.images[300:400]} == {"08AUG03185106"}
    # the ten ERROR00 images of the 1000-image log are the 10-image log
    ten = datasets.reference_log10()
    for k, im in enumerate(ten.images):
        np.testing.assert_array_equal(testbed.images[100 * k].measurement, im.measurement)


def test_component_order_correction(log10):
    """Partials are logged as (line, sample); the reader returns them in IPXY's (sample, line).

    With the reordered B, the change of the logged projection between two passes is B times the
    logged correction, and the linear model IPXY + B (G0 - GPMD) reproduces the projection at G0.
    """
    for image in log10.images:
        first, second = image.evaluations[:2]
        np.testing.assert_allclose(
            second.image_point - first.image_point, first.ground_partials @ log10.corrections[0], atol=5e-4
        )
        predicted = image.measurement + first.ground_partials @ (log10.start_point - image.ray[1])
        np.testing.assert_allclose(first.image_point, predicted, atol=5e-3)
        np.testing.assert_allclose(first.residual, image.measurement - first.image_point, atol=1e-9)
        chi = first.residual @ np.linalg.solve(first.covariance, first.residual)
        assert chi == pytest.approx(first.chi_square, rel=2e-3)


def test_weight_rebuilt_from_sigma_model(testbed):
    """The logged W equals A C_p A' with the data README's sigmas, to its 4 printed digits."""
    covariance = np.diag(REFERENCE_PARAMETER_SIGMAS**2)
    for image in testbed.images[::37]:
        for logged in image.evaluations:
            rebuilt = logged.sensor_partials @ covariance @ logged.sensor_partials.T
            scale = np.sqrt(np.outer(np.diag(rebuilt), np.diag(rebuilt)))
            np.testing.assert_allclose(rebuilt / scale, logged.covariance / scale, atol=6e-4)


def test_ray_points_are_collinear_and_on_the_model(log10):
    for image in log10.images:
        hi, md, lo = image.ray
        np.testing.assert_allclose(md, 0.5 * (hi + lo), atol=1e-6)
        model = log10.sensor_model(image.index)
        np.testing.assert_allclose(model.image_to_ground(image.measurement, md[2]), md, atol=1e-9)


def test_xz_and_plain_read_the_same(tmp_path, log10):
    packed = tmp_path / "log.txt.xz"
    packed.write_bytes(lzma.compress(datasets.data_path("hourmig10.txt").read_bytes()))
    again = read_projector_log(packed)
    np.testing.assert_array_equal(again.images[3].evaluations[2].sensor_partials, log10.images[3].evaluations[2].sensor_partials)


def test_bad_evaluation_index(log10):
    with pytest.raises(InputError, match="evaluation 7"):
        log10.sensor_model(0, evaluation=7)


def _lines() -> list[str]:
    return datasets.data_path("hourmig10.txt").read_text().splitlines()


def _write(tmp_path, lines: list[str]):
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def _index(lines: list[str], prefix: str, nth: int = 0) -> int:
    return [i for i, line in enumerate(lines) if line.startswith(prefix)][nth]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda L: L[: _index(L, "sensor partials") + 5], "ends inside"),
        (lambda L: L[: _index(L, "HOURMIG IPXY", 3)] + L[_index(L, "HOURMIG IPXY", 3) + 1 :], "no IPXY"),
        (lambda L: L[: _index(L, "HOURMIG GPLO", 2)] + L[_index(L, "HOURMIG GPLO", 2) + 1 :], "GPLO"),
        (lambda L: [l.replace("NIMG\t10", "NIMG\t11") for l in L], "NIMG says 11"),
        (lambda L: [l for l in L if not l.startswith("HOURMIG G0")], "G0"),
        (lambda L: [l for l in L if not l.startswith("HOURMIG")], "not a projector log"),
        (lambda L: [l.replace("row   0: 2.22045e-001", "row   0: abc") for l in L], "not a number"),
        (lambda L: [l.replace("row   2: -2.67116e-005", "row   5: -2.67116e-005", 1) for l in L], "expected 'row 2:'"),
        (lambda L: [l.replace("HOURMIG RES\t0\t0.6489", "HOURMIG RES\t4\t0.6489") for l in L], "RES line names image 4"),
        (lambda L: [l.replace("HOURMIG_G2IXY \t3\t", "HOURMIG_G2IXY \t42\t", 1) for l in L], "names image 42"),
        (lambda L: [l for l in L if not l.startswith("HOURMIG COV")], "FINAL, COV and REFVAR"),
        (lambda L: [l.replace("HOURMIG IPXY\t30511.2450000000", "HOURMIG IPXY\tnan") for l in L], "NaN"),
        (lambda L: [l.replace("HOURMIG IMG\t1\t", "HOURMIG IMG\t5\t") for l in L], "expected 'HOURMIG IMG 1"),
        (lambda L: [l for l in L if l.strip() != "W (2x2)"], "expected block 'W (2x2)'"),
    ],
)
def test_malformed_logs(tmp_path, mutate, message):
    path = _write(tmp_path, mutate(_lines()))
    with pytest.raises(FileFormatError, match=re.escape(message)) as info:
        read_projector_log(path)
    assert str(path) in str(info.value)


def test_missing_block_of_one_image(tmp_path):
    lines = _lines()
    start = _index(lines, "HOURMIG_G2IXY \t9", 1)
    end = _index(lines, "HOURMIG RES\t9", 1)
    path = _write(tmp_path, lines[:start] + lines[end + 1 :])
    with pytest.raises(FileFormatError, match="pass 1 evaluates 9 of 10"):
        read_projector_log(path)


def test_unreadable_files(tmp_path):
    with pytest.raises(FileFormatError, match="cannot read"):
        read_projector_log(tmp_path / "absent.txt")
    broken = tmp_path / "broken.txt.xz"
    broken.write_bytes(b"not xz at all")
    with pytest.raises(FileFormatError, match="cannot read"):
        read_projector_log(broken)
