"""Coordinate frames, all through pyproj: geodetic, ECEF, UTM and a local topocentric ENU frame.

MIG is solved in a :class:`LocalFrame`: East-North-Up metres about a reference point, where the
unknown is well scaled and "horizontal" and "vertical" mean what CE90 and LE90 need. Sensor
models keep their own ground frame (UTM for the reference testbed, ECEF for a physical
pushbroom model, geodetic for RPC); the frame converts points and supplies the Jacobian that
carries ground partials and covariances between the two.

Conventions
-----------
* Every CRS is three-dimensional; the third coordinate of a geographic or projected CRS is the
  height above the WGS84 ellipsoid in metres (:func:`as_3d_crs` promotes a 2D CRS).
* Geographic coordinates are in the pyproj ``always_xy`` order everywhere: longitude, latitude
  (degrees), then height, as the sensors take them and results report them
  (:attr:`~gtsam_mig.estimation.mig.GeopositionResult.point_geodetic`, :meth:`LocalFrame.to_geodetic`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer
from pyproj.enums import TransformDirection

from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError, OutsideImageError, ShapeError
from gtsam_mig.plumbing.validation import finite_array

#: WGS84 geocentric (ECEF) X, Y, Z in metres.
ECEF = CRS.from_epsg(4978)
#: WGS84 geographic 3D: longitude, latitude (degrees), ellipsoidal height (m), always_xy order.
GEODETIC = CRS.from_epsg(4979)
#: The WGS84 ellipsoid's semi-axes (m) and first eccentricity squared, as pyproj defines them.
WGS84_A: float = GEODETIC.ellipsoid.semi_major_metre
WGS84_B: float = GEODETIC.ellipsoid.semi_minor_metre
WGS84_E2 = 1.0 - (WGS84_B / WGS84_A) ** 2

#: Step (m) of the central differences that give frame Jacobians. pyproj's round trips are
#: good to ~1e-8 m, so the rounding error of the quotient is ~1e-9 relative; the truncation error
#: of the map projections' third derivatives (~1/R^2) is ~1e-13. PROJ exposes no Jacobian of a
#: general conversion, hence the differences.
JACOBIAN_STEP_M = 10.0


def as_3d_crs(crs: CRS | str | int) -> CRS:
    """Return `crs` as a pyproj CRS with an ellipsoidal-height third axis.

    Raises
    ------
    InputError
        When pyproj does not understand `crs`.
    """
    try:
        parsed = CRS.from_user_input(crs)
    except Exception as exc:  # pyproj raises CRSError, a subclass of its own exception tree
        raise InputError(f"unknown coordinate reference system {crs!r}: {exc}") from exc
    if parsed.is_geocentric:
        return parsed
    return parsed if len(parsed.axis_info) == 3 else parsed.to_3d()


def crs_label(crs: CRS) -> str:
    """A short user-input string for `crs` that :func:`as_3d_crs` reads back (e.g. "EPSG:32611")."""
    authority = crs.to_authority() or (None if crs.is_geocentric else crs.to_2d().to_authority())
    return f"{authority[0]}:{authority[1]}" if authority else crs.to_wkt()


def utm_crs(zone: int, north: bool = True) -> CRS:
    """WGS84 / UTM `zone` (north or south) with ellipsoidal height, e.g. EPSG:32611 for 11N."""
    if not 1 <= int(zone) <= 60:
        raise InputError(f"UTM zone must be 1..60, got {zone}")
    return as_3d_crs((32600 if north else 32700) + int(zone))


def utm_crs_for(longitude: float, latitude: float) -> CRS:
    """The WGS84 UTM CRS (3D) of the zone holding (`longitude`, `latitude`) in degrees."""
    zone = int(np.floor((longitude + 180.0) / 6.0)) % 60 + 1
    return utm_crs(zone, north=latitude >= 0.0)


# Transformers by the identity of their CRS pair. CRS equality and hashing go through WKT and
# cost ~15 us, more than a transform; the entries keep their CRS alive, so ids are not reused.
_TRANSFORMERS: dict[tuple[int, int], tuple[CRS, CRS, Transformer | None]] = {}
_MAX_TRANSFORMERS = 256


def _transformer(source: CRS, target: CRS) -> Transformer | None:
    """The always_xy transformer from `source` to `target`, or None when they are the same CRS."""
    entry = _TRANSFORMERS.get((id(source), id(target)))
    if entry is None:
        if len(_TRANSFORMERS) >= _MAX_TRANSFORMERS:
            _TRANSFORMERS.clear()
        operation = None if source == target else Transformer.from_crs(source, target, always_xy=True)
        entry = _TRANSFORMERS[(id(source), id(target))] = (source, target, operation)
    return entry[2]


def _as_points(points: ArrayLike, name: str) -> tuple[NDArray[np.float64], bool]:
    array = np.asarray(points, dtype=float)
    single = array.ndim == 1
    array = finite_array(array.reshape(1, -1) if single else array, (None, 3), name)
    return array, single


def _apply(operation: Transformer | None, array: NDArray[np.float64], inverse: bool = False) -> NDArray[np.float64]:
    """Run `operation` on validated (m, 3) points (None: identity)."""
    if operation is None:
        return array.copy()
    out = np.empty_like(array)
    direction = TransformDirection.INVERSE if inverse else TransformDirection.FORWARD
    out[:, 0], out[:, 1], out[:, 2] = operation.transform(array[:, 0], array[:, 1], array[:, 2], direction=direction)
    return out


def _finite_output(out: NDArray[np.float64], target: CRS) -> NDArray[np.float64]:
    if not np.all(np.isfinite(out)):
        raise InputError(f"points fall outside the domain of {target.name}")
    return out


def transform(points: ArrayLike, source: CRS, target: CRS) -> NDArray[np.float64]:
    """Transform (3,) or (m, 3) `points` from `source` to `target` (both 3D CRS)."""
    array, single = _as_points(points, "points")
    out = _finite_output(_apply(_transformer(source, target), array), target)
    return out[0] if single else out


class LocalFrame:
    """A local topocentric East-North-Up frame (metres) about an origin on or near the ground.

    The conversion ECEF <-> ENU is PROJ's ``+proj=topocentric`` on the WGS84 ellipsoid.

    Parameters
    ----------
    origin_ecef : array_like, shape (3,)
        The origin in ECEF metres.

    Examples
    --------
    >>> frame = LocalFrame.at([455000.0, 3984000.0, 1700.0], utm_crs(11))
    >>> np.round(frame.from_crs([455001.0, 3984000.0, 1700.0], utm_crs(11)), 4)
    array([1.0006, 0.0051, 0.    ])
    """

    def __init__(self, origin_ecef: ArrayLike):
        self.origin_ecef = finite_array(origin_ecef, (3,), "origin_ecef")
        lon, lat, h = (float(v) for v in transform(self.origin_ecef, ECEF, GEODETIC))
        self.origin_lonlath = np.array([lon, lat, h])
        self._topocentric = Transformer.from_pipeline(
            f"+proj=topocentric +ellps=WGS84 +lon_0={lon!r} +lat_0={lat!r} +h_0={h!r}"
        )

    @classmethod
    def at(cls, point: ArrayLike, crs: CRS) -> LocalFrame:
        """The ENU frame whose origin is `point`, given in `crs`."""
        return cls(transform(point, as_3d_crs(crs), ECEF))

    def __repr__(self) -> str:
        lon, lat, h = self.origin_lonlath
        return f"LocalFrame(lat={lat:.9f}, lon={lon:.9f}, h={h:.4f})"

    def from_ecef(self, xyz: ArrayLike) -> NDArray[np.float64]:
        """ECEF (3,) or (m, 3) -> ENU."""
        array, single = _as_points(xyz, "ECEF points")
        out = _apply(self._topocentric, array)
        return out[0] if single else out

    def to_ecef(self, enu: ArrayLike) -> NDArray[np.float64]:
        """ENU (3,) or (m, 3) -> ECEF."""
        array, single = _as_points(enu, "ENU points")
        out = _apply(self._topocentric, array, inverse=True)
        return out[0] if single else out

    def from_crs(self, points: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """Points in `crs` -> ENU."""
        return self.from_ecef(transform(points, crs, ECEF))

    def _to_crs(self, enu: NDArray[np.float64], crs: CRS) -> NDArray[np.float64]:
        ecef = _apply(self._topocentric, enu, inverse=True)
        return _finite_output(_apply(_transformer(ECEF, crs), ecef), crs)

    def to_crs(self, enu: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """ENU (3,) or (m, 3) -> points in `crs`."""
        array, single = _as_points(enu, "ENU points")
        out = self._to_crs(array, crs)
        return out[0] if single else out

    def to_geodetic(self, enu: ArrayLike) -> NDArray[np.float64]:
        """ENU -> longitude, latitude (degrees), ellipsoidal height (m), in that order (always_xy)."""
        return self.to_crs(enu, GEODETIC)

    def point_and_jacobian(self, enu: ArrayLike, crs: CRS) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The point (3,) `enu` in `crs`, and d(coordinates in `crs`) / d(ENU) there (3, 3).

        Central differences through pyproj with :data:`JACOBIAN_STEP_M` (see there); the point and
        its six probes go through pyproj in one call.
        """
        array, _ = _as_points(enu, "ENU point")
        if len(array) != 1:
            raise ShapeError("point_and_jacobian takes one point")
        steps = JACOBIAN_STEP_M * np.eye(3)
        mapped = self._to_crs(np.concatenate([array, array + steps, array - steps]), crs)
        return mapped[0], (mapped[1:4] - mapped[4:7]).T / (2 * JACOBIAN_STEP_M)

    def jacobian_to_crs(self, enu: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """d(coordinates in `crs`) / d(ENU) at `enu`, shape (3, 3) (or (m, 3, 3)); see :meth:`point_and_jacobian`."""
        array, single = _as_points(enu, "ENU points")
        steps = JACOBIAN_STEP_M * np.eye(3)
        probes = np.concatenate([array[:, None, :] + steps, array[:, None, :] - steps], axis=1)
        mapped = self._to_crs(probes.reshape(-1, 3), crs).reshape(len(array), 6, 3)
        jacobian = (mapped[:, :3, :] - mapped[:, 3:, :]).transpose(0, 2, 1) / (2 * JACOBIAN_STEP_M)
        return jacobian[0] if single else jacobian

    def covariance_to_crs(self, covariance_enu: ArrayLike, enu: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """Propagate a 3x3 ENU covariance at `enu` into `crs`: J C J^T."""
        jacobian = self.jacobian_to_crs(enu, crs)
        return jacobian @ np.asarray(covariance_enu, dtype=float) @ jacobian.T


def intersect_ellipsoid(origin: NDArray[np.float64], direction: NDArray[np.float64], height: ArrayLike) -> NDArray[np.float64]:
    """First intersection of ECEF rays (origins and directions, (m, 3)) with the WGS84 ellipsoid
    raised by `height` (an approximation of the surface at ellipsoidal height h: exact on the
    axes, within centimetres over an image). The quadratic is solved in closed form because PROJ
    has no ray intersection. `height` is one number or one per ray, (m,).

    Raises
    ------
    OutsideImageError
        When a ray misses the raised ellipsoid, or meets it only behind its origin.
    """
    h = np.asarray(height, dtype=float)
    scale = 1.0 / (np.array([WGS84_A, WGS84_A, WGS84_B]) + (h[:, None] if h.ndim else h))
    o, d = origin * scale, direction * scale
    a, b, c = np.sum(d * d, axis=1), 2 * np.sum(o * d, axis=1), np.sum(o * o, axis=1) - 1
    disc = b * b - 4 * a * c
    if np.any(disc < 0):
        raise OutsideImageError("the line of sight misses the Earth")
    s = (-b - np.sqrt(disc)) / (2 * a)
    if np.any(s < 0):  # the line meets the ellipsoid, the ray does not: it points away
        raise OutsideImageError("the line of sight points away from the Earth")
    return origin + s[:, None] * direction


class LocalFrames:
    """Many East-North-Up frames at once, one per ground point, for vectorised estimators.

    Each frame is the :class:`LocalFrame` at its origin: PROJ's ``+proj=topocentric`` is the
    rotation ENU = R (X - X0) about the origin X0 that PROJ recomputes from the origin's
    geodetic coordinates; here R and X0 are arrays (the geodetic coordinates still come from
    pyproj), so a million frames cost two pyproj calls, not a million transformer objects.

    Parameters
    ----------
    origins_ecef : (N, 3)
        The origins in ECEF metres.
    """

    def __init__(self, origins_ecef: ArrayLike):
        origins = finite_array(origins_ecef, (None, 3), "frame origins (ECEF)")
        self.origin_lonlath = transform(origins, ECEF, GEODETIC) if len(origins) else np.empty((0, 3))
        self.origin_ecef = _geodetic_to_ecef(self.origin_lonlath)
        lon, lat = np.radians(self.origin_lonlath[:, 0]), np.radians(self.origin_lonlath[:, 1])
        self.rotation = _enu_rotation(lon, lat)

    @classmethod
    def at(cls, points: ArrayLike, crs: CRS) -> LocalFrames:
        """The frames whose origins are `points` (N, 3), given in `crs`."""
        crs = as_3d_crs(crs)
        return cls(_geodetic_to_ecef(finite_array(points, (None, 3), "points")) if crs == GEODETIC
                   else transform(points, crs, ECEF))

    def __len__(self) -> int:
        return len(self.origin_ecef)

    def to_ecef(self, enu: NDArray[np.float64], frame: NDArray[np.intp] | None = None) -> NDArray[np.float64]:
        """ENU points (m, 3), point k in frame ``frame[k]`` (default: frame k) -> ECEF."""
        chosen = slice(None) if frame is None else frame
        return self.origin_ecef[chosen] + np.einsum("mji,mj->mi", self.rotation[chosen], enu)

    def from_ecef(self, ecef: NDArray[np.float64], frame: NDArray[np.intp] | None = None) -> NDArray[np.float64]:
        """ECEF points (m, 3) -> ENU of frame ``frame[k]`` (default: frame k)."""
        chosen = slice(None) if frame is None else frame
        return np.einsum("mij,mj->mi", self.rotation[chosen], ecef - self.origin_ecef[chosen])

    def to_crs(self, enu: NDArray[np.float64], crs: CRS, frame: NDArray[np.intp] | None = None) -> NDArray[np.float64]:
        """ENU points (m, 3) -> `crs`."""
        return transform(self.to_ecef(enu, frame), ECEF, crs)

    def from_crs(self, points: NDArray[np.float64], crs: CRS, frame: NDArray[np.intp] | None = None) -> NDArray[np.float64]:
        """Points (m, 3) in `crs` -> ENU."""
        if compiled.enabled() and crs == GEODETIC:
            points = finite_array(points, (None, 3), "points")
            chosen = np.arange(len(points)) if frame is None else np.asarray(frame, dtype=np.intp)
            return _geodetic_to_enu(points, self.origin_ecef, self.rotation, chosen)
        return self.from_ecef(transform(points, crs, ECEF), frame)

    def point_and_jacobian(
        self, enu: NDArray[np.float64], crs: CRS, frame: NDArray[np.intp] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The points (m, 3) in `crs` and d(coordinates in `crs`)/d(ENU) there, (m, 3, 3).

        Closed form for geodetic (longitude, latitude in degrees, height) and ECEF coordinates,
        d(lon, lat, h)/dX = [e'/((N + h) cos(lat)), n'/(M + h), u'] (radians to degrees) with N, M
        the prime-vertical and meridian radii of curvature; for any other CRS the central
        differences of :meth:`LocalFrame.point_and_jacobian`.
        """
        chosen = slice(None) if frame is None else frame
        ecef = self.to_ecef(enu, frame)
        to_enu = self.rotation[chosen]  # d(ENU)/d(ECEF); its transpose is d(ECEF)/d(ENU)
        if crs == ECEF:
            return ecef, np.swapaxes(to_enu, 1, 2).copy()
        points = transform(ecef, ECEF, crs)
        if crs == GEODETIC and compiled.enabled():
            return points, _geodetic_jacobian(points, to_enu)
        if crs == GEODETIC:
            lon, lat, h = np.radians(points[:, 0]), np.radians(points[:, 1]), points[:, 2]
            w2 = 1.0 - WGS84_E2 * np.sin(lat) ** 2
            prime = WGS84_A / np.sqrt(w2)
            meridian = WGS84_A * (1.0 - WGS84_E2) / w2**1.5
            per_ecef = _enu_rotation(lon, lat)  # the point's own east, north, up rows, scaled:
            per_ecef[:, 0] *= np.degrees(1.0 / ((prime + h) * np.cos(lat)))[:, None]
            per_ecef[:, 1] *= np.degrees(1.0 / (meridian + h))[:, None]
            return points, per_ecef @ np.swapaxes(to_enu, 1, 2)
        steps = JACOBIAN_STEP_M * np.eye(3)
        probes = np.concatenate([enu[:, None, :] + steps, enu[:, None, :] - steps], axis=1)
        repeated = np.repeat(np.arange(len(enu)) if frame is None else np.asarray(frame), 6)
        mapped = self.to_crs(probes.reshape(-1, 3), crs, repeated).reshape(len(enu), 6, 3)
        return points, (mapped[:, :3, :] - mapped[:, 3:, :]).transpose(0, 2, 1) / (2 * JACOBIAN_STEP_M)


def _geodetic_to_ecef(lonlath: NDArray[np.float64]) -> NDArray[np.float64]:
    """WGS84 longitude, latitude, height (m, 3) -> ECEF: the compiled closed form of
    :func:`_geodetic_to_enu` where numba is on, pyproj otherwise."""
    if not len(lonlath):
        return np.empty((0, 3))
    if compiled.enabled():
        return _geodetic_to_enu(lonlath, np.zeros((1, 3)), np.eye(3)[None], np.zeros(len(lonlath), dtype=np.intp))
    return transform(lonlath, GEODETIC, ECEF)


@compiled.jit
def _geodetic_to_enu(lonlath, origin_ecef, rotation, frame):
    """:meth:`LocalFrames.from_crs` of WGS84 longitude, latitude, height in one compiled loop.

    Geodetic to ECEF is the closed form PROJ's ``cart`` evaluates, X = (N + h) cos(lat)
    cos(lon), Y = (N + h) cos(lat) sin(lon), Z = (N (1 - e^2) + h) sin(lat) with N the
    prime-vertical radius (hand-written only to fuse it with the rotation: it agrees with
    pyproj to rounding, tests/test_batch_compiled.py), then ENU = R (X - X0).
    """
    n = len(lonlath)
    out = np.empty((n, 3))
    for k in range(n):
        lon, lat, h = np.radians(lonlath[k, 0]), np.radians(lonlath[k, 1]), lonlath[k, 2]
        sp, cp = np.sin(lat), np.cos(lat)
        prime = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sp * sp)
        f = frame[k]
        dx = (prime + h) * cp * np.cos(lon) - origin_ecef[f, 0]
        dy = (prime + h) * cp * np.sin(lon) - origin_ecef[f, 1]
        dz = (prime * (1.0 - WGS84_E2) + h) * sp - origin_ecef[f, 2]
        for i in range(3):
            out[k, i] = rotation[f, i, 0] * dx + rotation[f, i, 1] * dy + rotation[f, i, 2] * dz
    return out


@compiled.jit
def _geodetic_jacobian(lonlath, to_enu):
    """:meth:`LocalFrames.point_and_jacobian`'s closed form for geodetic coordinates in one
    compiled loop: d(lon, lat, h)/d(ENU) = diag(scales) R(point) R(frame)'."""
    n = len(lonlath)
    out = np.empty((n, 3, 3))
    point = np.empty((3, 3))
    for k in range(n):
        lon, lat, h = np.radians(lonlath[k, 0]), np.radians(lonlath[k, 1]), lonlath[k, 2]
        sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
        w2 = 1.0 - WGS84_E2 * sp * sp
        prime = WGS84_A / np.sqrt(w2)
        meridian = WGS84_A * (1.0 - WGS84_E2) / w2**1.5
        east, north = np.degrees(1.0 / ((prime + h) * cp)), np.degrees(1.0 / (meridian + h))
        point[0, 0], point[0, 1], point[0, 2] = -sl * east, cl * east, 0.0
        point[1, 0], point[1, 1], point[1, 2] = -sp * cl * north, -sp * sl * north, cp * north
        point[2, 0], point[2, 1], point[2, 2] = cp * cl, cp * sl, sp
        frame = to_enu[k]
        for i in range(3):
            for j in range(3):
                out[k, i, j] = point[i, 0] * frame[j, 0] + point[i, 1] * frame[j, 1] + point[i, 2] * frame[j, 2]
    return out


def _enu_rotation(lon: NDArray[np.float64], lat: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows east, north, up (in ECEF) at geodetic `lon`, `lat` (radians): (N, 3, 3)."""
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    rows = np.empty((len(lon), 3, 3))
    rows[:, 0, 0], rows[:, 0, 1], rows[:, 0, 2] = -sl, cl, 0.0
    rows[:, 1, 0], rows[:, 1, 1], rows[:, 1, 2] = -sp * cl, -sp * sl, cp
    rows[:, 2, 0], rows[:, 2, 1], rows[:, 2, 2] = cp * cl, cp * sl, sp
    return rows
