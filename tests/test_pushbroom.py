"""The physical pushbroom model on the real WorldView-1 ISD files: interpolation, ground-to-image,
partials against numerical derivatives, agreement with the files' own RPCs, and malformed files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from gtsam_mig.geodesy.frames import ECEF, GEODETIC, transform
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import FileFormatError, InputError, OutsideImageError
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.pushbroom import PARAMETER_STEPS, Attitude, Corrections, Ephemeris, refraction_displacement


@pytest.fixture(scope="module", params=datasets.WORLDVIEW1_FILES, ids=["wv1_2017", "wv1_2012"])
def isd(request):
    return read_digitalglobe_isd(datasets.data_path(request.param))


@pytest.fixture(scope="module")
def belgium():
    return read_digitalglobe_isd(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))


def _grid(geometry, n=7):
    lines, samples = np.meshgrid(np.linspace(0, geometry.n_lines - 1, n), np.linspace(0, geometry.camera.n_samples - 1, n))
    return np.column_stack([samples.ravel(), lines.ravel()])


def test_reader_facts(belgium):
    g = belgium.geometry
    assert belgium.satellite == "WV01"
    assert (g.n_lines, g.camera.n_samples) == (26828, 35180)
    assert g.line_rate == 24000.0 and g.camera.principal_distance == pytest.approx(7949.165)
    assert g.camera.pitch / g.camera.principal_distance == pytest.approx(1.006e-6, rel=1e-3)  # ~1 urad per pixel
    assert g.first_line_time == pytest.approx(6.0082, abs=1e-3)  # 6 s after the first ephemeris sample
    assert belgium.err_bias == 3.29 and belgium.err_rand == 0.26
    sigma = np.sqrt(np.diag(belgium.parameter_covariance))
    assert 0.02 < sigma[0] < 0.2 and 1e-6 < sigma[9] < 5e-6  # centimetres and microradians
    assert np.all(sigma[3:9] == 0) and np.all(sigma[12:] == 0)


def test_hermite_interpolation_matches_the_samples(belgium):
    eph = belgium.geometry.ephemeris
    position, velocity = eph.at(eph.times[5:10])
    np.testing.assert_allclose(position, eph.positions[5:10], atol=1e-6)
    np.testing.assert_allclose(velocity, eph.velocities[5:10], atol=1e-6)
    # between samples: velocity is the derivative of the interpolated position
    t = np.array([eph.times[100] + 0.0073])
    numeric = (eph.at(t + 1e-4)[0] - eph.at(t - 1e-4)[0]) / 2e-4
    np.testing.assert_allclose(eph.at(t)[1], numeric, rtol=1e-7)
    # a cubic is reproduced exactly
    times = np.linspace(0, 1, 6)
    cubic = lambda t: np.column_stack([t**3, 2 * t**2 - t, 3 + 0 * t])  # noqa: E731
    dcubic = lambda t: np.column_stack([3 * t**2, 4 * t - 1, 0 * t])  # noqa: E731
    e = Ephemeris(times, cubic(times), dcubic(times))
    probe = np.array([0.13, 0.55, 0.91])
    np.testing.assert_allclose(e.at(probe)[0], cubic(probe), atol=1e-12)


def test_attitude_checks(belgium):
    att = belgium.geometry.attitude
    np.testing.assert_allclose(np.abs(np.sum(att.at(att.times[3:6]).as_quat() * att.quaternions[3:6], axis=1)), 1.0, atol=1e-12)
    bad = att.quaternions.copy()
    bad[2] *= 1.01
    with pytest.raises(InputError, match="not a unit quaternion"):
        Attitude(att.times, bad)


#: Measured disagreement (max, RMS; px) of the physical model and the file's RPC on the 50 x 50
#: grid below, with a little headroom: 0.441 / 0.115 px (2017), 0.091 / 0.054 px (2012).
RPC_AGREEMENT = {"wv1_2017_belgium.xml": (0.46, 0.125), "wv1_2012_india.xml": (0.10, 0.065)}


def test_agrees_with_the_files_rpc_on_a_dense_grid(isd):
    """On a 50 x 50 image grid at the bottom and top of the RPC's height range, the physical model
    and the RPC agree to the measured 0.44 px (2017) / 0.09 px (2012). The 2017 file's worst
    points are at lines ~100-1600: its attitude samples there carry a 55-63 urad/s rate step,
    which slerp follows and the smooth cubic RPC cannot; everywhere else both files agree to
    0.15 px (an 11 x 11 grid, which misses those lines, saw only 0.14 px)."""
    c = isd.rpc.coefficients
    model = isd.model()
    grid = _grid(isd.geometry, 50)
    distance = []
    for h in c.height_offset + c.height_scale * np.array([-1.0, 1.0]):
        ground = _i2g(model, grid, h)
        distance.append(np.linalg.norm(isd.rpc.ground_to_image(transform(ground, ECEF, GEODETIC)) - grid, axis=1))
    distance = np.concatenate(distance)
    worst, rms = RPC_AGREEMENT[Path(isd.path).name]
    assert distance.max() < worst, distance.max()
    assert np.sqrt(np.mean(distance**2)) < rms
    lines = np.tile(grid[:, 1], 2)
    assert distance[lines > 2000].max() < 0.15
    if Path(isd.path).name.startswith("wv1_2017"):
        assert distance.max() > 0.4 and 100 < lines[np.argmax(distance)] < 1600


def test_the_2017_attitude_rate_step(belgium):
    """The cause of the 2017 file's worst RPC disagreement: between the attitude samples around line
    0 the body rate jumps by 54-63 urad/s; between all other samples over the image it changes by
    less than 5 urad/s."""
    from scipy.spatial.transform import Rotation

    g, att = belgium.geometry, belgium.geometry.attitude
    rotations = Rotation.from_quat(att.quaternions)
    rates = (rotations[:-1].inv() * rotations[1:]).as_rotvec() / np.diff(att.times)[:, None]
    change = np.linalg.norm(np.diff(rates, axis=0), axis=1)
    line = (att.times[1:-1] - g.first_line_time) * g.line_rate  # the sample between two rate intervals
    over_image = (line > -1000) & (line < g.n_lines + 1000)
    step = over_image & (change > 50e-6)
    assert np.all(change[step] < 65e-6) and np.all(np.abs(line[step]) < 600) and step.sum() == 2
    assert np.all(change[over_image & ~step] < 5e-6)


@pytest.mark.parametrize("height", [-500.0, 0.0, 2000.0, 3500.0, 4750.0, 6000.0, 9000.0])
def test_image_to_ground_from_below_sea_level_to_mountain_tops(isd, height):
    """Image-to-ground over the whole image (a 7 x 7 grid including the corners) at heights from
    -500 m to 9,000 m lands exactly at the height and projects back onto the pixel."""
    model = isd.model()
    grid = _grid(isd.geometry, 7)
    ground = _i2g(model, grid, height)
    np.testing.assert_allclose(transform(ground, ECEF, GEODETIC)[:, 2], height, atol=1e-6)
    np.testing.assert_allclose(model.ground_to_image(ground), grid, atol=1e-6)
    np.testing.assert_allclose(model.image_to_ground(grid[-1], height), ground[-1], atol=1e-6)


def _i2g(model, images, height):
    from gtsam_mig.sensors.pushbroom import _image_to_ground

    p = np.broadcast_to(model.parameters, (len(images), 18)).copy()
    return _image_to_ground(model.geometry, images, height, p)


def test_each_correction_is_needed(belgium):
    """Without velocity aberration ~25 px, without light time ~1 px, without refraction ~2 px."""
    c = belgium.rpc.coefficients
    grid = _grid(belgium.geometry, 3)
    def worst(corrections):
        ground = _i2g(belgium.model(corrections), grid, c.height_offset)
        return np.linalg.norm(belgium.rpc.ground_to_image(transform(ground, ECEF, GEODETIC)) - grid, axis=1).max()
    assert worst(Corrections(False, True, True)) > 20
    assert worst(Corrections(True, False, True)) > 0.5
    assert worst(Corrections(True, True, False)) > 1.5
    assert worst(Corrections()) < 0.2


def test_round_trips(belgium):
    model = belgium.model()
    grid = _grid(belgium.geometry, 5)
    ground = _i2g(model, grid, 120.0)
    np.testing.assert_allclose(model.ground_to_image(ground), grid, atol=1e-6)
    np.testing.assert_allclose(transform(ground, ECEF, GEODETIC)[:, 2], 120.0, atol=1e-6)
    single = model.image_to_ground(grid[7], 120.0)
    np.testing.assert_allclose(single, ground[7], atol=1e-6)


def test_partials_against_numerical_derivatives(belgium):
    model = belgium.model()
    point = model.image_to_ground([12000.0, 9000.0], 90.0)
    projection = model.project(point[None, :])
    b = numericalDerivative11(lambda x: model.ground_to_image(x), point, 0.3)
    np.testing.assert_allclose(projection.ground_partials[0], b, rtol=1e-6, atol=1e-8)
    a = np.column_stack([
        numericalDerivative11(lambda d, j=j: model.ground_to_image(point, np.eye(18)[j] * d[0]), np.zeros(1), 0.3 * PARAMETER_STEPS[j])[:, 0]
        for j in range(18)
    ])
    np.testing.assert_allclose(projection.sensor_partials[0], a, rtol=1e-5, atol=1e-6 * np.abs(a).max())
    # moving the camera along-track by 1 m looks like moving the ground by -1 m along-track
    t = np.array([belgium.geometry.reference_time])
    frame = belgium.geometry.orbital_frame(*belgium.geometry.ephemeris.at(t))[0]
    np.testing.assert_allclose(projection.sensor_partials[0][:, 0], -projection.ground_partials[0] @ frame[0], rtol=2e-3, atol=2e-3)


def test_vectorised_equals_one_at_a_time(belgium):
    model = belgium.model()
    ground = _i2g(model, _grid(belgium.geometry, 3), 50.0)
    together = model.project(ground)
    for k in (0, 4, 8):
        alone = model.project(ground[k : k + 1])
        np.testing.assert_allclose(together.image[k], alone.image[0], atol=1e-9)
        np.testing.assert_allclose(together.sensor_partials[k], alone.sensor_partials[0], rtol=1e-9, atol=1e-9)


def test_ground_to_image_converges_or_raises_everywhere(belgium):
    """Ground points on a grid three image-widths wide: each converges inside the image or raises."""
    model = belgium.model()
    g = belgium.geometry
    centre = _i2g(model, np.array([[g.camera.n_samples / 2, g.n_lines / 2]]), 50.0)[0]
    from gtsam_mig.geodesy.frames import LocalFrame

    frame = LocalFrame(centre)
    inside = outside = 0
    for east in np.linspace(-40e3, 40e3, 13):
        for north in np.linspace(-40e3, 40e3, 13):
            point = frame.to_ecef([east, north, 0.0])
            try:
                sample, line = model.ground_to_image(point)
            except (OutsideImageError, InputError) as exc:
                assert "outside" in str(exc)
                outside += 1
                continue
            assert -0.5 <= sample <= g.camera.n_samples - 0.5 and -0.5 <= line <= g.n_lines - 0.5
            np.testing.assert_allclose(model.ground_to_image(point[None, :])[0], [sample, line], atol=1e-9)
            inside += 1
    assert inside >= 9 and outside >= 100
    with pytest.raises((OutsideImageError, InputError)):
        model.ground_to_image(-centre)  # the other side of the Earth


def test_refraction_matches_a_ray_trace():
    """D = (n0 - 1) H tan z sec^2 z against Snell's law integrated through the same atmosphere."""
    from gtsam_mig.sensors.pushbroom import REFRACTIVITY, SCALE_HEIGHT

    z_top = np.radians(26.0)
    heights = np.linspace(0.0, 120e3, 200001)
    n = 1.0 + REFRACTIVITY * np.exp(-heights / SCALE_HEIGHT)
    z = np.arcsin(np.sin(z_top) / n)
    traced = np.trapezoid(np.tan(z_top) - np.tan(z), heights)
    assert refraction_displacement(z_top, np.array(0.0)) == pytest.approx(traced, rel=2e-3)
    assert traced == pytest.approx(1.40, abs=0.02)
    assert refraction_displacement(np.radians(0.0), np.array(0.0)) == 0.0


def _mutated(tmp_path, old: str, new: str):
    text = datasets.data_path(datasets.WORLDVIEW1_FILES[0]).read_text()
    assert old in text
    if old.startswith("<") and old.endswith(">") and " " not in old and "</" + old[1:] in text:
        text = text.replace("</" + old[1:], "</" + new[1:], 1)  # rename the closing tag too
    path = tmp_path / "bad.xml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("</isd>", "", "malformed or truncated"),
        ("<ATT>", "<ATX>", "missing <ATT/"),
        ("<NUMPOINTS>1036</NUMPOINTS>", "<NUMPOINTS>1035</NUMPOINTS>", "NUMPOINTS says 1035"),
        ("-9.180532203805336e-01", "-9.980532203805336e-01", "not a unit quaternion"),
        ("<FIRSTLINETIME>2017-05-25T13:37:39.990313Z", "<FIRSTLINETIME>2017-05-25T13:37:59.990313Z", "outside the ephemeris"),
        ("<PD>7.949165000000000e+03</PD>", "<PD>seven</PD>", "not a number"),
        ("<POLYORDER>-1</POLYORDER>", "<POLYORDER>2</POLYORDER>", "distortion"),
        ("<LINENUMCOEF>6.460646000000000e-03 ", "<LINENUMCOEF>", "needs 20 coefficients"),
    ],
)
def test_malformed_isd(tmp_path, old, new, message):
    with pytest.raises(FileFormatError, match=message):
        read_digitalglobe_isd(_mutated(tmp_path, old, new))


def test_not_an_isd(tmp_path):
    path = tmp_path / "other.xml"
    path.write_text("<Dimap_Document/>")
    with pytest.raises(FileFormatError, match="not a DigitalGlobe ISD"):
        read_digitalglobe_isd(path)
    with pytest.raises(FileFormatError, match="cannot read"):
        read_digitalglobe_isd(tmp_path / "absent.xml")
