"""Landsat SOM frame and MSS geometry: pyproj round trips and the partials' structure (sec IV)."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.landsat.mss import DEVIATIONS, MSSGeometry
from gtsam_mig.landsat.som import LandsatOrbit, SceneFrame
from gtsam_mig.plumbing.errors import InputError, OutsideImageError


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry(SceneFrame(5, 44, 34))


def test_wrs2_scene_centres():
    equator = SceneFrame(5, 44, 60)
    lon, lat = equator.centre_lonlat
    assert lat == pytest.approx(0.0, abs=1e-9)
    # the descending node of path 44: 64.60 W for path 1, 360/233 deg west per path
    assert lon == pytest.approx(-64.60 - 43 * 360 / 233, abs=0.05)
    lon, lat = SceneFrame(5, 44, 34).centre_lonlat
    assert lat == pytest.approx(37.5, abs=0.3) and lon == pytest.approx(-122.2, abs=0.3)  # San Francisco Bay
    assert SceneFrame(4, 1, 60).centre_lonlat[0] == pytest.approx(-64.6, abs=0.05)


def test_orbit_is_the_soms():
    """The sub-satellite track is the SOM's ground track: it meets the equator at the nodes."""
    orbit = LandsatOrbit(44)
    lon, lat = orbit.subsatellite([0.0, np.pi]).T
    assert lat == pytest.approx([0.0, 0.0], abs=1e-9)
    assert (lon[0] - np.degrees(orbit.node_longitude) + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-9)
    assert np.linalg.norm(orbit.position(1.0)) == pytest.approx(6378137.0 + 705e3)


def test_local_round_trip(geometry):
    rng = np.random.default_rng(0)
    local = rng.uniform(-1, 1, (50, 2)) * geometry.half_size
    lonlat = geometry.scene.from_local(local)
    np.testing.assert_allclose(geometry.scene.to_local(lonlat[:, 0], lonlat[:, 1]), local, atol=0.02)


def test_nadir_track_and_scene_timing(geometry):
    t = np.linspace(-12.0, 12.0, 9)
    nadir = geometry.image(t, np.zeros_like(t))
    # the track bends away from its tangent at the centre (the local along-track axis) by a few
    # tens of metres at the frame ends, symmetrically
    assert np.abs(nadir[:, 0]).max() < 60.0
    np.testing.assert_allclose(nadir[:, 0], nadir[::-1, 0], atol=1.0)
    np.testing.assert_allclose(nadir[:, 1], geometry.scene.ground_speed * t, rtol=2e-3, atol=1e-3)
    assert geometry.duration == pytest.approx(25.0, abs=0.3)
    assert 6700 < geometry.scene.ground_speed < 6900


def test_time_and_angle_inverts_the_imaging(geometry):
    points = np.vstack([geometry.grid(5), [[10e3, -3e3]]])
    t, theta = geometry.time_and_angle(points)
    np.testing.assert_allclose(geometry.image(t, theta), points, atol=1e-3)
    assert np.degrees(np.abs(theta)).max() == pytest.approx(7.4, abs=0.2)  # 185 km swath from 705 km


def test_partials_structure(geometry):
    """Sec IV: mu for R and P nearly constant; for Y and RAD growing along each scan line, opposite signs."""
    grid = geometry.grid(9)
    mu = geometry.partials(grid)
    r, p, y, rad = (DEVIATIONS.index(n) for n in ("R", "P", "Y", "RAD"))
    ct_roll, at_pitch = mu[:, 0, r], mu[:, 1, p]
    assert np.ptp(ct_roll) / np.abs(ct_roll).mean() < 0.03
    assert np.ptp(at_pitch) / np.abs(at_pitch).mean() < 0.03
    # ~ the spacecraft height per radian (705 km plus the ellipsoid's drop at 37.5 N), in m/urad
    height = np.linalg.norm(geometry.scene.orbit.position(geometry.scene.centre_u)) - 6370.3e3
    centre = geometry.partials([[0.0, 0.0]])[0]
    assert abs(centre[0, r]) == pytest.approx(height * 1e-6, rel=5e-3)
    assert abs(centre[1, p]) == pytest.approx(height * 1e-6, rel=5e-3)
    x1 = grid[:, 0]
    for column, row in ((y, 1), (rad, 0)):
        values = mu[:, row, column]
        assert np.corrcoef(values, x1)[0, 1] ** 2 > 0.999  # proportional to the cross-track position
        ends = values[x1 == x1.max()], values[x1 == x1.min()]
        assert np.all(np.sign(ends[0]) == -np.sign(ends[1]))
    # at the scan ends: yaw 92.5 km x 1 urad; radial tan(theta) = 92.5 / 705
    assert np.abs(mu[:, 1, y]).max() == pytest.approx(0.0925, rel=0.01)
    assert np.abs(mu[:, 0, rad]).max() == pytest.approx(92.5 / 712.0, rel=0.02)


def _spherical_relief(geometry, point, height):
    """h tan(i), i the incidence angle on a sphere of the local radius: sin i = |p| / R sin(theta)."""
    theta = geometry.time_and_angle(point, height)[1][0]
    orbit_radius = np.linalg.norm(geometry.scene.orbit.position(geometry.scene.centre_u))
    incidence = np.arcsin(orbit_radius / 6370.3e3 * np.sin(theta))
    return height * np.tan(incidence)


def _imaged_at(geometry, point, height, delta):
    """Eq (1) the long way: where the h = 0 systematically corrected image shows `point` (height
    `height`) when the spacecraft deviates by `delta` -- Newton through the ray/ellipsoid
    intersection, no partials."""
    t, theta = geometry.time_and_angle(point, height, delta)
    return geometry.image(t, theta)


def test_partials_are_differences_of_the_geometry(geometry):
    """mu equals a one-sided difference of eq (1) with a different step (linear at this scale)."""
    point = np.array([[60e3, -40e3]])
    mu = geometry.partials(point)[0]
    base = _imaged_at(geometry, point, 0.0, np.zeros(6))[0]
    np.testing.assert_allclose(base, point[0], atol=1e-3)
    for j, step in enumerate([2.0, 2.0, 2.0, 3.0, 3.0, 3.0]):
        delta = np.zeros(6)
        delta[j] = step
        np.testing.assert_allclose((_imaged_at(geometry, point, 0.0, delta)[0] - base) / step, mu[:, j], atol=2e-3)


@pytest.mark.parametrize("height", [0.0, 500.0, 2000.0])
def test_heights_enter_the_geometry(geometry, height):
    """Displacement of a CP at height h = relief(h) + mu(h) delta, against the intersection itself
    (Newton with the deviations on the h-raised ellipsoid, then the h = 0 correction)."""
    rng = np.random.default_rng(int(height))
    points = np.array([[88e3, 60e3], [-88e3, -75e3], [10e3, 5e3], [-45e3, 80e3]])
    delta = rng.normal(0.0, [350.0, 350.0, 350.0, 550.0, 110.0, 37.0])
    truth = _imaged_at(geometry, points, height, delta) - points
    predicted = geometry.relief_displacement(points, height) + geometry.partials(points, DEVIATIONS, height) @ delta
    np.testing.assert_allclose(predicted, truth, atol=0.5)  # second order in 250 m shifts: decimetres
    flat = geometry.partials(points, DEVIATIONS) @ delta
    if height == 0.0:
        np.testing.assert_allclose(geometry.relief_displacement(points, height), 0.0)
        np.testing.assert_allclose(flat, truth, atol=0.5)
    else:  # the h = 0 model misses the relief: ~h tan(theta) across the track at the scan edge
        assert np.abs(truth - flat)[0, 0] == pytest.approx(_spherical_relief(geometry, points[:1], height), rel=0.01)


def test_relief_displacement_at_the_scan_edge(geometry):
    """The issue's numbers: 500 m at the edge shifts 72 m cross-track, 1 km twice that."""
    edge = np.array([[92e3, 0.0]])
    r500, r1000 = geometry.relief_displacement(edge, 500.0)[0], geometry.relief_displacement(edge, 1000.0)[0]
    assert r500[0] == pytest.approx(_spherical_relief(geometry, edge, 500.0), rel=0.01)
    assert r500[0] == pytest.approx(72.0, abs=1.0) and r1000[0] == pytest.approx(2 * r500[0], rel=1e-3)


def test_inertial_body_frame_mixes_pitch_and_roll():
    """The inertial body frame is yawed by the skew kappa between the orbit plane and the ground
    track: all image displacements turn by kappa, so pitch and roll mix."""
    scene = SceneFrame(5, 44, 34)
    fixed, inertial = MSSGeometry(scene), MSSGeometry(scene, body_frame="inertial")
    # kappa from spherical orbit mechanics: the Earth's turn (omega/n of the orbital rate) at
    # latitude phi, projected across an inertial heading psi with sin(psi) = cos(i) / cos(phi)
    phi = np.radians(scene.centre_lonlat[1])
    orbit = scene.orbit
    ratio = orbit.rotation_ratio
    sin_psi = np.cos(np.radians(orbit.inclination_deg)) / np.cos(phi)
    kappa = np.arctan(ratio * np.cos(phi) * np.sqrt(1 - sin_psi**2) / (1 - ratio * np.cos(phi) * sin_psi))
    assert np.degrees(kappa) == pytest.approx(3.05, abs=0.05)
    points = fixed.grid(3)
    mu_f, mu_i = fixed.partials(points), inertial.partials(points)
    turn = np.array([[np.cos(kappa), -np.sin(kappa)], [np.sin(kappa), np.cos(kappa)]])
    # every deviation's image displacement turns by kappa against the track ...
    np.testing.assert_allclose(mu_i, turn @ mu_f, atol=2e-3)
    p, r = DEVIATIONS.index("P"), DEVIATIONS.index("R")
    # ... which for the attitude pair is a mix of the Earth-fixed P and R columns
    mixed = mu_f[:, :, [p, r]] @ np.array([[np.cos(kappa), -np.sin(kappa)], [np.sin(kappa), np.cos(kappa)]])
    np.testing.assert_allclose(mu_i[:, :, [p, r]], mixed, atol=2e-3)
    assert np.abs(mu_i[:, 0, p]).min() > 0.03  # pitch now moves the image across the track
    with pytest.raises(InputError, match="body_frame"):
        MSSGeometry(scene, body_frame="orbital")


def test_bad_scene_and_points(geometry):
    with pytest.raises(InputError):
        SceneFrame(3, 44, 34)
    with pytest.raises(InputError):
        SceneFrame(5, 234, 34)
    with pytest.raises(InputError):
        SceneFrame(5, 44, 249)
    with pytest.raises(OutsideImageError, match="outside"):
        geometry.time_and_angle([[120e3, 0.0]])
    with pytest.raises(OutsideImageError, match="misses the Earth"):  # beyond the limb, ~64 deg
        geometry.image([0.0], [np.radians(70.0)])
    with pytest.raises(InputError, match="unknown deviations"):
        geometry.partials([[0.0, 0.0]], ("P", "Q"))
    with pytest.raises(InputError, match="heights"):
        geometry.partials([[0.0, 0.0]], heights=[12000.0])


def test_relief_displacement_is_h_tan_incidence_not_h_tan_theta():
    """At the scan edge: relief / h = tan(incidence from the ellipsoid normal), 12% above tan(scan angle)."""
    from gtsam_mig.geodesy.frames import ECEF, GEODETIC, intersect_ellipsoid, transform

    g = MSSGeometry()
    edge = np.array([[0.999 * g.half_size[0], 0.0]])
    relief = g.relief_displacement(edge, np.array([500.0]))[0, 0] / 500.0
    t, theta = g.time_and_angle(edge)
    position, _, c, r = g._spacecraft(t)
    look = -np.cos(theta)[:, None] * r + np.sin(theta)[:, None] * c
    lon, lat, _ = np.radians(transform(intersect_ellipsoid(position, look, np.zeros(1)), ECEF, GEODETIC)[0])
    normal = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    incidence = np.arccos(-look[0] @ normal)
    assert relief == pytest.approx(np.tan(incidence), rel=2e-3)
    assert relief / np.tan(theta[0]) == pytest.approx(1.12, abs=0.01)
