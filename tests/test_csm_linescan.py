"""The CSM linescan model (usgscsm USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL) against independent facts:
usgscsm's own published test values, round trips on the three Mars CTX ISDs, the DigitalGlobe
pushbroom on a camera both can describe, numerical derivatives, pyproj heights, malformed ISDs."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from pyproj import Transformer
from scipy.spatial.transform import Rotation, Slerp

from gtsam_mig.geodesy.bodies import WGS84, iau_body
from gtsam_mig.plumbing.errors import ConvergenceError, FileFormatError, OutsideImageError
from gtsam_mig.sensors import csm_linescan
from gtsam_mig.sensors.csm_isd import read_csm_isd
from gtsam_mig.sensors.csm_linescan import N_PARAMETERS, CsmLinescanModel, euler_matrices, lagrange_interpolate
from gtsam_mig.sensors.pushbroom import (
    Attitude,
    Corrections,
    Ephemeris,
    LinearArrayCamera,
    PushbroomGeometry,
    PushbroomModel,
)

DATA = Path(__file__).parent / "data"
CTX = DATA / "ctx_syrtis"
CTX_IMAGES = ("G21_026491_2001_XN_20N286W", "P15_006844_2009_XN_20N286W", "P17_007846_2007_XN_20N286W")
USGSCSM = DATA / "usgscsm"


@pytest.fixture(scope="module", params=CTX_IMAGES, ids=["G21", "P15", "P17"])
def ctx(request) -> CsmLinescanModel:
    return read_csm_isd(CTX / f"{request.param}.lev1.json")


@pytest.fixture(scope="module")
def g21() -> CsmLinescanModel:
    return read_csm_isd(CTX / f"{CTX_IMAGES[0]}.lev1.json")


def _whole_image(model: CsmLinescanModel, n: int = 9) -> np.ndarray:
    """An n x n grid over the whole image, edges included (CSM pixels: the image spans [0, size])."""
    g = model.geometry
    samples, lines = np.meshgrid(np.linspace(0, g.n_samples, n), np.linspace(0, g.n_lines, n))
    return np.column_stack([samples.ravel(), lines.ravel()])


# ---------------------------------------------------------------- usgscsm's published values
# usgscsm tests/LineScanCameraTests.cpp (commit ba32d13), on its test ISDs copied to tests/data/usgscsm.
# usgscsm's ImageCoord is (line, sample); here images are (sample, line).


def test_usgscsm_orbital_center():
    model = read_csm_isd(USGSCSM / "orbitalLineScan.json")
    ground = model.image_to_ground([8.0, 8.5], 0.0)
    np.testing.assert_allclose(ground, [999999.67004351015, 0.0, -812.35021438796923], rtol=0, atol=1e-9)


def test_usgscsm_orbital_image_to_ground_height():
    model = read_csm_isd(USGSCSM / "orbitalLineScan.json")
    assert np.linalg.norm(model.image_to_ground([8.0, 8.5], 100.0)) == pytest.approx(1000100.0, abs=1e-8)


@pytest.mark.parametrize("height", [0.0, 100.0, 4900.0])
def test_usgscsm_orbital_inversion(height):
    model = read_csm_isd(USGSCSM / "orbitalLineScan.json")
    images = np.column_stack([np.full(16, 8.0), np.arange(0.5, 16)])
    back = model.ground_to_image(model.image_to_ground_many(images, height))
    np.testing.assert_allclose(back, images, atol=1e-9)  # usgscsm: within 0.1 (0.002 at 4900 m)


def test_usgscsm_const_velocity_center_and_off_body():
    model = read_csm_isd(USGSCSM / "constVelocityLineScan.json")
    np.testing.assert_allclose(model.image_to_ground([8.0, 8.0], 0.0), [9.99999500000, 0.0, 0.00999999500], atol=1e-10)
    # a ray past the 10 m body: usgscsm returns its closest approach; the model refuses it
    with pytest.raises(OutsideImageError, match="misses"):
        model.image_to_ground([4.0, 0.0], 0.0)
    nearest = model.geometry.image_to_ground(np.array([[4.0, 0.0]]), 0.0, np.zeros((1, 16)), nearest_if_missed=True)
    np.testing.assert_allclose(nearest[0], [0.04799688020, -7.99961602495, 16.00004799688], atol=1e-10)


def test_usgscsm_focal_length_adjustment():
    """Parameter 15 at 0.9 half swath scales the focal length by 0.1 (usgscsm FocalLengthAdjustment)."""
    g = read_csm_isd(USGSCSM / "constVelocityLineScan.json").geometry
    p = np.zeros((1, N_PARAMETERS))
    p[0, 15] = 0.9 * g.half_swath
    _, direction = g.look_direction(np.array([[4.0, 8.5]]), p)
    np.testing.assert_allclose(direction[0], -np.array([5.0, 0.4, 0.05]) / np.sqrt(5**2 + 0.4**2 + 0.05**2), atol=1e-14)


def test_usgscsm_attitude_correction():
    """Phi bias pi/2 times the flying height is a quarter turn about y (calculateAttitudeCorrection)."""
    g = read_csm_isd(USGSCSM / "constVelocityLineScan.json").geometry
    p = np.zeros((1, N_PARAMETERS))
    p[0, 7] = np.pi / 2 * g.flying_height
    angles, _ = g._angles(np.array([-0.5]), p)
    np.testing.assert_allclose(euler_matrices(angles)[0][0], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)


def test_usgscsm_flipped_detector():
    model = read_csm_isd(USGSCSM / "flippedOrbitalLineScan.json")
    back = model.ground_to_image(model.image_to_ground([8.0, 8.7], 0.0))
    np.testing.assert_allclose(back, [8.0, 8.7], atol=1e-9)  # usgscsm: 0.001


# ---------------------------------------------------------------- the CTX ISDs


def test_ctx_reader_facts(g21):
    g = g21.geometry
    assert (g.n_lines, g.n_samples) == (19456, 5000)
    assert g.body is iau_body("Mars") and g21.crs == iau_body("Mars").geocentric
    assert g.look_sign == 1.0  # CTX looks along +z of its frame (SOURCE.txt)
    assert 5.5 < g.gsd < 6.5 and 280e3 < g.flying_height < 300e3  # ~6 m pixels from ~290 km
    assert g.half_time == pytest.approx((19456 - 0.5) * 0.001877 / 2)  # usgscsm: from the block start line
    assert g21.reference_height == 0.0 and g.height_range == (-1000.0, 1000.0)
    assert len(g.positions) == 25  # 7 ISD samples, resampled on usgscsm's 25 nodes


def test_sub_spacecraft_point_at_g21_start(g21):
    """SOURCE.txt: 19.2 N, 75.6 E at the start of G21 (planetocentric latitude of the position vector)."""
    g = g21.geometry
    position, _, _ = g.state(g.time_of_line(np.array([0.0])), np.zeros((1, N_PARAMETERS)))
    x, y, z = position[0]
    assert np.degrees(np.arctan2(z, np.hypot(x, y))) == pytest.approx(19.2, abs=0.05)
    assert np.degrees(np.arctan2(y, x)) == pytest.approx(75.6, abs=0.05)
    lon, lat, h = Transformer.from_crs(g.body.geocentric, g.body.geodetic, always_xy=True).transform(x, y, z)
    assert lon == pytest.approx(75.6, abs=0.05) and 19.2 < lat < 19.6 and 270e3 < h < 290e3  # planetographic


def test_body_rotation_gives_the_slerp_rate(g21):
    """The ISD's angular velocity (used for the body-fixed velocity) is the rate of its own SLERP."""
    data = json.loads((CTX / f"{CTX_IMAGES[0]}.lev1.json").read_text())
    block = data["body_rotation"]
    r = Rotation.from_quat(np.array(block["quaternions"])[:, [1, 2, 3, 0]])
    rate = -(r[0].inv() * r[1]).as_rotvec() / np.diff(block["ephemeris_times"])[0]
    np.testing.assert_allclose(block["angular_velocities"][0], rate, rtol=1e-7)
    # the body-fixed velocity is the derivative of the body-fixed position
    g = g21.geometry
    t = np.array([1.234, 1.234 + 1e-3, 1.234 - 1e-3])
    position, _, _ = g.state(t, np.zeros((3, N_PARAMETERS)))
    velocity = lagrange_interpolate(g.velocities, g.ephemeris_t0, g.ephemeris_dt, t[:1])[0]
    np.testing.assert_allclose((position[1] - position[2]) / 2e-3, velocity, atol=1e-3)


@pytest.mark.parametrize("height", [-8000.0, -1000.0, 0.0, 1000.0, 8000.0])
def test_round_trip_over_the_whole_image(ctx, height):
    images = _whole_image(ctx)
    back = ctx.ground_to_image(ctx.image_to_ground_many(images, height))
    np.testing.assert_allclose(back, images, rtol=0, atol=1e-6)


def test_image_to_ground_is_on_the_raised_ellipsoid(ctx):
    """usgscsm's (a + h, a + h, b + h) ellipsoid; pyproj's ellipsoidal height differs by millimetres."""
    g = ctx.geometry
    a, b = g.body.semi_major_m, g.body.semi_minor_m
    to_geodetic = Transformer.from_crs(g.body.geocentric, g.body.geodetic, always_xy=True)
    for h in (-5000.0, 0.0, 5000.0):
        x = ctx.image_to_ground_many(_whole_image(ctx, 5), h)
        np.testing.assert_allclose(
            (x[:, 0] ** 2 + x[:, 1] ** 2) / (a + h) ** 2 + x[:, 2] ** 2 / (b + h) ** 2, 1.0, atol=1e-14
        )
        heights = to_geodetic.transform(x[:, 0], x[:, 1], x[:, 2])[2]
        assert np.max(np.abs(heights - h)) <= 2.5e-6 * abs(h) + 1e-8  # 18-23 N on Mars: 2.4 mm per km


def test_image_to_ground_is_on_the_ray(g21):
    """The ground point lies on the look ray of its image point, in front of the sensor."""
    g = g21.geometry
    images = _whole_image(g21, 4)
    origin, direction = g.look_direction(images, np.zeros((len(images), N_PARAMETERS)))
    ground = g21.image_to_ground_many(images, 300.0)
    ray = ground - origin
    distance = np.linalg.norm(ray, axis=1)
    np.testing.assert_allclose(ray / distance[:, None], direction, atol=1e-12)
    assert np.all((distance > 2.6e5) & (distance < 3.3e5))


def _numerical_partials(model, ground, parameters, ground_step=1.0, parameter_steps=None):
    """Central differences of ground_to_image in X (m) and in each parameter (m).

    Small steps: the Lagrange interpolants are piecewise polynomials whose derivatives jump at the
    grid nodes (CTX attitude: every 64 lines), and a difference must stay inside one piece.
    """
    steps = np.ones(N_PARAMETERS) if parameter_steps is None else parameter_steps
    b = np.empty((len(ground), 2, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = ground_step
        b[:, :, k] = (model.ground_to_image(ground + e, parameters) - model.ground_to_image(ground - e, parameters)) / (
            2 * ground_step
        )
    a = np.empty((len(ground), 2, N_PARAMETERS))
    for k in range(N_PARAMETERS):
        e = np.zeros(N_PARAMETERS)
        e[k] = steps[k]
        a[:, :, k] = (model.ground_to_image(ground, parameters + e) - model.ground_to_image(ground, parameters - e)) / (
            2 * steps[k]
        )
    return b, a


@pytest.mark.parametrize("nominal", ["zero", "adjusted"])
def test_partials_against_numerical_derivatives(g21, nominal):
    rng = np.random.default_rng(1)
    parameters = np.zeros(N_PARAMETERS) if nominal == "zero" else rng.normal(0, 20.0, N_PARAMETERS)
    images = np.column_stack([rng.uniform(100, 4900, 12), rng.uniform(100, 19356, 12)])
    ground = np.array([g21.image_to_ground(x, h, parameters) for x, h in zip(images, rng.uniform(-2000, 2000, 12))])
    projection = g21.project(ground, parameters)
    np.testing.assert_allclose(projection.image, g21.ground_to_image(ground, parameters), atol=1e-9)
    scale = np.max(np.abs(projection.sensor_partials), axis=(0, 1))
    assert np.all(scale > 1e-5)  # every parameter moves the image
    b, a = _numerical_partials(g21, ground, parameters, 0.1, np.minimum(0.02 / scale, 1.0))  # <= 0.02 px
    np.testing.assert_allclose(projection.ground_partials, b, rtol=0, atol=1e-7)  # ~0.17 px/m
    np.testing.assert_allclose(projection.sensor_partials / scale, a / scale, rtol=0, atol=1e-6)


def test_parameter_meanings(g21):
    """Biases move the camera along the orbital frame; 1 m of an angle moves the ground by ~1 m."""
    g = g21.geometry
    images = np.array([[2500.0, 9728.0]])
    base, _ = g.look_direction(images, np.zeros((1, N_PARAMETERS)))
    t = g.time_of_line(images[:, 1])
    nominal = lagrange_interpolate(g.positions, g.ephemeris_t0, g.ephemeris_dt, t)
    velocity = lagrange_interpolate(g.velocities, g.ephemeris_t0, g.ephemeris_dt, t)
    radial = nominal[0] / np.linalg.norm(nominal[0])
    along = velocity[0] - radial * (velocity[0] @ radial)
    along /= np.linalg.norm(along)
    for k, direction in ((0, along), (1, np.cross(radial, along)), (2, radial)):
        p = np.zeros((1, N_PARAMETERS))
        p[0, k] = 10.0
        moved, _ = g.look_direction(images, p)
        np.testing.assert_allclose(moved[0] - base[0], 10.0 * direction, atol=1e-6)

    def shift(image, k):
        p = np.zeros(N_PARAMETERS)
        p[k] = 1.0
        return np.linalg.norm(g21.image_to_ground(image, 0.0, p) - g21.image_to_ground(image, 0.0))

    boresight = [g.detector_sample_origin, 9728.0]
    assert 0.8 < shift(boresight, 6) < 1.3 and 0.8 < shift(boresight, 7) < 1.3
    assert shift(boresight, 8) < 1e-3 and 0.8 < shift([0.0, 9728.0], 8) < 1.3  # kappa turns about the boresight
    assert 0.9 < shift([0.0, 9728.0], 15) < 1.1 and shift(boresight, 15) < 1e-3  # focal: scale about it


def test_default_covariance_is_usgscsm_one_pixel(g21):
    g = g21.geometry
    expected = np.array([1, 1, 1, 0.5, 0.5, 0.5, 1, 1, 1, 0.5, 0.5, 0.5, 0.25, 0.25, 0.25, 1]) * g.gsd**2
    np.testing.assert_allclose(np.diag(g21.parameter_covariance), expected)
    assert np.count_nonzero(g21.parameter_covariance - np.diag(np.diag(g21.parameter_covariance))) == 0
    mine = read_csm_isd(
        CTX / f"{CTX_IMAGES[0]}.lev1.json", parameter_covariance=np.eye(16) * 4.0, reference_height=-500.0
    )
    assert np.all(mine.parameter_covariance == np.eye(16) * 4.0) and mine.reference_height == -500.0


def test_stack_equals_the_models(g21):
    p15 = read_csm_isd(CTX / f"{CTX_IMAGES[1]}.lev1.json")
    adjusted = g21.with_parameters(np.full(N_PARAMETERS, 3.0))
    models = [g21, p15, adjusted]
    # a point both images see: P15's centre at 0 m
    ground = p15.image_to_ground([2500.0, 26112.0], 0.0)
    try:
        stack = CsmLinescanModel.stack(models).project(ground)
    except OutsideImageError:
        pytest.skip("the point is not in G21")
    for i, model in enumerate(models):
        projection = model.project(ground[None, :])
        np.testing.assert_allclose(stack.image[i], projection.image[0], atol=1e-9)
        np.testing.assert_allclose(stack.ground_partials[i], projection.ground_partials[0], atol=1e-12)
        a = projection.sensor_partials[0]
        np.testing.assert_allclose(
            stack.parameter_image_covariance[i], a @ model.parameter_covariance @ a.T, rtol=1e-10
        )
    images = np.array([m.ground_to_image(ground) for m in models])
    np.testing.assert_allclose(
        CsmLinescanModel.stack(models).image_to_ground(images, 0.0), np.tile(ground, (3, 1)), atol=1e-5
    )


def test_outside_the_image_and_convergence_safeguards(g21, monkeypatch):
    g = g21.geometry
    with pytest.raises(OutsideImageError, match="outside the 5000 x 19456 image"):
        g21.ground_to_image(g21.image_to_ground([5100.0, 100.0], 0.0))  # beyond the last sample
    far = g21.image_to_ground([2500.0, 9728.0], 0.0)
    along = g21.image_to_ground([2500.0, 9729.0], 0.0) - far
    with pytest.raises(OutsideImageError, match="far outside the image's lines"):
        g21.ground_to_image(far + along / np.linalg.norm(along) * 200e3)  # 200 km along track
    sensor, _ = g.look_direction(np.array([[2500.0, 9728.0]]), np.zeros((1, N_PARAMETERS)))
    with pytest.raises(OutsideImageError, match="behind the camera"):
        g21.ground_to_image(sensor[0] * 1.2)  # far above the spacecraft
    monkeypatch.setattr(csm_linescan, "LINE_ITERATIONS", 1)
    with pytest.raises(ConvergenceError, match="did not converge in 1 steps"):
        g21.ground_to_image(g21.image_to_ground([100.0, 15000.0], 900.0))
    assert g.n_lines == 19456


# ---------------------------------------------------------------- a camera the DG pushbroom can describe too


def _synthetic_cameras():
    """A 500 km circular Earth orbit, a camera rolled 10 degrees off nadir: a CSM ISD dict and the DG model.

    CSM pixels are DG's plus 0.5 (pixel centres at 0.5 vs 0); line 0.5 (CSM) is DG's line 0.
    """
    radius, inclination = WGS84.semi_major_m + 500e3, np.radians(70.0)
    rate = np.sqrt(3.986004418e14 / radius**3)
    normal = np.array([0.0, -np.sin(inclination), np.cos(inclination)])
    times = np.arange(0.0, 13.0, 1.0)  # ephemeris seconds of the synthetic ISD
    angle = rate * (times - 6.0) + 0.4
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.cross(normal, [1.0, 0.0, 0.0])
    positions = radius * (np.cos(angle)[:, None] * e1 + np.sin(angle)[:, None] * e2)
    velocities = radius * rate * (-np.sin(angle)[:, None] * e1 + np.cos(angle)[:, None] * e2)
    att_times = np.arange(0.0, 13.0, 0.1)
    att_angle = rate * (att_times - 6.0) + 0.4
    r = np.cos(att_angle)[:, None] * e1 + np.sin(att_angle)[:, None] * e2
    x = -np.sin(att_angle)[:, None] * e1 + np.cos(att_angle)[:, None] * e2  # along track
    z = -r  # nadir
    y = np.cross(z, x)
    nadir = Rotation.from_matrix(np.stack([x, y, z], axis=2))  # body -> ECEF
    body_to_ecef = nadir * Rotation.from_euler("x", 10.0, degrees=True)

    f, pitch, x0, y0, n_samples, n_lines, line_rate = 1000.0, 0.01, 0.3, 10.0, 2000, 3000, 500.0
    first_line, center = 3.0, 6.0
    camera = LinearArrayCamera(principal_distance=f, origin_x=x0, origin_y=y0, pitch=pitch, n_samples=n_samples)
    dg = PushbroomGeometry(
        Ephemeris(times, positions, velocities),
        Attitude(att_times, body_to_ecef.as_quat()),
        camera,
        first_line_time=first_line,
        line_rate=line_rate,
        n_lines=n_lines,
        corrections=Corrections(aberration=False, light_time=False, refraction=False),
    )
    identity = [[1.0, 0.0, 0.0, 0.0]] * 2
    isd = {
        "name_model": "USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL",
        "name_platform": "SYNTHETIC",
        "name_sensor": "PUSHBROOM",
        "image_lines": n_lines,
        "image_samples": n_samples,
        "interpolation_method": "lagrange",
        "center_ephemeris_time": center,
        "starting_ephemeris_time": first_line,
        "line_scan_rate": [[0.5, first_line - center - 0.5 / line_rate, 1.0 / line_rate]],
        "radii": {"semimajor": WGS84.semi_major_m / 1000, "semiminor": WGS84.semi_minor_m / 1000, "unit": "km"},
        "reference_height": {"minheight": -100, "maxheight": 100, "unit": "m"},
        "focal_length_model": {"focal_length": f},
        "focal2pixel_lines": [0.0, 1 / pitch, 0.0],
        "focal2pixel_samples": [0.0, 0.0, -1 / pitch],
        "detector_center": {"line": -x0 / pitch, "sample": y0 / pitch + 0.5},
        "starting_detector_line": 0,
        "starting_detector_sample": 0,
        "detector_line_summing": 1,
        "detector_sample_summing": 1,
        "optical_distortion": {"radial": {"coefficients": [0.0, 0.0, 0.0]}},
        "instrument_position": {
            "ephemeris_times": times.tolist(),
            "positions": (positions / 1000).tolist(),
            "velocities": (velocities / 1000).tolist(),
            "reference_frame": 1,
        },
        "instrument_pointing": {
            "ephemeris_times": att_times.tolist(),
            "reference_frame": 1,
            "quaternions": body_to_ecef.inv().as_quat()[:, [3, 0, 1, 2]].tolist(),
        },
        "body_rotation": {
            "ephemeris_times": [0.0, 13.0],
            "quaternions": identity,
            "angular_velocities": [[0.0, 0.0, 0.0]] * 2,
            "reference_frame": 1,
            "time_dependent_frames": [10013, 1],
        },
    }
    return isd, PushbroomModel(dg)


@pytest.fixture(scope="module")
def synthetic():
    isd, dg = _synthetic_cameras()
    return isd, read_csm_isd(isd), dg


def test_agrees_with_the_digitalglobe_pushbroom(synthetic):
    _, csm, dg = synthetic
    assert csm.crs == dg.crs
    rng = np.random.default_rng(2)
    pixels = np.column_stack([rng.uniform(0, 1999, 40), rng.uniform(0, 2999, 40)])
    heights = rng.uniform(-500, 3000, 40)
    ground = np.array([dg.image_to_ground(x, h) for x, h in zip(pixels, heights)])
    csm_projection, dg_projection = csm.project(ground), dg.project(ground)
    np.testing.assert_allclose(csm_projection.image, dg_projection.image + 0.5, rtol=0, atol=1e-6)
    np.testing.assert_allclose(csm_projection.ground_partials, dg_projection.ground_partials, rtol=0, atol=1e-7)
    # the same orbital-frame position offsets (in-track / along, cross-track, radial), in metres
    np.testing.assert_allclose(
        csm_projection.sensor_partials[:, :, :3], dg_projection.sensor_partials[:, :, :3], atol=1e-6
    )
    # and the other way: CSM image-to-ground at the pushbroom's heights (a+h, b+h ellipsoid: cm)
    back = csm.image_to_ground_many(pixels + 0.5, 0.0)
    forth = np.array([dg.image_to_ground(x, 0.0) for x in pixels])
    np.testing.assert_allclose(back, forth, atol=1e-3)


def test_isd_positions_already_body_fixed(g21):
    """reference_frame = the body frame: the reader takes positions as body-fixed (rotated here by scipy)."""
    data = json.loads((CTX / f"{CTX_IMAGES[0]}.lev1.json").read_text())
    block, rot = data["instrument_position"], data["body_rotation"]
    slerp = Slerp(rot["ephemeris_times"], Rotation.from_quat(np.array(rot["quaternions"])[:, [1, 2, 3, 0]]))
    times = np.array(block["ephemeris_times"])
    turn = slerp(times)
    omega = np.array(rot["angular_velocities"][0])
    positions, velocities = np.array(block["positions"]), np.array(block["velocities"])
    block["velocities"] = turn.apply(velocities - np.cross(omega, positions)).tolist()
    block["positions"] = turn.apply(positions).tolist()
    block["reference_frame"] = rot["time_dependent_frames"][0]
    fixed = read_csm_isd(data)
    images = _whole_image(g21, 5)
    # Hermite in the body frame vs in J2000 then rotated: the same to well under a millimetre
    np.testing.assert_allclose(
        fixed.image_to_ground_many(images, 0.0), g21.image_to_ground_many(images, 0.0), atol=1e-3
    )


def test_transverse_distortion_round_trip(synthetic):
    isd, _, _ = synthetic
    isd = copy.deepcopy(isd)
    x = [0.0, 1.0, 0.0, 1e-3, 0.0, 2e-4, 0.0, 3e-5, 0.0, 1e-5]
    y = [0.0, 0.0, 1.0, 0.0, -1e-3, 0.0, 5e-5, 0.0, 1e-5, 0.0]
    isd["optical_distortion"] = {"transverse": {"x": x, "y": y}}
    model = read_csm_isd(isd)
    images = np.column_stack([np.linspace(10, 1990, 7), np.linspace(10, 2990, 7)])
    ground = model.image_to_ground_many(images, 200.0)
    projection = model.project(ground)
    np.testing.assert_allclose(projection.image, images, atol=1e-6)
    b, _ = _numerical_partials(model, ground, np.zeros(N_PARAMETERS))
    np.testing.assert_allclose(projection.ground_partials, b, atol=1e-7)
    # the distortion moves the image: without it the same ground lands elsewhere
    isd["optical_distortion"] = {"radial": {"coefficients": [0.0, 0.0, 0.0]}}
    assert np.max(np.abs(read_csm_isd(isd).ground_to_image(ground) - images)) > 1.0


def test_radial_distortion_of_ctx():
    from gtsam_mig.sensors.csm_distortion import RadialDistortion

    ctx = RadialDistortion((-0.007343392592005451, 2.83758786362417e-05, 1.28419891240271e-08))
    u = np.column_stack([np.linspace(-17.5, 17.5, 11), np.full(11, 0.3)])  # across the 35 mm array
    d, jacobian = ctx.apply(u)
    np.testing.assert_allclose(ctx.remove(d), u, atol=1e-12)
    step = 1e-6
    numeric = np.stack(
        [
            (ctx.apply(u + [step, 0])[0] - ctx.apply(u - [step, 0])[0]) / (2 * step),
            (ctx.apply(u + [0, step])[0] - ctx.apply(u - [0, step])[0]) / (2 * step),
        ],
        axis=2,
    )
    np.testing.assert_allclose(jacobian, numeric, atol=1e-8)


def test_lagrange_interpolation_is_usgscsm_s():
    """Exact for polynomials of its order (7 inside, lower at the ends), and 2 nodes at the very ends."""
    t0, dt = -3.0, 0.5
    grid = t0 + dt * np.arange(20)
    septic = lambda t: np.column_stack([t**7 - 2 * t**3, 3 + t])
    inside = np.array([-1.23, 0.0, 2.9, 4.01])
    np.testing.assert_allclose(lagrange_interpolate(septic(grid), t0, dt, inside), septic(inside), rtol=1e-11)
    linear = lambda t: np.column_stack([2 * t - 1, -t])
    ends = np.array([-2.9, 6.4])  # in the first and last intervals: two nodes, linear
    np.testing.assert_allclose(lagrange_interpolate(linear(grid), t0, dt, ends), linear(ends), atol=1e-12)
    cubic = septic(grid)
    assert not np.allclose(lagrange_interpolate(cubic, t0, dt, ends), septic(ends))  # only linear there


# ---------------------------------------------------------------- malformed ISDs


def _ctx_data() -> dict:
    return json.loads((CTX / f"{CTX_IMAGES[0]}.lev1.json").read_text())


def _without(data: dict, *keys: str) -> dict:
    node = data
    for key in keys[:-1]:
        node = node[key]
    del node[keys[-1]]
    return data


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(name_model="USGS_ASTRO_FRAME_SENSOR_MODEL"), "not 'USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL'"),
        (lambda d: _without(d, "line_scan_rate"), "no 'line_scan_rate'"),
        (lambda d: _without(d, "instrument_position", "velocities"), "no 'velocities'"),
        (lambda d: _without(d, "focal_length_model", "focal_length"), "no 'focal_length_model.focal_length'"),
        (lambda d: _without(d, "detector_center"), "no 'detector_center'"),
        (
            lambda d: d.update(optical_distortion={"kaguyalism": {"x": [0.0], "y": [0.0]}}),
            "'kaguyalism' is not supported",
        ),
        (lambda d: d.update(optical_distortion={"radial": {}}), "radial has no 'coefficients'"),
        (lambda d: d.update(interpolation_method="linear"), "Lagrange polynomials only"),
        (lambda d: d["instrument_position"].update(reference_frame=10020), "neither the body rotation"),
        (lambda d: d.update(image_lines=12.5), "positive whole number"),
        (lambda d: d.update(line_scan_rate=[[0.5, -18.2]]), r"shape \(n, 3\)"),
        (lambda d: d["instrument_pointing"]["quaternions"][3].__setitem__(0, 2.0), "not a unit quaternion"),
        (lambda d: d["body_rotation"].update(ephemeris_times=[385621150.0, 385621178.5170259]), "body_rotation covers"),
        (lambda d: d.update(radii={"semimajor": 3396.19, "semiminor": "3376.2"}), "finite number"),
        (lambda d: d.update(focal2pixel_lines=[0.0, 0.0, 0.0]), "not invertible"),
    ],
)
def test_malformed_isd(mutate, message):
    data = _ctx_data()
    mutate(data)
    with pytest.raises(FileFormatError, match=message):
        read_csm_isd(data)


def test_malformed_files(tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text('{"name_model": "USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL",')
    with pytest.raises(FileFormatError, match="broken.json:1: malformed JSON"):
        read_csm_isd(broken)
    with pytest.raises(FileFormatError, match="cannot read"):
        read_csm_isd(tmp_path / "absent.json")
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(FileFormatError, match="must be a JSON object"):
        read_csm_isd(listed)


def test_summing_and_starting_detector(synthetic):
    """Summed pixels from a later starting detector: s = (detector sample - start) / summing, lines unchanged."""
    isd, model, _ = synthetic
    summed = copy.deepcopy(isd)
    summed.update(detector_sample_summing=2, starting_detector_sample=100, image_samples=900, detector_line_summing=2)
    other = read_csm_isd(summed)
    images = np.column_stack([np.linspace(150, 1900, 6), np.linspace(10, 2990, 6)])
    ground = model.image_to_ground_many(images, 50.0)
    expected = np.column_stack([(images[:, 0] - 100) / 2, images[:, 1]])
    np.testing.assert_allclose(other.ground_to_image(ground), expected, atol=1e-6)
    np.testing.assert_allclose(other.image_to_ground_many(expected, 50.0), ground, atol=1e-5)


def test_two_line_scan_rate_blocks(synthetic):
    """The line rate halves at line 1500.5 (a continuous clock, usgscsm's formula in each block)."""
    isd, model, _ = synthetic
    ((start_line, start, dt),) = isd["line_scan_rate"]
    switch = 1500.5
    second = start + dt * (switch - start_line + 0.5) - 0.5 * (2 * dt)  # block 2's own half-line offset
    varied = copy.deepcopy(isd)
    varied.update(line_scan_rate=[[start_line, start, dt], [switch, second, 2 * dt]], image_lines=2250)
    other = read_csm_isd(varied)
    g = other.geometry
    lines = np.array([10.0, 1500.0, 1500.5, 1501.0, 2200.0])
    expected = start + dt * np.array([10.0, 1500.0, 1500.5, 1501.5, 2899.5])  # t = T_k + dt_k (L - L_k + 0.5)
    np.testing.assert_allclose(g.time_of_line(lines), expected, rtol=0, atol=1e-12)
    images = np.column_stack([np.full(5, 700.0), lines])
    ground = other.image_to_ground_many(images, 0.0)
    np.testing.assert_allclose(other.ground_to_image(ground), images, atol=1e-6)
    # before the switch the two models are the same camera
    np.testing.assert_allclose(other.ground_to_image(ground[:2]), model.ground_to_image(ground[:2]), atol=1e-9)
