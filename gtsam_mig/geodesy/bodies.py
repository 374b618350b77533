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

Which body a CRS is on (:func:`body_of`): every terrestrial datum is Earth (PROJ relates them by
its datum transformations, and the package's Earth frames are WGS84's); an IAU_2015 CRS is on the
body its datum names; any other ellipsoid is a body of its own radii. :func:`common_body` refuses
a pair of CRSs on two bodies, or a CRS of a body on another ellipsoid than the body's (the IAU
spheres): PROJ relates those only by a "ballpark" offset that keeps the latitude's number, an
error of up to ~12 km on Mars.

ISIS reports planetocentric latitude, longitude positive east and the radius
(:meth:`Body.planetocentric`); the geodetic CRS here is planetographic with ellipsoidal height.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache, cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS
from pyproj.crs import GeocentricCRS, GeographicCRS
from pyproj.crs.coordinate_system import Ellipsoidal2DCS, Ellipsoidal3DCS
from pyproj.crs.enums import Ellipsoidal2DCSAxis, Ellipsoidal3DCSAxis
from pyproj.database import query_crs_info
from pyproj.enums import PJType

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.validation import finite_array

#: How close (m) an ellipsoid's semi-axes must come to a catalogued body's to be taken as it.
RADIUS_MATCH_M = 1.0
#: An ellipsoid whose semi-major axis is within 1% of this (m) is Earth's: PROJ's own rule for
#: naming the body of an ellipsoid that names none (Ellipsoid::guessBodyName).
EARTH_MEAN_RADIUS_M = 6375000.0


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

    @cached_property
    def geographic_2d(self) -> CRS:
        """Longitude east, geodetic latitude (degrees) without height: EPSG:4326 on Earth."""
        if self is WGS84:
            return CRS.from_epsg(4326)
        return _plain(
            GeographicCRS(
                name=f"{self.geodetic.datum.name} / geodetic, longitude east",
                datum=self.geodetic.datum,
                ellipsoidal_cs=Ellipsoidal2DCS(axis=Ellipsoidal2DCSAxis.LONGITUDE_LATITUDE),
            )
        )

    @property
    def is_earth(self) -> bool:
        return self.geodetic.ellipsoid.name == "WGS 84" or "Earth" in self.name

    @property
    def label(self) -> str:
        """The body in a sentence: "the Earth", "Mars", "Moon - Sphere"."""
        return "the Earth" if self.is_earth else self.name.replace(" (2015)", "")

    def same_as(self, other: Body) -> bool:
        """Whether `other` is this body: the same object, or both Earth, or the same radii."""
        return (
            self is other
            or (self.is_earth and other.is_earth)
            or (
                abs(self.semi_major_m - other.semi_major_m) < RADIUS_MATCH_M
                and abs(self.semi_minor_m - other.semi_minor_m) < RADIUS_MATCH_M
            )
        )

    def planetocentric(self, xyz: ArrayLike, east_360: bool = False) -> NDArray[np.float64]:
        """Body-fixed X, Y, Z (3,) or (m, 3) -> longitude east, planetocentric latitude (degrees),
        radius (m): ISIS's "universal ground" coordinates of the point itself.

        The spherical coordinates of the vector, lat = atan2(Z, sqrt(X^2 + Y^2)), lon = atan2(Y, X),
        r = |X|. Written here because PROJ's ocentric CRSs (IAU_2015:49902) give the
        planetocentric latitude of the point's *footprint* on the ellipsoid (with ellipsoidal
        height), which differs from the point's by ~h e^2 sin(2 lat) / (2 R) (~10 m at 1 km on Mars).
        `east_360` gives longitudes in [0, 360) as ISIS prints them; otherwise (-180, 180].
        """
        array = np.asarray(xyz, dtype=float)
        points = finite_array(np.atleast_2d(array), (None, 3), "body-fixed points")
        x, y, z = points.T
        lon = np.degrees(np.arctan2(y, x))
        if east_360:
            lon = np.mod(lon, 360.0)
        out = np.column_stack([lon, np.degrees(np.arctan2(z, np.hypot(x, y))), np.linalg.norm(points, axis=1)])
        return out[0] if array.ndim == 1 else out

    def from_planetocentric(self, lonlatr: ArrayLike) -> NDArray[np.float64]:
        """Longitude east, planetocentric latitude (degrees), radius (m) -> body-fixed X, Y, Z (the
        inverse of :meth:`planetocentric`)."""
        array = np.asarray(lonlatr, dtype=float)
        points = finite_array(np.atleast_2d(array), (None, 3), "planetocentric points")
        lon, lat, radius = np.radians(points[:, 0]), np.radians(points[:, 1]), points[:, 2]
        out = radius[:, None] * np.column_stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
        return out[0] if array.ndim == 1 else out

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
    return Body(datum.name, _plain(geocentric), _plain(geodetic))


def _plain(crs: CRS) -> CRS:
    """`crs` as a plain pyproj CRS: pyproj 3.7's subclasses fail in ``to_2d`` (their JSON round trip)."""
    return CRS.from_wkt(crs.to_wkt())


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
    return _custom_body(a, b, name or "body")


@cache
def _custom_body(a: float, b: float, label: str) -> Body:
    """One Body object per uncatalogued ellipsoid (and name), so that repeated look-ups agree."""
    custom = CRS.from_proj4(f"+proj=longlat +a={a!r} +b={b!r} +no_defs +type=crs")
    built = _on_datum(custom)
    return Body(f"{label} (a={a:.1f} m, b={b:.1f} m)", built.geocentric, built.geodetic)


def body_of(crs: CRS) -> Body:
    """The body a CRS's coordinates are on (module docstring): Earth (:data:`WGS84`) for every
    terrestrial ellipsoid, the IAU_2015 body a datum names, else the body of the CRS's radii.

    Raises
    ------
    InputError
        For a CRS without an ellipsoid (an engineering or vertical CRS).
    """
    ellipsoid = crs.ellipsoid
    if ellipsoid is None:
        raise InputError(f"the CRS {crs.name!r} has no ellipsoid, so its body is unknown")
    a, b = ellipsoid.semi_major_metre, ellipsoid.semi_minor_metre
    if abs(a - EARTH_MEAN_RADIUS_M) < 0.01 * EARTH_MEAN_RADIUS_M:
        return WGS84
    named = ellipsoid.name.split(" (2015)")
    if len(named) == 2:
        catalogued = _iau_body(named[0].lower())
        if catalogued is not None:
            return catalogued
    return body_from_radii(a, b)


def common_body(source: CRS, target: CRS) -> Body:
    """The body both CRSs are on, for a transformation between them (module docstring).

    Raises
    ------
    InputError
        When they are on two bodies, or a non-Earth CRS is on another ellipsoid than its body's.
    """
    body, other = body_of(source), body_of(target)
    if not body.same_as(other):
        raise InputError(
            f"{source.name!r} is on {body.label} and {target.name!r} on {other.label}: coordinates of one body "
            "cannot be converted to another's (give every point, sensor and frame on the same body)"
        )
    if not body.is_earth:
        for crs in (source, target):
            a, b = crs.ellipsoid.semi_major_metre, crs.ellipsoid.semi_minor_metre
            if abs(a - body.semi_major_m) >= RADIUS_MATCH_M or abs(b - body.semi_minor_m) >= RADIUS_MATCH_M:
                raise InputError(
                    f"{crs.name!r} is on {body.label} but on the ellipsoid a={a:.1f} m, b={b:.1f} m, not the body's "
                    f"(a={body.semi_major_m:.1f} m, b={body.semi_minor_m:.1f} m): PROJ would relate the two only by a "
                    "ballpark offset that keeps the latitude's number; give coordinates in the body's own CRSs "
                    "(Body.geodetic, Body.geocentric; Body.planetocentric for planetocentric latitude)"
                )
    return body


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
