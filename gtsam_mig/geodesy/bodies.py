"""The bodies ground points live on: Earth's WGS84 and the IAU 2015 planets and moons, through pyproj.

A :class:`Body` is an ellipsoid with its two 3D coordinate reference systems, both from pyproj:

* :attr:`Body.geocentric`: body-fixed Cartesian X, Y, Z in metres (ECEF on Earth; IAU_MARS on
  Mars, the frame usgscsm and ISIS give ground points in);
* :attr:`Body.geodetic`: longitude (degrees, positive east), planetographic (geodetic)
  latitude (degrees) and the height above the ellipsoid (m), in the ``always_xy`` order the
  package uses on Earth.

On Earth these are EPSG:4978 and EPSG:4979. For the other bodies PROJ's IAU_2015 authority
supplies the datum (its radii, e.g. Mars 3396.19 / 3376.2 km) but no geocentric CRS and an
ographic CRS whose longitude grows westward for prograde bodies (IAU convention); the CRSs here
are built on that same datum with a Cartesian and an east-positive 3D ellipsoidal coordinate
system, so pyproj transforms between them and any IAU_2015 CRS of the body.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

from pyproj import CRS
from pyproj.crs import GeocentricCRS, GeographicCRS
from pyproj.crs.coordinate_system import Ellipsoidal3DCS
from pyproj.crs.enums import Ellipsoidal3DCSAxis
from pyproj.database import query_crs_info
from pyproj.enums import PJType

from gtsam_mig.plumbing.errors import InputError

#: How close (m) an ellipsoid's semi-axes must come to a catalogued body's to be taken as it.
RADIUS_MATCH_M = 1.0


@dataclass(frozen=True, eq=False)
class Body:
    """An ellipsoidal body and its body-fixed Cartesian and geodetic 3D CRSs.

    Attributes
    ----------
    name : str
        The datum's name as pyproj gives it ("World Geodetic System 1984", "Mars (2015)").
    geocentric : CRS
        Body-fixed Cartesian X, Y, Z (m).
    geodetic : CRS
        Longitude east, geodetic latitude (degrees), ellipsoidal height (m).
    """

    name: str
    geocentric: CRS
    geodetic: CRS

    @property
    def semi_major_m(self) -> float:
        """a, the equatorial radius (m)."""
        return float(self.geodetic.ellipsoid.semi_major_metre)

    @property
    def semi_minor_m(self) -> float:
        """b, the polar radius (m)."""
        return float(self.geodetic.ellipsoid.semi_minor_metre)

    @property
    def eccentricity_squared(self) -> float:
        """e^2 = 1 - b^2 / a^2."""
        return 1.0 - (self.semi_minor_m / self.semi_major_m) ** 2

    @property
    def is_earth(self) -> bool:
        return self.geodetic.ellipsoid.name == "WGS 84" or "Earth" in self.name

    def __repr__(self) -> str:
        return f"Body({self.name!r}, a={self.semi_major_m:.1f} m, b={self.semi_minor_m:.1f} m)"


def _on_datum(datum_crs: CRS) -> Body:
    """The body whose datum is `datum_crs`'s, with the package's two CRSs built on it."""
    datum = datum_crs.datum
    geodetic = GeographicCRS(
        name=f"{datum.name} / geodetic, longitude east, ellipsoidal height",
        datum=datum,
        ellipsoidal_cs=Ellipsoidal3DCS(axis=Ellipsoidal3DCSAxis.LONGITUDE_LATITUDE_HEIGHT),
    )
    geocentric = GeocentricCRS(name=f"{datum.name} / body-fixed Cartesian", datum=datum)
    return Body(datum.name, geocentric, geodetic)


#: Earth: WGS84 ECEF (EPSG:4978) and geographic 3D (EPSG:4979).
WGS84 = Body("World Geodetic System 1984", CRS.from_epsg(4978), CRS.from_epsg(4979))


def iau_body(name: str) -> Body:
    """The IAU 2015 body called `name` ("Mars", "Moon", "Mercury", "Europa", ...; case-insensitive).

    Raises
    ------
    InputError
        When PROJ's IAU_2015 catalogue has no body of that name.
    """
    body = _iau_body(name.strip().lower())
    if body is None:
        raise InputError(f"no body named {name!r} in PROJ's IAU_2015 catalogue")
    return body


@cache
def _iau_body(wanted: str) -> Body | None:
    """One Body object per catalogued body, so that `is` compares bodies."""
    for info in _iau_catalogue():
        if info.name.split(" (2015)")[0].lower() == wanted:
            return _on_datum(CRS.from_authority(info.auth_name, info.code))
    return None


def body_from_radii(semi_major_m: float, semi_minor_m: float, name: str | None = None) -> Body:
    """The body with these semi-axes (m): WGS84, an IAU 2015 body, or a new ellipsoid.

    A catalogued body is preferred when both axes agree within :data:`RADIUS_MATCH_M` (and its
    name, when `name` is given, matches), so the CRSs carry its datum; otherwise the ellipsoid
    is taken as given (a CSM ISD's radii, say) under `name`.

    Raises
    ------
    InputError
        For non-positive or non-finite radii, or a polar radius larger than the equatorial one.
    """
    a, b = float(semi_major_m), float(semi_minor_m)
    if not (0.0 < b <= a < float("inf")):
        raise InputError(f"body radii must satisfy 0 < semi-minor <= semi-major, got a={a} m, b={b} m")
    if abs(a - WGS84.semi_major_m) < RADIUS_MATCH_M and abs(b - WGS84.semi_minor_m) < RADIUS_MATCH_M:
        return WGS84
    for info in _iau_catalogue():
        body_name = info.name.split(" (2015)")[0]
        if name is not None and body_name.lower() != name.strip().lower():
            continue
        ellipsoid = CRS.from_authority(info.auth_name, info.code).ellipsoid
        if (
            abs(ellipsoid.semi_major_metre - a) < RADIUS_MATCH_M
            and abs(ellipsoid.semi_minor_metre - b) < RADIUS_MATCH_M
        ):
            return iau_body(body_name)
    label = name or "body"
    custom = CRS.from_proj4(f"+proj=longlat +a={a!r} +b={b!r} +no_defs +type=crs")
    built = _on_datum(custom)
    return Body(f"{label} (a={a:.1f} m, b={b:.1f} m)", built.geocentric, built.geodetic)


def body_of(crs: CRS) -> Body:
    """The body a CRS's coordinates are on, found from its ellipsoid."""
    ellipsoid = crs.ellipsoid
    if ellipsoid is None:
        raise InputError(f"the CRS {crs.name!r} has no ellipsoid, so its body is unknown")
    return body_from_radii(ellipsoid.semi_major_metre, ellipsoid.semi_minor_metre)


@cache
def _iau_catalogue() -> tuple:
    """PROJ's IAU_2015 geographic CRSs of the triaxial-free bodies: ographic ellipsoids, then spheres.

    The ographic entry of a body carries its ellipsoid; spherical bodies (the Moon) have only the
    "- Sphere / Ocentric" entry.
    """
    infos = [i for i in query_crs_info(auth_name="IAU_2015", pj_types=PJType.GEOGRAPHIC_2D_CRS) if not i.deprecated]
    ographic = [i for i in infos if i.name.endswith("/ Ographic")]
    named = {i.name.split(" (2015)")[0] for i in ographic}
    spheres = [i for i in infos if i.name.endswith("- Sphere / Ocentric") and i.name.split(" (2015)")[0] not in named]
    return tuple(ographic + spheres)
