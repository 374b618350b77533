"""The Landsat-4/5 orbit and local Space Oblique Mercator coordinates of a WRS-2 scene.

PROJ's ``+proj=lsat`` (Snyder's SOM for Landsat, from the USGS code) is built on a circular
orbit of inclination 98.2 deg and period 98.8841202 min whose ascending node for WRS-2 path p
lies at longitude 129.3 deg - 360 deg p / 233; the Earth turns once per 1440 min relative to the
(sun-synchronous) orbit plane. The ground track is the geocentric sub-satellite point, which
the SOM maps to the transformed latitude 0; in SOM (x, y) it is a gently curved line, not the
x axis, so local coordinates take the track's own direction at the scene centre.

Levine (1981, eq 1) works in *local* SOM coordinates of a scene: X = (X1, X2) = (cross-track,
along-track) metres about the scene centre, X2 along the satellite's motion and X1 to its right.

WRS-2: 233 paths, 248 rows per orbit evenly spaced in time, row 60 at the descending node (the
equator crossing of the daytime pass), rows numbered from north to south.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Proj

from gtsam_mig.geodesy.frames import WGS84_A, WGS84_E2
from gtsam_mig.plumbing.errors import InputError, OutsideImageError
from gtsam_mig.plumbing.validation import finite_array

WRS2_PATHS = 233
WRS2_ROWS = 248
EQUATOR_ROW = 60


@dataclass(frozen=True)
class LandsatOrbit:
    """The nominal circular orbit of a Landsat-4/5 WRS-2 path (PROJ's lsat parameters).

    Attributes
    ----------
    path : int
    altitude : float
        Height of the circular orbit above the equatorial radius (m): 705 km.
    """

    path: int = 44
    altitude: float = 705e3
    inclination_deg: float = 98.2
    period_min: float = 98.8841202

    @property
    def radius(self) -> float:
        return WGS84_A + self.altitude

    @property
    def node_longitude(self) -> float:
        """Longitude (rad) of the ascending node at argument of latitude u = 0."""
        return np.radians(129.3) - 2.0 * np.pi / WRS2_PATHS * self.path

    @property
    def rotation_ratio(self) -> float:
        """Orbit period over the 1440-minute day: the Earth's turn per radian of u (PROJ's p22)."""
        return self.period_min / 1440.0

    @property
    def mean_motion(self) -> float:
        """du/dt (rad/s)."""
        return 2.0 * np.pi / (self.period_min * 60.0)

    def position(self, u: ArrayLike) -> NDArray[np.float64]:
        """Earth-fixed (ECEF) spacecraft positions (m, 3) at arguments of latitude u (rad)."""
        u = np.atleast_1d(np.asarray(u, dtype=float))
        i = np.radians(self.inclination_deg)
        lon = self.node_longitude + np.arctan2(np.cos(i) * np.sin(u), np.cos(u)) - self.rotation_ratio * u
        lat = np.arcsin(np.sin(i) * np.sin(u))  # geocentric
        return self.radius * np.column_stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])

    def subsatellite(self, u: ArrayLike) -> NDArray[np.float64]:
        """Geodetic longitude, latitude (degrees) of the geocentric sub-satellite points (m, 2)."""
        p = self.position(u)
        lon = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        geocentric = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
        lat = np.degrees(np.arctan(np.tan(geocentric) / (1.0 - WGS84_E2)))
        return np.column_stack([(lon + 180.0) % 360.0 - 180.0, lat])


@dataclass(frozen=True)
class SceneFrame:
    """The local SOM frame of one WRS-2 scene.

    Attributes
    ----------
    lsat : int
        4 or 5.
    path, row : int
        WRS-2 path (1..233) and row (1..248).
    """

    lsat: int = 5
    path: int = 44
    row: int = 34
    orbit: LandsatOrbit = field(init=False, compare=False)
    centre_u: float = field(init=False, compare=False)
    _proj: Proj = field(init=False, repr=False, compare=False)
    _centre: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _axes: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("lsat", "path", "row"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise InputError(f"{name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.lsat not in (4, 5):
            raise InputError(f"the MSS filter models Landsat-4 or 5, got lsat={self.lsat}")
        if not 1 <= self.path <= WRS2_PATHS:
            raise InputError(f"WRS-2 path must be 1..{WRS2_PATHS}, got {self.path}")
        if not 1 <= self.row <= WRS2_ROWS:
            raise InputError(f"WRS-2 row must be 1..{WRS2_ROWS}, got {self.row}")
        orbit = LandsatOrbit(self.path)
        object.__setattr__(self, "orbit", orbit)
        object.__setattr__(self, "_proj", Proj(f"+proj=lsat +lsat={self.lsat} +path={self.path} +ellps=WGS84"))
        u = np.pi - (EQUATOR_ROW - self.row) * 2.0 * np.pi / WRS2_ROWS
        object.__setattr__(self, "centre_u", u)
        du = 1e-5
        track = self.som_xy(orbit.subsatellite([u, u - du, u + du]))
        along = track[2] - track[1]
        along /= np.linalg.norm(along)
        object.__setattr__(self, "_centre", track[0])
        # rows: X1 (to the right of the motion), X2 (along the motion)
        object.__setattr__(self, "_axes", np.array([[along[1], -along[0]], along]))

    @property
    def ground_speed(self) -> float:
        """Speed of the sub-satellite point in SOM metres per second at the scene centre."""
        du = 1e-4
        track = self.som_xy(self.orbit.subsatellite([self.centre_u - du, self.centre_u + du]))
        return float(np.linalg.norm(track[1] - track[0]) / (2 * du) * self.orbit.mean_motion)

    @property
    def centre_lonlat(self) -> NDArray[np.float64]:
        """Scene centre: longitude, latitude (degrees)."""
        return self.orbit.subsatellite(self.centre_u)[0]

    def som_xy(self, lonlat: ArrayLike) -> NDArray[np.float64]:
        """Geodetic (m, 2) longitude, latitude (degrees) -> SOM (m, 2) x, y (m)."""
        ll = np.atleast_2d(np.asarray(lonlat, dtype=float))
        x, y = self._proj(ll[:, 0], ll[:, 1])
        return np.column_stack([x, y])

    def to_local(self, lon: ArrayLike, lat: ArrayLike) -> NDArray[np.float64]:
        """Geodetic -> local (X1 cross-track, X2 along-track) metres about the scene centre."""
        lon = finite_array(np.atleast_1d(lon), (None,), "longitudes")
        xy = self.som_xy(np.column_stack([lon, finite_array(np.atleast_1d(lat), (len(lon),), "latitudes")]))
        return (xy - self._centre) @ self._axes.T

    def from_local(self, local: ArrayLike) -> NDArray[np.float64]:
        """Local (X1, X2) (m, 2) -> geodetic longitude, latitude (degrees) (m, 2)."""
        points = finite_array(np.atleast_2d(local), (None, 2), "local SOM points")
        xy = points @ self._axes + self._centre
        lon, lat = self._proj(xy[:, 0], xy[:, 1], inverse=True)
        out = np.column_stack([lon, lat])
        if not np.all(np.isfinite(out)):
            raise OutsideImageError(f"local point {points[np.argmax(~np.isfinite(out).all(axis=1))].tolist()} m is off the "
                                    "Earth in the scene's SOM")
        return out
