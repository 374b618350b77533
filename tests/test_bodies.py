"""Bodies from PROJ's IAU 2015 catalogue: radii, CRSs that pyproj transforms, clear refusals."""

import numpy as np
import pytest
from pyproj import Transformer

from gtsam_mig.geodesy.bodies import WGS84, body_from_radii, body_of, iau_body
from gtsam_mig.plumbing.errors import InputError


def test_mars_radii_and_lookup_by_radii():
    mars = iau_body("mars")
    assert (mars.semi_major_m, mars.semi_minor_m) == (3396190.0, 3376200.0)
    assert body_from_radii(3396190.0, 3376200.0) is mars
    assert body_of(mars.geocentric) is mars
    assert body_from_radii(6378137.0, 6356752.314245) is WGS84
    assert iau_body("Moon").semi_minor_m == 1737400.0


def test_geodetic_longitude_is_east_and_heights_are_ellipsoidal():
    mars = iau_body("Mars")
    lon, lat, h = 73.9, 18.3, 1200.0
    xyz = Transformer.from_crs(mars.geodetic, mars.geocentric, always_xy=True).transform(lon, lat, h)
    # the closed form of geodetic -> Cartesian on the ellipsoid, independent of PROJ
    a, e2 = mars.semi_major_m, mars.eccentricity_squared
    phi, lam = np.radians(lat), np.radians(lon)
    n = a / np.sqrt(1 - e2 * np.sin(phi) ** 2)
    expected = [
        (n + h) * np.cos(phi) * np.cos(lam),
        (n + h) * np.cos(phi) * np.sin(lam),
        (n * (1 - e2) + h) * np.sin(phi),
    ]
    np.testing.assert_allclose(xyz, expected, atol=1e-6)
    # the IAU ographic CRS of the same datum measures longitude westward
    lat_w, lon_w = Transformer.from_crs(mars.geodetic, "IAU_2015:49901").transform(lon, lat, h)[:2]
    assert lon_w == pytest.approx(-lon) and lat_w == pytest.approx(lat)


def test_unknown_radii_make_a_new_ellipsoid_and_bad_radii_are_refused():
    vesta = body_from_radii(286300.0, 223200.0, "Vesta-like")
    assert vesta.semi_major_m == 286300.0 and "Vesta-like" in vesta.name
    with pytest.raises(InputError, match="semi-minor"):
        body_from_radii(1.0, 2.0)
    with pytest.raises(InputError, match="no body named"):
        iau_body("Vulcan")


def test_the_body_of_a_crs_earth_datums_iau_names_and_radii():
    from pyproj import CRS

    mars = iau_body("Mars")
    assert body_of(CRS.from_epsg(26711)) is WGS84  # NAD27 / UTM 11N: Clarke 1866, still Earth
    assert body_of(CRS("IAU_2015:49900")) is mars  # the sphere's datum names Mars
    assert body_of(CRS("IAU_2015:49912")) is mars
    assert body_of(CRS("IAU_2015:30100")) is iau_body("moon")  # the Moon has only its sphere
    assert body_of(CRS.from_proj4("+proj=longlat +a=3396190 +b=3376200 +type=crs")) is mars
    vesta = CRS.from_proj4("+proj=longlat +a=286300 +b=223200 +type=crs")
    assert body_of(vesta) is body_of(vesta) and not body_of(vesta).same_as(mars)


def test_common_body_refuses_two_bodies_and_another_ellipsoid_of_the_body():
    from pyproj import CRS

    from gtsam_mig.geodesy.bodies import common_body

    mars = iau_body("Mars")
    assert common_body(mars.geodetic, CRS("IAU_2015:49912")) is mars
    assert common_body(CRS.from_epsg(26711), WGS84.geodetic) is WGS84
    with pytest.raises(InputError, match="Mars.*the Earth"):
        common_body(mars.geodetic, WGS84.geocentric)
    with pytest.raises(InputError, match="ballpark"):
        common_body(mars.geodetic, CRS("IAU_2015:49900"))


def test_planetocentric_coordinates_of_the_point_itself():
    from pyproj import CRS

    mars = iau_body("Mars")
    to_xyz = Transformer.from_crs(mars.geodetic, mars.geocentric, always_xy=True)
    on_surface = np.array(to_xyz.transform(73.9, 18.3, 0.0))
    lon, lat, radius = mars.planetocentric(on_surface)
    # on the ellipsoid PROJ's ocentric CRS (the footprint's planetocentric latitude) agrees
    # (its spherical coordinate system stays latitude first even with always_xy)
    ocentric = Transformer.from_crs(mars.geodetic, CRS("IAU_2015:49902"), always_xy=True).transform(73.9, 18.3)[::-1]
    assert (lon, lat) == (pytest.approx(ocentric[0], abs=1e-12), pytest.approx(ocentric[1], abs=1e-12))
    assert radius == pytest.approx(np.linalg.norm(on_surface))
    assert lat < 18.3  # planetocentric latitude is closer to the equator than planetographic
    # 2 km up the point's own planetocentric latitude moves towards the geodetic one
    above = np.array(to_xyz.transform(73.9, 18.3, 2000.0))
    assert ocentric[1] < mars.planetocentric(above)[1] < 18.3
    points = np.array([on_surface, above, -above])
    np.testing.assert_allclose(mars.from_planetocentric(mars.planetocentric(points)), points, atol=1e-8)
    assert mars.planetocentric(-above, east_360=True)[0] == pytest.approx(73.9 + 180.0)


def test_geographic_2d_is_longitude_east_latitude():
    from pyproj import CRS

    mars = iau_body("Mars")
    assert [a.name for a in mars.geographic_2d.axis_info] == ["Longitude", "Latitude"]
    assert WGS84.geographic_2d == CRS.from_epsg(4326)
    lon, lat, h = Transformer.from_crs(mars.geographic_2d, mars.geodetic, always_xy=True).transform(73.9, 18.3, 5.0)
    assert (lon, lat, h) == (pytest.approx(73.9), pytest.approx(18.3), pytest.approx(5.0))
