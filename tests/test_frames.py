"""Frames through pyproj: round trips and independent checks of ENU and the frame Jacobians."""

from __future__ import annotations

import numpy as np
import pytest
from pyproj import Proj

from gtsam_mig.geodesy.frames import (
    ECEF,
    GEODETIC,
    JACOBIAN_STEP_M,
    LocalFrame,
    as_3d_crs,
    crs_label,
    intersect_ellipsoid,
    transform,
    utm_crs,
    utm_crs_for,
)
from gtsam_mig.plumbing.errors import InputError, NonFiniteError, OutsideImageError, ShapeError

UTM11 = utm_crs(11)
TRUTH = np.array([455000.0, 3984000.0, 1700.0])


def textbook_enu_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """ECEF -> ENU rotation from the geodetic latitude and longitude (standard formula)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    return np.array(
        [
            [-np.sin(lon), np.cos(lon), 0.0],
            [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)],
        ]
    )


@pytest.fixture(scope="module")
def frame():
    return LocalFrame.at(TRUTH, UTM11)


def test_origin_maps_to_zero(frame):
    np.testing.assert_allclose(frame.from_crs(TRUTH, UTM11), 0.0, atol=1e-7)
    lon, lat, h = frame.to_geodetic(np.zeros(3))  # always_xy order
    assert 35.9 < lat < 36.1 and -117.6 < lon < -117.4
    assert h == pytest.approx(1700.0, abs=1e-6)


@pytest.mark.parametrize("crs", [UTM11, ECEF, GEODETIC])
def test_round_trip_crs_enu_crs(frame, crs):
    rng = np.random.default_rng(1)
    enu = rng.uniform(-5000, 5000, size=(50, 3)) * [1, 1, 0.2]
    back = frame.from_crs(frame.to_crs(enu, crs), crs)
    np.testing.assert_allclose(back, enu, atol=1e-6)


def test_round_trip_utm_ecef_geodetic():
    rng = np.random.default_rng(2)
    points = TRUTH + rng.uniform(-1e4, 1e4, size=(20, 3)) * [1, 1, 0.05]
    ecef = transform(points, UTM11, ECEF)
    geo = transform(ecef, ECEF, GEODETIC)
    np.testing.assert_allclose(transform(geo, GEODETIC, UTM11), points, atol=1e-6)


def test_enu_agrees_with_textbook_rotation(frame):
    """pyproj's topocentric conversion is R (X - X0) with the textbook ENU rotation."""
    lon, lat, _ = frame.origin_lonlath
    rotation = textbook_enu_rotation(lat, lon)
    rng = np.random.default_rng(3)
    ecef = frame.origin_ecef + rng.normal(0, 1000, size=(10, 3))
    np.testing.assert_allclose(frame.from_ecef(ecef), (ecef - frame.origin_ecef) @ rotation.T, atol=1e-6)
    np.testing.assert_allclose(frame.jacobian_to_crs(np.zeros(3), ECEF), rotation.T, atol=1e-9)


def test_utm_jacobian_is_scale_times_convergence_rotation(frame):
    """d(UTM E, N)/d(ENU E, N) = k R(gamma) scaled by radius / (radius + h) at height h.

    k and gamma are PROJ's own point scale and meridian convergence; a metre at height h spans
    the angle of radius / (radius + h) metres on the ellipsoid (prime-vertical radius east,
    meridional radius north).
    """
    lon, lat, h = frame.origin_lonlath
    factors = Proj(UTM11.to_2d()).get_factors(lon, lat)
    a, e2 = 6378137.0, 0.00669437999014
    w = 1.0 - e2 * np.sin(np.radians(lat)) ** 2
    prime_vertical, meridional = a / np.sqrt(w), a * (1 - e2) / w**1.5
    jacobian = frame.jacobian_to_crs(np.zeros(3), UTM11)
    horizontal = jacobian[:2, :2]
    k = factors.meridional_scale
    np.testing.assert_allclose(np.linalg.norm(horizontal[:, 0]), k * prime_vertical / (prime_vertical + h), rtol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(horizontal[:, 1]), k * meridional / (meridional + h), rtol=1e-8)
    angle = np.degrees(np.arctan2(horizontal[1, 0], horizontal[0, 0]))
    assert abs(angle) == pytest.approx(abs(factors.meridian_convergence), abs=1e-7)
    np.testing.assert_allclose(jacobian[2], [0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(jacobian[:2, 2], 0.0, atol=1e-9)


def test_jacobian_vectorised_and_covariance_propagation(frame):
    points = np.array([[0.0, 0.0, 0.0], [100.0, -50.0, 3.0]])
    stacked = frame.jacobian_to_crs(points, UTM11)
    assert stacked.shape == (2, 3, 3)
    np.testing.assert_allclose(stacked[1], frame.jacobian_to_crs(points[1], UTM11))
    covariance = np.diag([1.0, 4.0, 9.0])
    j = stacked[0]
    np.testing.assert_allclose(frame.covariance_to_crs(covariance, points[0], UTM11), j @ covariance @ j.T)


def test_crs_helpers():
    assert crs_label(UTM11) == "EPSG:32611"
    assert as_3d_crs(crs_label(UTM11)) == UTM11
    assert crs_label(utm_crs_for(-117.5, 36.0)) == "EPSG:32611"
    assert crs_label(utm_crs_for(5.4, -43.0)) == "EPSG:32731"
    assert len(as_3d_crs(4326).axis_info) == 3


def test_frame_bad_input(frame):
    with pytest.raises(InputError):
        as_3d_crs("EPSG:999999")
    with pytest.raises(InputError):
        utm_crs(61)
    with pytest.raises(NonFiniteError):
        frame.to_crs([np.nan, 0, 0], UTM11)
    with pytest.raises(ShapeError):
        frame.to_crs([0, 0], UTM11)


def test_point_and_jacobian_in_one_pass(frame):
    enu = np.array([12.0, -7.0, 3.0])
    point, jacobian = frame.point_and_jacobian(enu, UTM11)
    np.testing.assert_allclose(point, frame.to_crs(enu, UTM11), atol=1e-9)
    np.testing.assert_allclose(jacobian, frame.jacobian_to_crs(enu, UTM11), rtol=1e-12, atol=1e-12)
    with pytest.raises(ShapeError):
        frame.point_and_jacobian(np.zeros((2, 3)), UTM11)


@pytest.mark.parametrize("height", [0.0, 1700.0])
def test_intersect_ellipsoid_along_the_normal(height):
    """Rays down the ellipsoid normal from 700 km hit the foot point at `height` (pyproj's geodetic)."""
    lonlat = np.array([[-117.5, 36.0], [5.4, -43.0], [0.0, 89.0], [100.0, 0.0]])
    ground = transform(np.column_stack([lonlat, np.full(4, height)]), GEODETIC, ECEF)
    above = transform(np.column_stack([lonlat, np.full(4, height + 700e3)]), GEODETIC, ECEF)
    hit = intersect_ellipsoid(above, ground - above, height)
    geodetic = transform(hit, ECEF, GEODETIC)
    np.testing.assert_allclose(geodetic[:, :2], lonlat, atol=1e-9)
    np.testing.assert_allclose(geodetic[:, 2], height, atol=0.02 if height else 1e-6)
    with pytest.raises(OutsideImageError, match="misses the Earth"):  # perpendicular to the radius
        intersect_ellipsoid(above, np.cross(above, [0.0, 0.0, 1.0]), height)
    with pytest.raises(OutsideImageError, match="points away"):
        intersect_ellipsoid(above, above - ground, height)


@pytest.mark.parametrize("numba", [True, False])
def test_geodetic_and_ecef_jacobians_equal_central_differences_through_pyproj(frame, numba, monkeypatch):
    """The closed forms of jacobian_to_crs against d(pyproj's conversion)/d(ENU) by central differences."""
    from gtsam_mig.plumbing import compiled

    if not numba:
        monkeypatch.setattr(compiled, "enabled", lambda: False)
    enu = np.array([[0.0, 0.0, 0.0], [3000.0, -2000.0, 150.0], [-40000.0, 25000.0, -300.0]])
    step = 1.0
    for crs, rtol in ((GEODETIC, 1e-7), (ECEF, 1e-9)):
        jacobian = frame.jacobian_to_crs(enu, crs)
        for k, x in enumerate(enu):
            columns = [(frame.to_crs(x + step * e, crs) - frame.to_crs(x - step * e, crs)) / (2 * step) for e in np.eye(3)]
            np.testing.assert_allclose(jacobian[k], np.column_stack(columns), rtol=rtol, atol=rtol * np.abs(jacobian[k]).max())
        np.testing.assert_allclose(frame.jacobian_to_crs(enu[1], crs), jacobian[1], rtol=1e-14)


def test_geodetic_jacobian_at_a_pole_falls_back_to_differences():
    polar = LocalFrame.at([0.0, 90.0, 0.0], GEODETIC)
    jacobian = polar.jacobian_to_crs(np.zeros(3), GEODETIC)
    assert np.all(np.isfinite(jacobian))
    np.testing.assert_allclose(jacobian[2], [0.0, 0.0, 1.0], atol=1e-6)


def test_numpy_closed_forms_are_pyprojs(monkeypatch):
    """Without numba, LocalFrames converts with numpy twins of the compiled closed forms (PROJ's
    formulas): pyproj's numbers to rounding, a Jacobian equal to central differences of pyproj's
    conversions, and pyproj itself near a pole."""
    from gtsam_mig.geodesy.bodies import WGS84
    from gtsam_mig.geodesy.frames import LocalFrames, from_geocentric, to_geocentric

    monkeypatch.setenv("GTSAM_MIG_NUMBA", "0")
    rng = np.random.default_rng(21)
    geodetic = np.column_stack([rng.uniform(-180, 180, 500), rng.uniform(-89.9, 89.9, 500),
                                rng.uniform(-500, 30000, 500)])
    ecef = transform(geodetic, GEODETIC, ECEF)
    np.testing.assert_allclose(to_geocentric(geodetic, GEODETIC, WGS84), ecef, rtol=0, atol=2e-8)
    expected = transform(ecef, ECEF, GEODETIC)  # PROJ's one-step formula, ~1e-6 m off the exact inverse
    found = from_geocentric(ecef, WGS84, GEODETIC)
    np.testing.assert_allclose(found[:, :2], expected[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(found[:, 2], expected[:, 2], rtol=0, atol=1e-8)
    frames = LocalFrames(ecef)
    np.testing.assert_allclose(frames.origin_lonlath[:, 1:], expected[:, 1:], rtol=0, atol=1e-8)
    np.testing.assert_allclose(frames.origin_ecef, transform(frames.origin_lonlath, GEODETIC, ECEF), rtol=0, atol=2e-8)
    for k in (0, 137, 499):
        np.testing.assert_allclose(frames.rotation[k], textbook_enu_rotation(*frames.origin_lonlath[k, 1::-1]),
                                   rtol=0, atol=1e-15)
    enu = rng.normal(scale=300.0, size=(200, 3))
    which = rng.integers(0, 500, 200)
    points, jacobian = frames.point_and_jacobian(enu, GEODETIC, which)
    reference = transform(frames.to_ecef(enu, which), ECEF, GEODETIC)
    np.testing.assert_allclose(points[:, :2], reference[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(points[:, 2], reference[:, 2], rtol=0, atol=1e-8)
    np.testing.assert_allclose(frames.to_crs(enu, GEODETIC, which), points, rtol=0, atol=0)
    scale = np.abs(jacobian).max(axis=2)  # per point and coordinate: the largest rate over the ENU axes
    for axis in range(3):
        shift = np.zeros(3)
        shift[axis] = JACOBIAN_STEP_M  # pyproj's rounding (1e-9 m) over 20 m: 1e-10 of a unit rate
        up, down = (transform(frames.to_ecef(enu + s, which), ECEF, GEODETIC) for s in (shift, -shift))
        central = (up - down) / (2 * JACOBIAN_STEP_M)
        assert np.all(np.abs(jacobian[:, :, axis] - central) <= 1e-7 * scale)
    polar = transform(np.array([[10.0, 90.0, 100.0], [-20.0, -89.99999999, 5.0]]), GEODETIC, ECEF)
    np.testing.assert_allclose(LocalFrames(polar).origin_lonlath, transform(polar, ECEF, GEODETIC), rtol=0, atol=0)
    with pytest.raises(InputError, match="outside the domain"):  # beyond a pole: pyproj's refusal
        LocalFrames.at(np.array([[10.0, 95.0, 0.0]]), GEODETIC)
