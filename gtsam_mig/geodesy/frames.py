"""Coordinate frames, all through pyproj: geodetic, ECEF, UTM and a local topocentric ENU frame.

MIG is solved in a :class:`LocalFrame`: East-North-Up metres about a reference point, where the
unknown is well scaled and "horizontal" and "vertical" mean what CE90 and LE90 need. Sensor
models keep their own ground frame (UTM for the reference testbed, ECEF for a physical
pushbroom model, geodetic for RPC, Mars body-fixed for a CSM camera); the frame converts points
and supplies the Jacobian that carries ground partials and covariances between the two.

Every frame is on one :class:`~gtsam_mig.geodesy.bodies.Body` (default Earth, :data:`WGS84`):
"ECEF" below means that body's body-fixed Cartesian X, Y, Z (:attr:`Body.geocentric`) and
"geodetic" its longitude east, geodetic latitude and ellipsoidal height (:attr:`Body.geodetic`).
:meth:`LocalFrame.at` takes the body from the CRS of the point; converting between CRSs of two
bodies raises :class:`~gtsam_mig.plumbing.errors.InputError` (:func:`transform` checks every
pair, :func:`~gtsam_mig.geodesy.bodies.common_body`).

Conventions
-----------
* Every CRS is three-dimensional; the third coordinate of a geographic or projected CRS is the
  height above its body's ellipsoid in metres (:func:`as_3d_crs` promotes a 2D CRS).
* Geographic coordinates are in the pyproj ``always_xy`` order everywhere: longitude, latitude
  (degrees), then height, as the sensors take them and results report them
  (:attr:`~gtsam_mig.estimation.mig.GeopositionResult.point_geodetic`, :meth:`LocalFrame.to_geodetic`).
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer
from pyproj.enums import TransformDirection

from gtsam_mig.geodesy.bodies import WGS84, Body, body_of, common_body
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError, OutsideImageError, ShapeError
from gtsam_mig.plumbing.validation import finite_array

#: Earth's WGS84 geocentric (ECEF) X, Y, Z in metres (EPSG:4978); another body's is its Body.geocentric.
ECEF = WGS84.geocentric
#: Earth's WGS84 geographic 3D (EPSG:4979): longitude, latitude (degrees), ellipsoidal height (m),
#: always_xy order; another body's is its Body.geodetic.
GEODETIC = WGS84.geodetic
#: The WGS84 ellipsoid's semi-axes (m) and first eccentricity squared, as pyproj defines them (Earth only).
WGS84_A: float = GEODETIC.ellipsoid.semi_major_metre
WGS84_B: float = GEODETIC.ellipsoid.semi_minor_metre
WGS84_E2 = 1.0 - (WGS84_B / WGS84_A) ** 2

#: Step (m) of the central differences that give frame Jacobians. pyproj's round trips are
#: good to ~1e-8 m, so the rounding error of the quotient is ~1e-9 relative; the truncation error
#: of the map projections' third derivatives (~1/R^2) is ~1e-13. PROJ exposes no Jacobian of a
#: general conversion, hence the differences.
JACOBIAN_STEP_M = 10.0
#: |latitude| (degrees) from which the closed-form geodetic Jacobian gives way to differences
#: (1e-6 rad from a pole, the compiled conversions' limit).
POLAR_LATITUDE = 90.0 - np.degrees(1e-6)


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
    """The always_xy transformer from `source` to `target`, or None when they are the same CRS.

    Raises
    ------
    InputError
        When the two CRSs are on different bodies (:func:`~gtsam_mig.geodesy.bodies.common_body`).
    """
    entry = _TRANSFORMERS.get((id(source), id(target)))
    if entry is None:
        if len(_TRANSFORMERS) >= _MAX_TRANSFORMERS:
            _TRANSFORMERS.clear()
        if source == target:
            operation = None
        else:
            common_body(source, target)  # before PROJ, which mixes an unnamed ellipsoid with any body
            require_longitude_east(source)
            require_longitude_east(target)
            operation = Transformer.from_crs(source, target, always_xy=True)
        entry = _TRANSFORMERS[(id(source), id(target))] = (source, target, operation)
    return entry[2]


def require_longitude_east(crs: CRS) -> None:
    """Refuse (InputError) an angular CRS that pyproj's always_xy order does not put longitude-east first.

    PROJ normalises latitude-first geographic CRSs to (longitude, latitude), but not those whose
    longitude grows westward (the IAU ographic CRSs of prograde bodies, IAU_2015:49901) nor the
    spherical (planetocentric) ones (IAU_2015:49902): the package's (longitude, latitude) points
    would be read swapped or mirrored, silently. A probe at longitude 10, latitude 20 must keep
    its longitude (to 0.5 degrees: a prime meridian may differ). Earth's EPSG geographic CRSs all
    take longitude east, and their other units and meridians (grads, Paris) would fail the probe.
    """
    if crs.is_projected or crs.is_geocentric:
        return
    body = _body_of(crs)
    if body.is_earth or crs == body.geodetic:
        return
    probe = Transformer.from_crs(body.geodetic, crs, always_xy=True).transform(10.0, 20.0, 0.0)
    if np.isfinite(probe[0]) and abs(probe[0] - 10.0) > 0.5:
        raise InputError(
            f"{crs.name!r} does not take (longitude east, latitude) in pyproj's always_xy order (its longitude "
            "grows westward, or its axes stay latitude first): give east longitudes in the body's geodetic CRS "
            "(Body.geodetic; lon_east = -lon_west; Body.planetocentric for planetocentric latitude), or a "
            "projected CRS of the body"
        )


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
    """Transform (3,) or (m, 3) `points` from `source` to `target` (both 3D CRS, on one body)."""
    array, single = _as_points(points, "points")
    out = _finite_output(_apply(_transformer(source, target), array), target)
    return out[0] if single else out


def to_geocentric(points: NDArray[np.float64], crs: CRS, body: Body) -> NDArray[np.float64]:
    """:func:`transform` of (m, 3) `points` from `crs` to `body`'s body-fixed X, Y, Z: the closed
    form for the body's geodetic coordinates (:func:`_geodetic_to_ecef`, compiled where numba is on)."""
    if crs == body.geodetic:
        return _geodetic_to_ecef(finite_array(points, (None, 3), "points"), body)
    return transform(points, crs, body.geocentric)


def from_geocentric(xyz: NDArray[np.float64], body: Body, crs: CRS) -> NDArray[np.float64]:
    """:func:`transform` of (m, 3) body-fixed `xyz` of `body` to `crs`: PROJ's inverse in closed
    form (:func:`_enu_to_geodetic`, its numpy twin where numba is off) for the body's geodetic
    coordinates, pyproj near the poles."""
    if crs == body.geodetic:
        found = _compiled_geodetic(xyz, np.zeros((1, 3)), np.eye(3)[None], np.zeros(len(xyz), dtype=np.intp), body,
                                   False)
        if found is not None:
            return found[0]
    return transform(xyz, body.geocentric, crs)


def _body_of(crs: CRS) -> Body:
    """:func:`~gtsam_mig.geodesy.bodies.body_of` by the CRS's identity (it costs a few us per call)."""
    entry = _BODIES.get(id(crs))
    if entry is None:
        if len(_BODIES) >= _MAX_TRANSFORMERS:
            _BODIES.clear()
        entry = _BODIES[id(crs)] = (crs, body_of(crs))
    return entry[1]


_BODIES: dict[int, tuple[CRS, Body]] = {}


def _ellipsoid_parameters(body: Body) -> str:
    """PROJ's ellipsoid parameters of `body` for a pipeline step."""
    return "+ellps=WGS84" if body is WGS84 else f"+a={body.semi_major_m!r} +b={body.semi_minor_m!r}"


class LocalFrame:
    """A local topocentric East-North-Up frame (metres) about an origin on or near the ground.

    The conversion ECEF <-> ENU is PROJ's ``+proj=topocentric`` on the body's ellipsoid: Up is
    the ellipsoid normal at the origin, North the meridian's tangent towards the body's north pole.

    Parameters
    ----------
    origin_ecef : array_like, shape (3,)
        The origin in the body's body-fixed Cartesian metres (ECEF on Earth).
    body : Body
        The body (default Earth's WGS84).

    Examples
    --------
    >>> frame = LocalFrame.at([455000.0, 3984000.0, 1700.0], utm_crs(11))
    >>> np.round(frame.from_crs([455001.0, 3984000.0, 1700.0], utm_crs(11)), 4)
    array([1.0006, 0.0051, 0.    ])
    """

    def __init__(self, origin_ecef: ArrayLike, body: Body = WGS84):
        if not isinstance(body, Body):
            raise InputError(f"body must be a Body (gtsam_mig.geodesy.bodies), got {type(body).__name__}")
        self.body = body
        self.origin_ecef = finite_array(origin_ecef, (3,), "origin_ecef")
        lon, lat, h = (float(v) for v in transform(self.origin_ecef, body.geocentric, body.geodetic))
        self.origin_lonlath = np.array([lon, lat, h])
        self._topocentric = Transformer.from_pipeline(
            f"+proj=topocentric {_ellipsoid_parameters(body)} +lon_0={lon!r} +lat_0={lat!r} +h_0={h!r}"
        )

    @classmethod
    def at(cls, point: ArrayLike, crs: CRS) -> LocalFrame:
        """The ENU frame whose origin is `point`, given in `crs`, on the body of `crs`."""
        crs = as_3d_crs(crs)
        body = _body_of(crs)
        return cls(transform(point, crs, body.geocentric), body)

    def __repr__(self) -> str:
        lon, lat, h = self.origin_lonlath
        on = "" if self.body is WGS84 else f", body={self.body.label!r}"
        return f"LocalFrame(lat={lat:.9f}, lon={lon:.9f}, h={h:.4f}{on})"

    def from_ecef(self, xyz: ArrayLike) -> NDArray[np.float64]:
        """ECEF (body-fixed Cartesian) (3,) or (m, 3) -> ENU."""
        array, single = _as_points(xyz, "ECEF points")
        out = _apply(self._topocentric, array)
        return out[0] if single else out

    def to_ecef(self, enu: ArrayLike) -> NDArray[np.float64]:
        """ENU (3,) or (m, 3) -> ECEF (body-fixed Cartesian)."""
        array, single = _as_points(enu, "ENU points")
        out = _apply(self._topocentric, array, inverse=True)
        return out[0] if single else out

    def from_crs(self, points: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """Points in `crs` (on the frame's body) -> ENU."""
        return self.from_ecef(transform(points, crs, self.body.geocentric))

    def _to_crs(self, enu: NDArray[np.float64], crs: CRS) -> NDArray[np.float64]:
        ecef = _apply(self._topocentric, enu, inverse=True)
        return _finite_output(_apply(_transformer(self.body.geocentric, crs), ecef), crs)

    def to_crs(self, enu: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """ENU (3,) or (m, 3) -> points in `crs`."""
        array, single = _as_points(enu, "ENU points")
        out = self._to_crs(array, crs)
        return out[0] if single else out

    def to_geodetic(self, enu: ArrayLike) -> NDArray[np.float64]:
        """ENU -> the body's longitude east, geodetic latitude (degrees), ellipsoidal height (m), in
        that order (always_xy)."""
        return self.to_crs(enu, self.body.geodetic)

    def to_planetocentric(self, enu: ArrayLike, east_360: bool = False) -> NDArray[np.float64]:
        """ENU -> longitude east, planetocentric latitude (degrees), radius (m): ISIS's coordinates
        (:meth:`~gtsam_mig.geodesy.bodies.Body.planetocentric`)."""
        return self.body.planetocentric(self.to_ecef(enu), east_360)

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
        """d(coordinates in `crs`) / d(ENU) at `enu`, shape (3, 3) (or (m, 3, 3)).

        Closed form for the body's ECEF (the frame's rotation, transposed) and geodetic coordinates
        (:func:`geodetic_jacobian`, at the points pyproj converts); for any other CRS the central
        differences of :meth:`point_and_jacobian`.
        """
        array, single = _as_points(enu, "ENU points")
        geodetic = self._to_crs(array, crs) if crs == self.body.geodetic else None
        if crs == self.body.geocentric:
            jacobian = np.repeat(self._to_enu.T[None], len(array), axis=0)
        elif geodetic is not None and np.all(np.abs(geodetic[:, 1]) < POLAR_LATITUDE):
            jacobian = geodetic_jacobian(geodetic, self._to_enu, self.body)
        else:  # at a pole longitude has no derivative: the differences give large finite ones
            steps = JACOBIAN_STEP_M * np.eye(3)
            probes = np.concatenate([array[:, None, :] + steps, array[:, None, :] - steps], axis=1)
            mapped = self._to_crs(probes.reshape(-1, 3), crs).reshape(len(array), 6, 3)
            jacobian = (mapped[:, :3, :] - mapped[:, 3:, :]).transpose(0, 2, 1) / (2 * JACOBIAN_STEP_M)
        return jacobian[0] if single else jacobian

    @cached_property
    def _to_enu(self) -> NDArray[np.float64]:
        """d(ENU)/d(ECEF): the rows east, north, up at the origin (PROJ's topocentric rotation)."""
        lon, lat = np.radians(self.origin_lonlath[:2])
        return _enu_rotation(np.array([lon]), np.array([lat]))[0]

    def covariance_to_crs(self, covariance_enu: ArrayLike, enu: ArrayLike, crs: CRS) -> NDArray[np.float64]:
        """Propagate a 3x3 ENU covariance at `enu` into `crs`: J C J^T."""
        jacobian = self.jacobian_to_crs(enu, crs)
        return jacobian @ np.asarray(covariance_enu, dtype=float) @ jacobian.T


def intersect_ellipsoid(
    origin: NDArray[np.float64], direction: NDArray[np.float64], height: ArrayLike, body: Body = WGS84
) -> NDArray[np.float64]:
    """First intersection of body-fixed rays (origins and directions, (m, 3)) with the ellipsoid of
    `body` (default WGS84) raised by `height`, semi-axes (a + h, a + h, b + h) (an approximation of
    the surface at ellipsoidal height h: exact on the axes, within centimetres over an image; the
    surface usgscsm intersects). The quadratic is solved in closed form because PROJ has no ray
    intersection. `height` is one number or one per ray, (m,).

    Raises
    ------
    OutsideImageError
        When a ray misses the raised ellipsoid, or meets it only behind its origin.
    """
    h = np.asarray(height, dtype=float)
    axes = np.array([body.semi_major_m, body.semi_major_m, body.semi_minor_m])
    scale = 1.0 / (axes + (h[:, None] if h.ndim else h))
    o, d = origin * scale, direction * scale
    a, b, c = np.sum(d * d, axis=1), 2 * np.sum(o * d, axis=1), np.sum(o * o, axis=1) - 1
    disc = b * b - 4 * a * c
    if np.any(disc < 0):
        raise OutsideImageError(f"the line of sight misses {body.label}")
    s = (-b - np.sqrt(disc)) / (2 * a)
    if np.any(s < 0):  # the line meets the ellipsoid, the ray does not: it points away
        raise OutsideImageError(f"the line of sight points away from {body.label}")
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
        The origins in the body's body-fixed Cartesian metres (ECEF on Earth).
    body : Body
        The body of every frame (default Earth's WGS84).
    """

    def __init__(self, origins_ecef: ArrayLike, body: Body = WGS84):
        if not isinstance(body, Body):
            raise InputError(f"body must be a Body (gtsam_mig.geodesy.bodies), got {type(body).__name__}")
        self.body = body
        origins = finite_array(origins_ecef, (None, 3), "frame origins (ECEF)")
        if len(origins):
            a, e2 = _semi_major_and_e2(body)
            self.origin_lonlath, self.origin_ecef, self.rotation, polar = (
                _frames_at if compiled.enabled() else _frames_at_numpy)(origins, a, e2)
            if not polar:
                return
        self.origin_lonlath = transform(origins, body.geocentric, body.geodetic) if len(origins) else np.empty((0, 3))
        self.origin_ecef = _geodetic_to_ecef(self.origin_lonlath, body)
        lon, lat = np.radians(self.origin_lonlath[:, 0]), np.radians(self.origin_lonlath[:, 1])
        self.rotation = _enu_rotation(lon, lat)

    @classmethod
    def of(cls, origin_lonlath: NDArray[np.float64], origin_ecef: NDArray[np.float64], rotation: NDArray[np.float64],
           body: Body = WGS84) -> LocalFrames:
        """The frames whose origins' geodetic coordinates, ECEF points and rotations were computed
        as the constructor computes them (the batch's compiled start fuses that with its own
        conversions: gtsam_mig.estimation.batch.kernels.ray_starts)."""
        frames = cls.__new__(cls)
        frames.body, frames.origin_lonlath = body, origin_lonlath
        frames.origin_ecef, frames.rotation = origin_ecef, rotation
        return frames

    @classmethod
    def at(cls, points: ArrayLike, crs: CRS) -> LocalFrames:
        """The frames whose origins are `points` (N, 3), given in `crs`, on the body of `crs`."""
        crs = as_3d_crs(crs)
        body = _body_of(crs)
        return cls(_geodetic_to_ecef(finite_array(points, (None, 3), "points"), body) if crs == body.geodetic
                   else transform(points, crs, body.geocentric), body)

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
        if crs == self.body.geodetic:
            compiled_form = _compiled_geodetic(enu, self.origin_ecef, self.rotation, self._frames(enu, frame), self.body,
                                               False)
            if compiled_form is not None:
                return compiled_form[0]
        return transform(self.to_ecef(enu, frame), self.body.geocentric, crs)

    @staticmethod
    def _frames(enu: NDArray[np.float64], frame: NDArray[np.intp] | None) -> NDArray[np.intp]:
        return np.arange(len(enu)) if frame is None else np.asarray(frame, dtype=np.intp)

    def from_crs(self, points: NDArray[np.float64], crs: CRS, frame: NDArray[np.intp] | None = None) -> NDArray[np.float64]:
        """Points (m, 3) in `crs` (on the frames' body) -> ENU."""
        if compiled.enabled() and crs == self.body.geodetic:
            points = finite_array(points, (None, 3), "points")
            chosen = np.arange(len(points)) if frame is None else np.asarray(frame, dtype=np.intp)
            a, e2 = _semi_major_and_e2(self.body)
            return _geodetic_to_enu(points, self.origin_ecef, self.rotation, chosen, a, e2)
        return self.from_ecef(transform(points, crs, self.body.geocentric), frame)

    def point_and_jacobian(
        self, enu: NDArray[np.float64], crs: CRS, frame: NDArray[np.intp] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The points (m, 3) in `crs` and d(coordinates in `crs`)/d(ENU) there, (m, 3, 3).

        Closed form for the body's geodetic (longitude, latitude in degrees, height) and ECEF coordinates,
        d(lon, lat, h)/dX = [e'/((N + h) cos(lat)), n'/(M + h), u'] (radians to degrees) with N, M
        the prime-vertical and meridian radii of curvature; for any other CRS the central
        differences of :meth:`LocalFrame.point_and_jacobian`.
        """
        if crs == self.body.geodetic:
            compiled_form = _compiled_geodetic(enu, self.origin_ecef, self.rotation, self._frames(enu, frame), self.body,
                                               True)
            if compiled_form is not None:
                return compiled_form
        chosen = slice(None) if frame is None else frame
        ecef = self.to_ecef(enu, frame)
        to_enu = self.rotation[chosen]  # d(ENU)/d(ECEF); its transpose is d(ECEF)/d(ENU)
        if crs == self.body.geocentric:
            return ecef, np.swapaxes(to_enu, 1, 2).copy()
        points = transform(ecef, self.body.geocentric, crs)
        if crs == self.body.geodetic:
            return points, geodetic_jacobian(points, to_enu, self.body)
        steps = JACOBIAN_STEP_M * np.eye(3)
        probes = np.concatenate([enu[:, None, :] + steps, enu[:, None, :] - steps], axis=1)
        repeated = np.repeat(np.arange(len(enu)) if frame is None else np.asarray(frame), 6)
        mapped = self.to_crs(probes.reshape(-1, 3), crs, repeated).reshape(len(enu), 6, 3)
        return points, (mapped[:, :3, :] - mapped[:, 3:, :]).transpose(0, 2, 1) / (2 * JACOBIAN_STEP_M)


def _compiled_geodetic(enu: NDArray[np.float64], origin_ecef: NDArray[np.float64], rotation: NDArray[np.float64],
                       frame: NDArray[np.intp], body: Body, with_jacobian: bool
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """:func:`_enu_to_geodetic`'s points and Jacobians (its numpy twin :func:`_enu_to_geodetic_numpy`
    where numba is off); None where some point is near a pole or not finite (pyproj then
    converts, and refuses what it must)."""
    if not len(enu):
        return None
    a, e2 = _semi_major_and_e2(body)
    points, jacobians, polar = (_enu_to_geodetic if compiled.enabled() else _enu_to_geodetic_numpy)(
        np.asarray(enu, dtype=float), origin_ecef, rotation, frame, a, e2, with_jacobian)
    return None if polar else (points, jacobians)


def _semi_major_and_e2(body: Body) -> tuple[float, float]:
    """a (m) and e^2 of `body`'s ellipsoid (for WGS84 exactly the module constants)."""
    return body.semi_major_m, body.eccentricity_squared


def _geodetic_to_ecef(lonlath: NDArray[np.float64], body: Body = WGS84) -> NDArray[np.float64]:
    """The body's longitude, latitude, height (m, 3) -> body-fixed X, Y, Z: the closed form of
    :func:`_geodetic_to_enu`, compiled where numba is on, numpy passes otherwise."""
    if not len(lonlath):
        return np.empty((0, 3))
    a, e2 = _semi_major_and_e2(body)
    if compiled.enabled():
        origin, frame = np.zeros((1, 3)), np.zeros(len(lonlath), dtype=np.intp)
        return _geodetic_to_enu(lonlath, origin, np.eye(3)[None], frame, a, e2)
    if not np.all(np.abs(lonlath[:, 1]) <= 90.0):  # pyproj refuses a latitude beyond a pole (InputError)
        return transform(lonlath, body.geodetic, body.geocentric)
    return _geodetic_to_ecef_numpy(lonlath, a, e2)[0]


def _geodetic_to_ecef_numpy(lonlath: NDArray[np.float64], semi_major: float, e2: float
                            ) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...]]:
    """:func:`geodetic_to_ecef_point` as numpy passes over (m, 3) longitudes, latitudes (degrees) and
    heights: body-fixed X, Y, Z (m, 3) and the sines and cosines of the longitudes and latitudes."""
    out = np.empty((len(lonlath), 3))
    sines, _ = geodetic_to_ecef_columns(lonlath.T, semi_major, e2, out.T)
    return out, sines


def geodetic_to_ecef_columns(lonlath: NDArray[np.float64], semi_major: float, e2: float, out: NDArray[np.float64]
                             ) -> tuple[tuple[NDArray[np.float64], ...], NDArray[np.float64]]:
    """:func:`_geodetic_to_ecef_numpy` by coordinate: longitudes, latitudes (degrees) and heights
    `lonlath` (3, ...) to X, Y, Z into `out` (3, ...); returns the sines and cosines of the
    longitudes and latitudes and the prime-vertical radii N."""
    lon, lat, h = np.radians(lonlath[0]), np.radians(lonlath[1]), lonlath[2]
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    prime = semi_major / np.sqrt(1.0 - e2 * sp * sp)
    out[0] = (prime + h) * cp * cl
    out[1] = (prime + h) * cp * sl
    out[2] = (prime * (1.0 - e2) + h) * sp
    return (sl, cl, sp, cp), prime


@compiled.jit
def _geodetic_to_enu(lonlath, origin_ecef, rotation, frame, semi_major, e2):
    """:meth:`LocalFrames.from_crs` of geodetic longitude, latitude, height on the ellipsoid
    (`semi_major` a, `e2` e^2) in one compiled loop.

    Geodetic to ECEF is the closed form PROJ's ``cart`` evaluates, X = (N + h) cos(lat)
    cos(lon), Y = (N + h) cos(lat) sin(lon), Z = (N (1 - e^2) + h) sin(lat) with N the
    prime-vertical radius (hand-written only to fuse it with the rotation: it agrees with
    pyproj to rounding, tests/test_batch_compiled.py), then ENU = R (X - X0).
    """
    n = len(lonlath)
    out = np.empty((n, 3))
    for k in range(n):
        x, y, z, _, _, _, _ = geodetic_to_ecef_point(lonlath[k, 0], lonlath[k, 1], lonlath[k, 2], semi_major, e2)
        f = frame[k]
        dx, dy, dz = x - origin_ecef[f, 0], y - origin_ecef[f, 1], z - origin_ecef[f, 2]
        for i in range(3):
            out[k, i] = rotation[f, i, 0] * dx + rotation[f, i, 1] * dy + rotation[f, i, 2] * dz
    return out


def geodetic_jacobian(lonlath: NDArray[np.float64], to_enu: NDArray[np.float64], body: Body) -> NDArray[np.float64]:
    """d(lon, lat, h)/d(ENU) (m, 3, 3) at geodetic points (m, 3) (degrees, m) of `body`, for ENU
    frames of rotation `to_enu` = d(ENU)/d(ECEF), (3, 3) for one frame or (m, 3, 3) for one per
    point: [e'/((N + h) cos(lat)), n'/(M + h), u'] R' (radians to degrees), e, n, u the point's
    own east, north, up and N, M the prime-vertical and meridian radii of curvature."""
    a, e2 = _semi_major_and_e2(body)
    stack = to_enu if to_enu.ndim == 3 else to_enu[None]
    if compiled.enabled():
        stack = np.broadcast_to(stack, (len(lonlath), 3, 3))
        return _geodetic_jacobian(np.ascontiguousarray(lonlath, dtype=float), stack, a, e2)
    lat = np.radians(lonlath[:, 1])
    return _geodetic_jacobian_numpy(np.radians(lonlath[:, 0]), np.sin(lat), np.cos(lat), lonlath[:, 2], stack, a, e2)


@compiled.jit
def _geodetic_jacobian(lonlath, to_enu, semi_major, e2):
    """:meth:`LocalFrames.point_and_jacobian`'s closed form for geodetic coordinates (ellipsoid
    `semi_major`, `e2`) in one compiled loop: d(lon, lat, h)/d(ENU) = diag(scales) R(point) R(frame)'
    (:func:`geodetic_jacobian_point`)."""
    n = len(lonlath)
    out = np.empty((n, 3, 3))
    for k in range(n):
        lat = np.radians(lonlath[k, 1])
        geodetic_jacobian_point(np.radians(lonlath[k, 0]), np.sin(lat), np.cos(lat), lonlath[k, 2], to_enu[k],
                                semi_major, e2, out[k])
    return out


@compiled.jit(ieee_division=True)
def _enu_to_geodetic(enu, origin_ecef, rotation, frame, semi_major, e2, with_jacobian):
    """:meth:`LocalFrames.point_and_jacobian` for the body's geodetic coordinates in one compiled
    loop: ENU of frame ``frame[k]`` -> ECEF X = X0 + R' ENU -> longitude, latitude, height, and
    (`with_jacobian`) d(lon, lat, h)/d(ENU) as in :func:`_geodetic_jacobian`. Returns the points,
    the Jacobians (empty without) and whether a point is within 1e-6 rad of a pole (the caller
    then asks pyproj).

    ECEF to geodetic is the formula PROJ's ``cart`` evaluates (Bowring's 1976 one-step form, as
    in Heiskanen & Moritz eq 5-36, 5-37, PROJ >= 9.2's rounding: the angle's sine and cosine by a
    normalised vector, not a trigonometric round trip), so that the results agree with pyproj's
    to rounding, not only to the formula's ~1e-6 m (tests/test_batch_compiled.py). Hand-written
    only to fuse it with the frame and its Jacobian: PROJ has no batched Jacobian and a call
    through pyproj costs as much as the rest of the iteration's bookkeeping. The Jacobians are a
    second loop (two short loops let the processor overlap successive points: one costs ~1.1x).
    """
    n = len(enu)
    points = np.empty((n, 3))
    jacobians = np.empty((n if with_jacobian else 0, 3, 3))
    at = np.empty((n if with_jacobian else 0, 3))  # lon (radians), sin lat, cos lat of each point
    polar = False
    for k in range(n):
        f = frame[k]
        east, north, up = enu[k, 0], enu[k, 1], enu[k, 2]
        x = origin_ecef[f, 0] + rotation[f, 0, 0] * east + rotation[f, 1, 0] * north + rotation[f, 2, 0] * up
        y = origin_ecef[f, 1] + rotation[f, 0, 1] * east + rotation[f, 1, 1] * north + rotation[f, 2, 1] * up
        z = origin_ecef[f, 2] + rotation[f, 0, 2] * east + rotation[f, 1, 2] * north + rotation[f, 2, 2] * up
        ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_point(x, y, z, semi_major, e2)
        if not ok:
            polar = True
            continue
        points[k, 0], points[k, 1], points[k, 2] = np.degrees(lon), np.degrees(lat), h
        if with_jacobian:
            at[k, 0], at[k, 1], at[k, 2] = lon, sin_phi, cos_phi
    if with_jacobian and not polar:
        for k in range(n):
            geodetic_jacobian_point(at[k, 0], at[k, 1], at[k, 2], points[k, 2], rotation[frame[k]], semi_major, e2,
                                    jacobians[k])
    return points, jacobians, polar


def _enu_to_geodetic_numpy(enu, origin_ecef, rotation, frame, semi_major, e2, with_jacobian):
    """:func:`_enu_to_geodetic` as numpy passes, for the numpy route (numba off): the same formulas
    in the same order (:func:`ecef_to_geodetic_point`, :func:`geodetic_jacobian_point`), so that
    both routes give pyproj's numbers to rounding. Hand-written for the reason given there: a
    pyproj call and the Jacobian around it cost the numpy batch ~3x these passes (~10% of its time)."""
    # a single frame (from_geocentric's identity) is broadcast, and frame k for each point k (a
    # batch's evaluation of all its points) taken as it is: gathered copies of the frames cost ~4x the test
    one = len(rotation) == 1
    own = not one and len(frame) == len(rotation) and _is_identity(frame)
    r = rotation if one or own else rotation[frame]
    o = origin_ecef if one or own else origin_ecef[frame]
    x = o[:, 0] + r[:, 0, 0] * enu[:, 0] + r[:, 1, 0] * enu[:, 1] + r[:, 2, 0] * enu[:, 2]
    y = o[:, 1] + r[:, 0, 1] * enu[:, 0] + r[:, 1, 1] * enu[:, 1] + r[:, 2, 1] * enu[:, 2]
    z = o[:, 2] + r[:, 0, 2] * enu[:, 0] + r[:, 1, 2] * enu[:, 1] + r[:, 2, 2] * enu[:, 2]
    return _ecef_to_geodetic_numpy(x, y, z, r, semi_major, e2, with_jacobian)


def _is_identity(index: NDArray[np.intp]) -> bool:
    """Whether `index` is 0, 1, ..., len - 1."""
    return bool(len(index) and index[0] == 0 and index[-1] == len(index) - 1 and np.all(np.diff(index) == 1))


def _ecef_to_geodetic_numpy(x, y, z, to_enu, semi_major, e2, with_jacobian):
    """:func:`_enu_to_geodetic_numpy` from the body-fixed X, Y, Z (arrays (n,)), the Jacobians
    (`with_jacobian`) for the ENU frames of rotation `to_enu` ((n, 3, 3), or (1, 3, 3) for one)."""
    ok, lon, lat, h, sin_phi, cos_phi = ecef_to_geodetic_arrays(x, y, z, semi_major, e2)
    n = len(x)
    points = np.empty((n, 3))
    if not np.all(ok):
        return points, np.empty((n if with_jacobian else 0, 3, 3)), True
    points[:, 0], points[:, 1], points[:, 2] = np.degrees(lon), np.degrees(lat), h
    jacobians = _geodetic_jacobian_numpy(lon, sin_phi, cos_phi, h, to_enu, semi_major, e2) if with_jacobian \
        else np.empty((0, 3, 3))
    return points, jacobians, False


def ecef_to_geodetic_arrays(x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64], semi_major: float,
                            e2: float) -> tuple[NDArray[np.float64], ...]:
    """:func:`ecef_to_geodetic_point` as numpy passes over arrays (n,): (ok, lon, lat in radians,
    h, sin lat, cos lat), ok False within 1e-6 rad of a pole or for a non-finite point (its other
    numbers are then meaningless)."""
    b_over_a = np.sqrt(1.0 - e2)
    second = e2 / (1.0 - e2)
    with np.errstate(invalid="ignore", divide="ignore"):
        xa, ya, za = x / semi_major, y / semi_major, z / semi_major
        pa = np.sqrt(xa * xa + ya * ya)
        pb = pa * b_over_a
        norm = np.sqrt(za * za + pb * pb)
        c, s = pb / norm, za / norm
        y_phi = za + second * b_over_a * s * s * s
        x_phi = pa - e2 * c * c * c
        norm_phi = np.sqrt(y_phi * y_phi + x_phi * x_phi)
        cos_phi, sin_phi = x_phi / norm_phi, y_phi / norm_phi
        ok = (x_phi > 0.0) & (cos_phi >= 1e-6)
        lat = np.arctan(y_phi / x_phi)
        h = semi_major * pa / cos_phi - semi_major / np.sqrt(1.0 - e2 * sin_phi * sin_phi)
    return ok, np.arctan2(ya, xa), lat, h, sin_phi, cos_phi


def _geodetic_jacobian_numpy(lon, sin_phi, cos_phi, h, to_enu, semi_major, e2):
    """:func:`geodetic_jacobian_point` as numpy passes: d(lon, lat in degrees, h)/d(ENU) (n, 3, 3) at
    geodetic points (`lon` in radians, sines and cosines of their latitudes, heights; arrays (n,))
    for ENU frames of rotation `to_enu` ((n, 3, 3), or (1, 3, 3) for one), in its order of sums;
    laid out by entry (each entry's n numbers contiguous: the batch reads them so)."""
    n = len(lon)
    r = np.broadcast_to(to_enu, (n, 3, 3)) if len(to_enu) == 1 else to_enu
    sl, cl = np.sin(lon), np.cos(lon)
    w2 = 1.0 - e2 * sin_phi * sin_phi
    east = np.degrees(1.0 / ((semi_major / np.sqrt(w2) + h) * cos_phi))
    north = np.degrees(1.0 / (semi_major * (1.0 - e2) / w2**1.5 + h))
    e0, e1 = -sl * east, cl * east
    n0, n1, n2 = -sin_phi * cl * north, -sin_phi * sl * north, cos_phi * north
    u0, u1, u2 = cos_phi * cl, cos_phi * sl, sin_phi
    by_entry = np.empty((3, 3, n))
    for j in range(3):
        by_entry[0, j] = e0 * r[:, j, 0] + e1 * r[:, j, 1]
        by_entry[1, j] = n0 * r[:, j, 0] + n1 * r[:, j, 1] + n2 * r[:, j, 2]
        by_entry[2, j] = u0 * r[:, j, 0] + u1 * r[:, j, 1] + u2 * r[:, j, 2]
    return by_entry.reshape(9, n).T.reshape(n, 3, 3)


def _frames_at_numpy(origins_ecef, semi_major, e2):
    """:func:`_frames_at` as numpy passes (numba off): the origins to geodetic, back to ECEF and
    the rows east, north, up there; and whether some origin is near a pole (then pyproj)."""
    n = len(origins_ecef)
    lonlath, _, polar = _enu_to_geodetic_numpy(origins_ecef, np.zeros((1, 3)), np.eye(3)[None],
                                               np.zeros(n, dtype=np.intp), semi_major, e2, False)
    if polar:
        return lonlath, np.empty((n, 3)), np.empty((n, 3, 3)), polar
    ecef, sines = _geodetic_to_ecef_numpy(lonlath, semi_major, e2)
    return lonlath, ecef, _enu_rows(*sines), polar


@compiled.jit(inline=True)
def ecef_to_geodetic_point(x, y, z, semi_major, e2):
    """One body-fixed point X, Y, Z to geodetic (ok, lon, lat in radians, h, sin lat, cos lat),
    for compiled loops: the formula PROJ's ``cart`` evaluates (see :func:`_enu_to_geodetic`);
    not ok within 1e-6 rad of a pole or for a non-finite point."""
    b_over_a = np.sqrt(1.0 - e2)
    second = e2 / (1.0 - e2)
    xa, ya, za = x / semi_major, y / semi_major, z / semi_major
    pa = np.sqrt(xa * xa + ya * ya)
    pb = pa * b_over_a
    norm = np.sqrt(za * za + pb * pb)
    c, s = (pb / norm, za / norm) if norm != 0.0 else (1.0, 0.0)
    y_phi = za + second * b_over_a * s * s * s
    x_phi = pa - e2 * c * c * c
    norm_phi = np.sqrt(y_phi * y_phi + x_phi * x_phi)
    cos_phi, sin_phi = x_phi / norm_phi, y_phi / norm_phi
    if not (x_phi > 0.0 and cos_phi >= 1e-6):
        return False, 0.0, 0.0, 0.0, 0.0, 1.0
    lat = np.arctan(y_phi / x_phi)
    lon = np.arctan2(ya, xa)
    prime = semi_major / np.sqrt(1.0 - e2 * sin_phi * sin_phi)
    h = semi_major * pa / cos_phi - prime
    return True, lon, lat, h, sin_phi, cos_phi


@compiled.jit(inline=True)
def geodetic_jacobian_point(lon, sin_phi, cos_phi, h, to_enu, semi_major, e2, out):
    """d(lon, lat in degrees, h)/d(ENU) (into the 3x3 `out`) at a geodetic point (`lon` in radians,
    sin and cos of its latitude, `h`) for the ENU frame whose rows in ECEF are `to_enu`:
    diag(scales) R(point) R(frame)', for compiled loops."""
    sl, cl = np.sin(lon), np.cos(lon)
    w2 = 1.0 - e2 * sin_phi * sin_phi
    prime = semi_major / np.sqrt(w2)
    meridian = semi_major * (1.0 - e2) / w2**1.5
    east, north = np.degrees(1.0 / ((prime + h) * cos_phi)), np.degrees(1.0 / (meridian + h))
    # the point's scaled east, north, up rows (scalars: numba keeps them in registers), times R'
    e0, e1 = -sl * east, cl * east
    n0, n1, n2 = -sin_phi * cl * north, -sin_phi * sl * north, cos_phi * north
    u0, u1, u2 = cos_phi * cl, cos_phi * sl, sin_phi
    r = to_enu
    for j in range(3):
        out[0, j] = e0 * r[j, 0] + e1 * r[j, 1]
        out[1, j] = n0 * r[j, 0] + n1 * r[j, 1] + n2 * r[j, 2]
        out[2, j] = u0 * r[j, 0] + u1 * r[j, 1] + u2 * r[j, 2]


@compiled.jit
def _frames_at(origins_ecef, semi_major, e2):
    """:class:`LocalFrames`' construction in one compiled loop: each origin to geodetic
    (:func:`_enu_to_geodetic`'s form of PROJ's), back to ECEF (:func:`_geodetic_to_enu`'s closed
    form) and the rows east, north, up there (:func:`_enu_rotation`); and whether some origin is
    within 1e-6 rad of a pole (the caller then asks pyproj)."""
    n = len(origins_ecef)
    identity = np.zeros(n, dtype=np.intp)
    lonlath, _, polar = _enu_to_geodetic(origins_ecef, np.zeros((1, 3)), np.eye(3).reshape(1, 3, 3), identity,
                                         semi_major, e2, False)
    ecef = np.empty((n, 3))
    rotation = np.empty((n, 3, 3))
    if polar:
        return lonlath, ecef, rotation, polar
    for k in range(n):
        ecef[k, 0], ecef[k, 1], ecef[k, 2], sl, cl, sp, cp = geodetic_to_ecef_point(
            lonlath[k, 0], lonlath[k, 1], lonlath[k, 2], semi_major, e2)
        enu_rotation_point(sl, cl, sp, cp, rotation[k])
    return lonlath, ecef, rotation, polar


@compiled.jit(inline=True)
def geodetic_to_ecef_point(lon, lat, h, semi_major, e2):
    """One geodetic point (lon, lat in degrees, h) to body-fixed X, Y, Z, with the sines and
    cosines of its longitude and latitude, for compiled loops: the closed form of
    :func:`_geodetic_to_enu`."""
    lon, lat = np.radians(lon), np.radians(lat)
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    prime = semi_major / np.sqrt(1.0 - e2 * sp * sp)
    return (prime + h) * cp * cl, (prime + h) * cp * sl, (prime * (1.0 - e2) + h) * sp, sl, cl, sp, cp


@compiled.jit(inline=True)
def enu_rotation_point(sl, cl, sp, cp, out):
    """:func:`_enu_rotation` of one point (the sines and cosines of its longitude and latitude)
    into the 3x3 `out`, for compiled loops."""
    out[0, 0], out[0, 1], out[0, 2] = -sl, cl, 0.0
    out[1, 0], out[1, 1], out[1, 2] = -sp * cl, -sp * sl, cp
    out[2, 0], out[2, 1], out[2, 2] = cp * cl, cp * sl, sp


def _enu_rotation(lon: NDArray[np.float64], lat: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows east, north, up (in ECEF) at geodetic `lon`, `lat` (radians): (N, 3, 3)."""
    return _enu_rows(np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat))


def _enu_rows(sl, cl, sp, cp) -> NDArray[np.float64]:
    """:func:`_enu_rotation` from the sines and cosines of the longitudes and latitudes."""
    rows = np.empty((len(sl), 3, 3))
    rows[:, 0, 0], rows[:, 0, 1], rows[:, 0, 2] = -sl, cl, 0.0
    rows[:, 1, 0], rows[:, 1, 1], rows[:, 1, 2] = -sp * cl, -sp * sl, cp
    rows[:, 2, 0], rows[:, 2, 1], rows[:, 2, 2] = cp * cl, cp * sl, sp
    return rows
