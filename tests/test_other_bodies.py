"""Frames, MIG and reports on Mars: pyproj round trips, closed-form ENU axes and covariances, refusals.

The sensor here is a test-local frame camera placed in Mars body-fixed coordinates (the package's
physical pushbroom is DigitalGlobe's, on Earth): x = c + f (u_1, u_2) / u_3 with u = R (X - C),
plus two image-offset parameters with a prior. Its geometry is defined relative to the ENU frame
at the ground point, so the same cameras can be put on Earth, and the ENU partials have a closed
form independent of the frames module.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from pyproj import CRS, Transformer

from gtsam_mig.cli import main
from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.estimation.dem_location import locate_on_dem
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.geodesy.bodies import WGS84, iau_body
from gtsam_mig.geodesy.frames import LocalFrame, LocalFrames, intersect_ellipsoid, transform, utm_crs
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io.observation_file import observation_document
from gtsam_mig.io.reports import point_rows, write_points_geojson
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.base import Projection, SensorModel
from gtsam_mig.sensors.linearized import LinearizedSensorModel

MARS = iau_body("Mars")
#: Syrtis Major, where the CTX images of ../shared/data/planetary/ctx_syrtis look.
MARS_TRUTH = np.array([73.9, 18.3, -2000.0])
EARTH_TRUTH = np.array([-117.4, 35.9, 1700.0])
FOCAL_PX = 50000.0  # CTX: 352.9 mm / 7 um
CENTRE_PX = 2500.0
C_M = 0.3**2 * np.eye(2)
C_P = np.diag([0.5, 0.4]) ** 2
#: (azimuth, zenith) in degrees and distance (m) of each camera, seen from the ground point.
VIEWS = [(0.0, 0.0, 300e3), (90.0, 20.0, 310e3), (250.0, 25.0, 320e3)]


def _camera_axes_enu(position_enu: np.ndarray) -> np.ndarray:
    """Rows x, y, z of a camera at `position_enu` looking at the ENU origin (z: the boresight)."""
    z = -position_enu / np.linalg.norm(position_enu)
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.array([x, np.cross(z, x), z])


def _views_enu() -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for azimuth, zenith, distance in VIEWS:
        az, ze = np.radians(azimuth), np.radians(zenith)
        position = distance * np.array([np.sin(ze) * np.sin(az), np.sin(ze) * np.cos(az), np.cos(ze)])
        out.append((position, _camera_axes_enu(position)))
    return out


class FrameCamera(SensorModel):
    """A frame camera in a body's Cartesian frame, with two image-offset parameters."""

    def __init__(self, centre: np.ndarray, rotation: np.ndarray, body=MARS):
        self.centre, self.rotation, self.body, self.crs = centre, rotation, body, body.geocentric

    @property
    def n_parameters(self) -> int:
        return 2

    @property
    def parameter_covariance(self) -> np.ndarray:
        return C_P

    @property
    def reference_height(self) -> float:
        return -2000.0

    def project(self, ground, parameters=None) -> Projection:
        points = np.atleast_2d(np.asarray(ground, dtype=float))
        u = (points - self.centre) @ self.rotation.T
        image = CENTRE_PX + FOCAL_PX * u[:, :2] / u[:, 2:3] + self.checked_parameters(parameters)
        # d(image)/d(u) = f / u3 [[1, 0, -u1/u3], [0, 1, -u2/u3]], then d(u)/dX = R
        du = np.zeros((len(u), 2, 3))
        du[:, 0, 0] = du[:, 1, 1] = FOCAL_PX / u[:, 2]
        du[:, :, 2] = -FOCAL_PX * u[:, :2] / u[:, 2:3] ** 2
        return Projection(image, du @ self.rotation, np.broadcast_to(np.eye(2), (len(u), 2, 2)).copy())

    def image_to_ground(self, image, height, parameters=None) -> np.ndarray:
        """The ray's point at geodetic `height`: the raised ellipsoid, then secant steps through pyproj."""
        x = (np.asarray(image, dtype=float) - CENTRE_PX - self.checked_parameters(parameters)) / FOCAL_PX
        direction = self.rotation.T @ np.array([x[0], x[1], 1.0])
        direction /= np.linalg.norm(direction)
        point = intersect_ellipsoid(self.centre[None], direction[None], height, self.body)[0]
        s = np.linalg.norm(point - self.centre)

        def gap(t: float) -> float:
            return transform(self.centre + t * direction, self.body.geocentric, self.body.geodetic)[2] - height

        s0, s1, g0 = s - 1.0, s, gap(s - 1.0)
        for _ in range(20):
            g1 = gap(s1)
            if abs(g1) < 1e-7:
                break
            s0, s1, g0 = s1, s1 - g1 * (s1 - s0) / (g1 - g0), g1
        return self.centre + s1 * direction


def _scene(body, truth_lonlath: np.ndarray):
    """Cameras of VIEWS about the point, its exact measurements, and the ENU partials in closed form."""
    truth = transform(truth_lonlath, body.geodetic, body.geocentric)
    frame = LocalFrame(truth, body)
    to_ecef = frame.jacobian_to_crs(np.zeros(3), body.geocentric)  # columns: E, N, U in body-fixed
    observations, partials_enu = [], []
    for k, (position, axes) in enumerate(_views_enu()):
        camera = FrameCamera(frame.to_ecef(position), axes @ to_ecef.T, body)
        observations.append(ImageObservation(camera, camera.ground_to_image(truth), C_M, f"camera{k}"))
        u = axes @ (-position)  # the point in the camera frame
        du = FOCAL_PX / u[2] * np.array([[1.0, 0.0, -u[0] / u[2]], [0.0, 1.0, -u[1] / u[2]]])
        partials_enu.append(du @ axes)
    return truth, observations, np.array(partials_enu)


def _closed_form_covariance(partials_enu: np.ndarray) -> np.ndarray:
    """(sum B' W B)^-1 with W = (C_m + A C_p A')^-1, A = I (Settergren & Merickel 2017, eq 5, 6)."""
    weight = np.linalg.inv(C_M + C_P)
    return np.linalg.inv(sum(b.T @ weight @ b for b in partials_enu))


# ---------------------------------------------------------------------------------------------
# frames on Mars


def test_mars_frame_round_trips_through_pyproj():
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    assert frame.body is MARS and "Mars" in repr(frame)
    rng = np.random.default_rng(3)
    lonlath = MARS_TRUTH + np.column_stack([rng.uniform(-0.05, 0.05, (20, 2)), rng.uniform(-3000, 3000, 20)])
    xyz = Transformer.from_crs(MARS.geodetic, MARS.geocentric, always_xy=True).transform(*lonlath.T)
    xyz = np.column_stack(xyz)
    enu = frame.from_crs(lonlath, MARS.geodetic)
    np.testing.assert_allclose(frame.from_ecef(xyz), enu, atol=1e-6)
    np.testing.assert_allclose(frame.to_ecef(enu), xyz, atol=1e-6)
    back = frame.to_geodetic(enu)
    # metres: the round trip's geodetic error mapped back to the body-fixed frame
    again = np.column_stack(Transformer.from_crs(MARS.geodetic, MARS.geocentric, always_xy=True).transform(*back.T))
    np.testing.assert_allclose(again, xyz, atol=1e-6)
    np.testing.assert_allclose(frame.origin_lonlath, MARS_TRUTH, atol=1e-9)
    # ENU is R (X - X0): distances are those of the body-fixed frame
    np.testing.assert_allclose(
        np.linalg.norm(enu[1:] - enu[0], axis=1), np.linalg.norm(xyz[1:] - xyz[0], axis=1), rtol=1e-12
    )


def test_mars_enu_axes_are_orthonormal_and_up_is_the_mars_normal():
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    axes = frame.jacobian_to_crs(np.zeros(3), MARS.geocentric)  # columns: E, N, U in body-fixed
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    # the normal of x^2/a^2 + y^2/a^2 + z^2/b^2 = 1 at the footprint, from the gradient (no latitude formula)
    a, b = MARS.semi_major_m, MARS.semi_minor_m
    footprint = transform([MARS_TRUTH[0], MARS_TRUTH[1], 0.0], MARS.geodetic, MARS.geocentric)
    normal = footprint / np.array([a * a, a * a, b * b])
    np.testing.assert_allclose(axes[:, 2], normal / np.linalg.norm(normal), atol=1e-9)
    # east is horizontal in the equatorial plane, north points to the +Z pole
    lon = np.radians(MARS_TRUTH[0])
    np.testing.assert_allclose(axes[:, 0], [-np.sin(lon), np.cos(lon), 0.0], atol=1e-9)
    assert axes[2, 1] > 0
    # Mars is flatter than a sphere: Up is not the radial direction (geodetic != planetocentric latitude)
    radial = footprint / np.linalg.norm(footprint)
    assert np.degrees(np.arccos(axes[:, 2] @ radial)) > 0.1


@pytest.mark.parametrize("numba", ["0", "1"])
def test_mars_frames_jacobians_against_central_differences(monkeypatch, numba):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", numba)
    origins = MARS_TRUTH + np.array([[0.0, 0.0, 0.0], [10.0, -40.0, 3000.0], [-100.0, 70.0, -500.0]])
    frames = LocalFrames.at(origins, MARS.geodetic)
    assert frames.body is MARS
    np.testing.assert_allclose(frames.from_crs(origins, MARS.geodetic), 0.0, atol=1e-7)
    enu = np.array([[5.0, -3.0, 2.0], [100.0, 50.0, -20.0], [-7.0, 1.0, 30.0]])
    step = 0.5
    for crs in (MARS.geodetic, MARS.geocentric, CRS("IAU_2015:49912")):
        _, jacobian = frames.point_and_jacobian(enu, crs)
        numeric = np.empty_like(jacobian)
        for j in range(3):
            delta = np.zeros(3)
            delta[j] = step
            numeric[:, :, j] = (frames.to_crs(enu + delta, crs) - frames.to_crs(enu - delta, crs)) / (2 * step)
        scale = np.abs(numeric).max(axis=2, keepdims=True)
        assert np.all(np.abs(jacobian - numeric) <= 1e-6 * scale), crs.name
    # the frames agree with LocalFrame's (PROJ's topocentric)
    single = LocalFrame.at(origins[1], MARS.geodetic)
    np.testing.assert_allclose(frames.to_ecef(enu[1:2], np.array([1])), single.to_ecef(enu[1:2]), atol=1e-6)


def test_iau_crss_of_mars_are_the_same_point_and_west_longitudes_are_refused():
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    # Mars (2015) / Ocentric / Equirectangular (planetocentric latitude) and its ographic twin
    for code in ("IAU_2015:49912", "IAU_2015:49911"):
        crs = CRS(code).to_3d()
        point = Transformer.from_crs(MARS.geodetic, crs, always_xy=True).transform(*MARS_TRUTH)
        np.testing.assert_allclose(frame.from_crs(point, crs), 0.0, atol=1e-6)
        assert LocalFrame.at(point, crs).body is MARS
    # the ographic geographic CRS: longitude positive west, which always_xy leaves latitude first
    with pytest.raises(InputError, match="westward"):
        LocalFrame.at([360.0 - MARS_TRUTH[0], MARS_TRUTH[1], MARS_TRUTH[2]], CRS("IAU_2015:49901").to_3d())
    # and the planetocentric one, whose spherical axes stay latitude first
    with pytest.raises(InputError, match="latitude first"):
        frame.from_crs(MARS_TRUTH, CRS("IAU_2015:49902"))


def test_mixing_bodies_raises():
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    with pytest.raises(InputError, match="Mars.*Earth|Earth.*Mars"):
        frame.from_crs(EARTH_TRUTH, WGS84.geodetic)
    with pytest.raises(InputError, match="on Mars"):
        frame.to_crs(np.zeros(3), utm_crs(11))
    with pytest.raises(InputError, match="another's"):
        transform(MARS_TRUTH, MARS.geodetic, WGS84.geodetic)
    with pytest.raises(InputError, match="on Mars"):
        LocalFrames.at(MARS_TRUTH[None], MARS.geodetic).to_crs(np.zeros((1, 3)), WGS84.geocentric)
    # a Mars CRS on the IAU sphere: PROJ would only shift by a ballpark offset, keeping the latitude
    with pytest.raises(InputError, match="ballpark"):
        frame.from_crs(MARS_TRUTH, CRS("IAU_2015:49900").to_3d())
    moon = iau_body("Moon")
    with pytest.raises(InputError, match="Moon"):
        transform(MARS_TRUTH, MARS.geodetic, moon.geodetic)
    with pytest.raises(InputError, match="Body"):
        LocalFrame(np.ones(3) * 2e6, "Mars")


# ---------------------------------------------------------------------------------------------
# MIG, mono, DEM and batch on Mars


@pytest.fixture(scope="module")
def mars_scene():
    return _scene(MARS, MARS_TRUTH)


def test_mig_on_mars_returns_the_point_in_mars_geodetic_with_the_enu_covariance(mars_scene):
    truth, observations, partials_enu = mars_scene
    result = geoposition(observations)
    assert result.body is MARS and result.crs is MARS.geocentric
    np.testing.assert_allclose(result.point, truth, atol=1e-5)
    np.testing.assert_allclose(result.point_ecef, truth, atol=1e-5)
    np.testing.assert_allclose(result.point_geodetic[:2], MARS_TRUTH[:2], atol=1e-10)  # degrees: ~6 mm
    assert result.point_geodetic[2] == pytest.approx(MARS_TRUTH[2], abs=1e-5)
    expected = _closed_form_covariance(partials_enu)
    np.testing.assert_allclose(result.covariance_enu, expected, rtol=1e-6)
    # the body-fixed covariance is the same ellipsoid, rotated
    axes = result.frame.jacobian_to_crs(np.zeros(3), MARS.geocentric)
    np.testing.assert_allclose(
        result.covariance, axes @ expected @ axes.T, rtol=1e-6, atol=1e-9 * np.abs(expected).max()
    )
    # results in the Mars geodetic CRS: the same point, and ISIS's planetocentric coordinates
    geodetic = geoposition(observations, crs=MARS.geodetic)
    np.testing.assert_allclose(geodetic.point, MARS_TRUTH, atol=1e-5)
    lon, lat, radius = result.point_planetocentric
    assert radius == pytest.approx(np.linalg.norm(truth)) and lon == pytest.approx(MARS_TRUTH[0])
    assert lat == pytest.approx(np.degrees(np.arctan2(truth[2], np.hypot(truth[0], truth[1]))))
    summary = result.to_dict()
    assert summary["body"] == "Mars (2015)" and summary["point_planetocentric"]["radius"] == pytest.approx(radius)


def test_the_same_geometry_on_earth_gives_the_same_enu_covariance(mars_scene):
    _, mars_observations, _ = mars_scene
    _, earth_observations, _ = _scene(WGS84, EARTH_TRUTH)
    mars, earth = geoposition(mars_observations), geoposition(earth_observations)
    assert earth.body is WGS84 and "point_planetocentric" not in earth.to_dict()
    np.testing.assert_allclose(earth.point_geodetic, EARTH_TRUTH, atol=1e-5)
    np.testing.assert_allclose(mars.covariance_enu, earth.covariance_enu, rtol=1e-6)
    np.testing.assert_allclose([mars.ce90, mars.le90], [earth.ce90, earth.le90], rtol=1e-6)


def test_mig_refuses_a_result_crs_or_an_image_on_another_body(mars_scene):
    _, observations, _ = mars_scene
    with pytest.raises(InputError, match="Mars"):
        geoposition(observations, crs="EPSG:4979")
    _, earth_observations, _ = _scene(WGS84, EARTH_TRUTH)
    with pytest.raises(InputError, match="Mars"):
        geoposition(observations[:2] + earth_observations[2:])


def test_mono_and_dem_location_on_mars(mars_scene):
    _, observations, _ = mars_scene
    mono = locate_at_height(observations[1], MARS_TRUTH[2])
    assert mono.body is MARS
    np.testing.assert_allclose(mono.point_geodetic, MARS_TRUTH, atol=1e-6)
    # a flat DEM at the point's height in a Mars geographic grid (0.001 deg posts, ~60 m)
    dem = DEM(
        np.full((41, 41), MARS_TRUTH[2]), np.array([73.88, 0.001, 0.0, 18.32, 0.0, -0.001]), MARS.geographic_2d, 1.0
    )
    assert dem.body is MARS
    located = locate_on_dem(observations[1], dem)
    np.testing.assert_allclose(located.point_geodetic, MARS_TRUTH, atol=1e-6)
    with pytest.raises(InputError, match="westward"):  # IAU_2015:49901: longitude positive west
        DEM(dem.heights, np.array([-73.88, 0.001, 0.0, 18.32, 0.0, -0.001]), CRS("IAU_2015:49901"), 1.0)
    earth_dem = DEM(np.full((5, 5), 0.0), np.array([73.88, 0.01, 0.0, 18.32, 0.0, -0.01]), CRS.from_epsg(4326), 1.0)
    with pytest.raises(InputError, match="Mars"):
        locate_on_dem(observations[1], earth_dem)


def test_batch_on_mars_equals_per_point_mig(mars_scene):
    _, observations, _ = mars_scene
    second = transform(MARS_TRUTH + [0.01, -0.01, 300.0], MARS.geodetic, MARS.geocentric)
    sensors = [o.sensor for o in observations]
    measurements = np.array([o.measurement for o in observations] + [s.ground_to_image(second) for s in sensors])
    batch = BatchObservations(
        sensors, np.repeat([0, 1], 3), np.tile([0, 1, 2], 2), measurements, np.broadcast_to(C_M, (6, 2, 2))
    )
    result = geoposition_many(batch, crs=MARS.geodetic)
    single = geoposition(observations, crs=MARS.geodetic)
    assert list(result.points["status"]) == ["ok", "ok"]
    np.testing.assert_allclose(result.points["point_geodetic"][0], single.point_geodetic, atol=1e-9)
    np.testing.assert_allclose(result.points["point_geodetic"][1], MARS_TRUTH + [0.01, -0.01, 300.0], atol=1e-9)
    np.testing.assert_allclose(result.points["covariance_enu"][0], single.covariance_enu, rtol=1e-7)


# ---------------------------------------------------------------------------------------------
# reports on Mars


def _linearized_on_mars(observations) -> list[ImageObservation]:
    """The cameras as linearized models in Mars geodetic coordinates (the JSON document's form)."""
    truth = transform(MARS_TRUTH, MARS.geodetic, MARS.geocentric)
    frame = LocalFrame(truth, MARS)
    to_geodetic = frame.jacobian_to_crs(np.zeros(3), MARS.geodetic)
    out = []
    for o in observations:
        projection = o.sensor.project(truth)
        b_enu = projection.ground_partials[0] @ frame.jacobian_to_crs(np.zeros(3), MARS.geocentric)
        model = LinearizedSensorModel(
            projection.image[0], MARS_TRUTH, b_enu @ np.linalg.inv(to_geodetic), np.eye(2), C_P, MARS.geodetic
        )
        out.append(ImageObservation(model, o.measurement, C_M, o.image_id))
    return out


def test_locate_json_reports_mars_coordinates(mars_scene, tmp_path, capsys):
    _, observations, partials_enu = mars_scene
    document = observation_document(_linearized_on_mars(observations), MARS.geodetic)
    path = tmp_path / "mars.json"
    path.write_text(json.dumps(document))
    assert main(["locate", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["body"] == "Mars (2015)"
    geodetic = out["point_geodetic"]
    np.testing.assert_allclose([geodetic["longitude"], geodetic["latitude"]], MARS_TRUTH[:2], atol=1e-9)
    assert geodetic["height"] == pytest.approx(MARS_TRUTH[2], abs=1e-4)
    np.testing.assert_allclose(out["covariance_enu"], _closed_form_covariance(partials_enu), rtol=1e-5)
    assert main(["locate", str(path)]) == 0
    assert "lon, lat, h (Mars (2015)) 73.9" in capsys.readouterr().out


def test_geojson_on_mars_names_the_body_crs(tmp_path):
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    enu = np.array([[0.0, 0.0, 0.0], [500.0, -300.0, 20.0]])
    covariances = np.array([np.diag([4.0, 1.0, 9.0]), np.diag([1.0, 1.0, 1.0])])
    lonlath = frame.to_geodetic(enu)
    rows = point_rows(
        ["a", "b"], ["tie", "tie"], lonlath, covariances, [3.0, 2.0], [4.0, 1.6], [3, 2], [0.1, 0.2], [1, 1]
    )
    header = (
        "point_id",
        "kind",
        "lon",
        "lat",
        "height",
        "sigma_e",
        "sigma_n",
        "sigma_u",
        "ce90",
        "le90",
        "n_views",
        "residual_rms_px",
        "inlier",
    )
    path = write_points_geojson(tmp_path / "mars.geojson", frame, enu, header, rows, covariances)
    collection = json.loads(path.read_text())
    named = CRS.from_user_input(collection["crs"]["properties"]["name"])
    assert collection["crs"]["type"] == "name" and named == MARS.geodetic
    points = [f for f in collection["features"] if f["geometry"]["type"] == "Point"]
    np.testing.assert_allclose([p["geometry"]["coordinates"] for p in points], lonlath)
    ring = np.array(
        next(f for f in collection["features"] if f["geometry"]["type"] == "Polygon")["geometry"]["coordinates"][0]
    )
    # the first ellipse's semi-axes, sqrt(chi2_2(0.9)) sigma, measured on Mars through its frame
    ring_enu = frame.from_crs(np.column_stack([ring, np.full(len(ring), lonlath[0, 2])]), MARS.geodetic)
    radii = np.hypot(ring_enu[:, 0], ring_enu[:, 1])
    k = np.sqrt(-2.0 * np.log(0.1))
    assert radii.max() == pytest.approx(2.0 * k, rel=1e-6) and radii.min() == pytest.approx(1.0 * k, rel=1e-2)
    earth = write_points_geojson(
        tmp_path / "earth.geojson", LocalFrame.at(EARTH_TRUTH, WGS84.geodetic), enu, header, rows, covariances
    )
    assert "crs" not in json.loads(earth.read_text())


def test_a_control_point_on_mars_and_its_ecef_sigmas():
    from gtsam_mig.geometry.control import GroundControlPoint

    lon, lat, h = MARS_TRUTH
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    gcp = GroundControlPoint(
        "m1", lat, lon, h, np.array([10.0, 20.0, 30.0]), (), np.empty((0, 2)), np.empty((0, 2)), MARS
    )
    # body-fixed x, y, z sigmas seen in ENU: R' diag R with R's columns the Mars E, N, U axes
    axes = frame.jacobian_to_crs(np.zeros(3), MARS.geocentric)
    np.testing.assert_allclose(gcp.covariance_enu(frame), axes.T @ np.diag([100.0, 400.0, 900.0]) @ axes, atol=1e-6)
    earth = GroundControlPoint("e1", lat, lon, h, np.ones(3), (), np.empty((0, 2)), np.empty((0, 2)))
    with pytest.raises(InputError, match="Mars"):
        earth.covariance_enu(frame)


def test_a_bundle_adjustment_on_mars_reports_mars_points(mars_scene):
    from gtsam_mig.estimation.bundle import BundleProblem, solve_bundle

    _, observations, _ = mars_scene
    sensors = [o.sensor for o in observations]
    frame = LocalFrame.at(MARS_TRUTH, MARS.geodetic)
    rng = np.random.default_rng(5)
    truth_enu = np.column_stack([rng.uniform(-2000, 2000, (6, 2)), rng.uniform(-300, 300, 6)])
    truth = frame.to_ecef(truth_enu)
    image_index, point_index = np.tile([0, 1, 2], 6), np.repeat(np.arange(6), 3)
    measurements = np.array([sensors[i].ground_to_image(truth[j]) for i, j in zip(image_index, point_index)])
    problem = BundleProblem(
        sensors,
        frame,
        image_index,
        point_index,
        measurements,
        np.broadcast_to(C_M, (18, 2, 2)),
        truth_enu + rng.normal(scale=5.0, size=(6, 3)),
    )
    solution = solve_bundle(problem)
    np.testing.assert_allclose(solution.points, truth_enu, atol=1e-4)
    reports = solution.report(range(6))
    expected = transform(truth, MARS.geocentric, MARS.geodetic)
    geodetic = np.array([r.geodetic for r in reports])
    np.testing.assert_allclose(geodetic[:, :2], expected[:, :2], atol=1e-9)  # degrees: 0.06 mm
    np.testing.assert_allclose(geodetic[:, 2], expected[:, 2], atol=1e-4)


@pytest.mark.parametrize("name", ["Moon", "Mercury", "Europa"])
def test_frames_on_other_catalogued_bodies(name):
    body = iau_body(name)
    origin = np.array([-30.0, 45.0, 1500.0])
    frame = LocalFrame.at(origin, body.geodetic)
    assert frame.body is body
    points = origin + np.array([[0.01, -0.02, 100.0], [-0.03, 0.01, -800.0]])
    xyz = transform(points, body.geodetic, body.geocentric)
    enu = frame.from_crs(points, body.geodetic)
    np.testing.assert_allclose(frame.to_ecef(enu), xyz, atol=1e-6)
    axes = frame.jacobian_to_crs(np.zeros(3), body.geocentric)
    footprint = transform([origin[0], origin[1], 0.0], body.geodetic, body.geocentric)
    normal = footprint / np.array([body.semi_major_m**2, body.semi_major_m**2, body.semi_minor_m**2])
    np.testing.assert_allclose(axes[:, 2], normal / np.linalg.norm(normal), atol=1e-9)
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)
