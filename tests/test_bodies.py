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
