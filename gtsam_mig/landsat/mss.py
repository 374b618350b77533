"""Landsat-4/5 MSS scene geometry and the partial derivatives mu of Levine (1981, eq 1).

A frame point is imaged at time t (from the scene centre) and scan angle theta of the MSS
cross-track scanning mirror. The spacecraft flies the nominal orbit of the WRS-2 path
(:class:`~gtsam_mig.landsat.som.LandsatOrbit`: circular, 705 km, 98.2 deg, the orbit of PROJ's
``+proj=lsat``); its orbital frame is radial r (geocentric), cross-track c (to the right of the
Earth-fixed motion) and along-track a = r x c. The look vector at scan angle theta is
-cos(theta) r + sin(theta) c: at theta = 0 it sees the sub-satellite point, the SOM's ground
track.

The deviations delta of eq (1), in Levine's order and units:
P pitch, R roll, Y yaw (microradians; rotations about c, a and -r) and AT, CT, RAD position
offsets along a, c, r (metres). mu = dX/d(delta) (2 x 6) of the local SOM coordinates
X = (cross-track, along-track) of the ground point seen at (t, theta), by central differences
through the whole chain: orbit -> look vector -> ray/ellipsoid intersection -> pyproj geodetic ->
pyproj SOM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.errors import ConvergenceError, InputError, OutsideImageError
from gtsam_mig.frames import ECEF, GEODETIC, intersect_ellipsoid, transform
from gtsam_mig.landsat.som import SceneFrame
from gtsam_mig.validation import finite_array

#: Levine's deviation names, in the order of Table 1.
DEVIATIONS = ("P", "R", "Y", "AT", "CT", "RAD")
UNITS = {"P": "urad", "R": "urad", "Y": "urad", "AT": "m", "CT": "m", "RAD": "m"}
#: Table 2: initial uncertainties (1 sigma) of the deviations (urad, m) and their rates (per s).
TABLE2_DEVIATIONS = {"P": 350.0, "R": 350.0, "Y": 350.0, "AT": 550.0, "CT": 110.0, "RAD": 37.0}
TABLE2_RATES = {"P": 0.81, "R": 0.81, "Y": 0.81, "AT": 0.16, "CT": 0.065, "RAD": 0.65}

#: Central-difference steps: 10 urad (7 m on the ground) and 10 m. The SOM's round trip is good
#: to ~5 mm, far below the 7 m displacement, and mu is linear to 1e-5 over the step.
_STEPS = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 10.0])
_ANGLE = np.array([1e-6, 1e-6, 1e-6, 0.0, 0.0, 0.0])  # urad -> rad
_LENGTH = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])


def _rotate(vectors: NDArray[np.float64], rotation: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rodrigues rotation of (m, 3) vectors by (m, 3) rotation vectors (radians)."""
    angle = np.linalg.norm(rotation, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(angle > 0, rotation / angle, 0.0)
    cos, sin = np.cos(angle), np.sin(angle)
    return vectors * cos + np.cross(axis, vectors) * sin + axis * np.sum(axis * vectors, axis=1, keepdims=True) * (1 - cos)


@dataclass(frozen=True)
class MSSGeometry:
    """The imaging geometry of one MSS scene.

    Attributes
    ----------
    scene : SceneFrame
    swath : float
        Cross-track width of the frame (m).
    length : float
        Along-track length of the frame (m); 170 km is ~25 s of flight.
    """

    scene: SceneFrame = SceneFrame()
    swath: float = 185e3
    length: float = 170e3

    @property
    def half_size(self) -> NDArray[np.float64]:
        """Half the frame: (cross-track, along-track) metres."""
        return np.array([self.swath / 2, self.length / 2])

    @property
    def duration(self) -> float:
        """Seconds of flight over the frame."""
        return self.length / self.scene.ground_speed

    def corners(self) -> NDArray[np.float64]:
        """The four frame corners (4, 2) in local SOM metres."""
        h = self.half_size
        return np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]]])

    def grid(self, n: int = 15) -> NDArray[np.float64]:
        """An n x n grid of frame points (n^2, 2), corners included (sec III)."""
        u = np.linspace(-1, 1, n) * self.half_size[0]
        v = np.linspace(-1, 1, n) * self.half_size[1]
        return np.array([[a, b] for b in v for a in u])

    def contains(self, points: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """Which local points lie inside the frame shrunk by `margin` metres."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return np.all(np.abs(p) <= self.half_size - margin, axis=1)

    def _spacecraft(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Nominal spacecraft position and orbital frame (a, c, r), ECEF, at times t (s)."""
        orbit = self.scene.orbit
        dt = 0.5
        u = self.scene.centre_u + orbit.mean_motion * np.concatenate([t, t - dt, t + dt])
        position = orbit.position(u)
        m = len(t)
        r = position[:m] / np.linalg.norm(position[:m], axis=1, keepdims=True)
        motion = position[2 * m :] - position[m : 2 * m]
        c = np.cross(motion, r)
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        a = np.cross(r, c)
        return position[:m], a, c, r

    def image(self, t: ArrayLike, theta: ArrayLike, deviations: ArrayLike | None = None) -> NDArray[np.float64]:
        """Local SOM (X1, X2) of the ground point seen at times t, scan angles theta (rad).

        Parameters
        ----------
        deviations : (m, 6) or (6,), optional
            P, R, Y (urad), AT, CT, RAD (m); zero by default.

        Raises
        ------
        OutsideImageError
            When a look misses the Earth.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        theta = np.broadcast_to(np.asarray(theta, dtype=float), t.shape)
        delta = np.zeros((len(t), 6)) if deviations is None else np.broadcast_to(np.asarray(deviations, dtype=float), (len(t), 6))
        position, a, c, r = self._spacecraft(t)
        look = -np.cos(theta)[:, None] * r + np.sin(theta)[:, None] * c
        rotation = (delta[:, 0:1] * c + delta[:, 1:2] * a - delta[:, 2:3] * r) * 1e-6
        look = _rotate(look, rotation)
        origin = position + delta[:, 3:4] * a + delta[:, 4:5] * c + delta[:, 5:6] * r
        lon, lat, _ = transform(intersect_ellipsoid(origin, look, 0.0), ECEF, GEODETIC).T
        return self.scene.to_local(lon, lat)

    def time_and_angle(self, points: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(t, theta) at which the nominal geometry images local frame points (m, 2).

        Newton's method on X(t, theta) = point from t = X2 / v, theta = atan(X1 / H).

        Raises
        ------
        OutsideImageError
            For points outside the frame.
        ConvergenceError
            When Newton's method does not reach 1 mm.
        """
        p = finite_array(np.atleast_2d(points), (None, 2), "frame points")
        outside = ~self.contains(p, margin=-1e-6 * self.swath)
        if np.any(outside):
            raise OutsideImageError(f"frame point {p[np.argmax(outside)].tolist()} lies outside the {self.swath / 1e3:g} x {self.length / 1e3:g} km frame")
        t = p[:, 1] / self.scene.ground_speed
        theta = np.arctan2(p[:, 0], self.scene.orbit.altitude)
        for _ in range(8):
            x = self.image(np.concatenate([t, t + 1e-3, t]), np.concatenate([theta, theta, theta + 1e-7]))
            m = len(t)
            now, dt, dth = x[:m], (x[m : 2 * m] - x[:m]) / 1e-3, (x[2 * m :] - x[:m]) / 1e-7
            jac = np.stack([dt, dth], axis=-1)
            step = np.linalg.solve(jac, (p - now)[:, :, None])[:, :, 0]
            t, theta = t + step[:, 0], theta + step[:, 1]
            if np.max(np.abs(p - now)) < 1e-3:
                return t, theta
        raise ConvergenceError("frame point to (time, scan angle) did not converge to 1 mm")

    def partials(self, points: ArrayLike, names: tuple[str, ...] = DEVIATIONS) -> NDArray[np.float64]:
        """mu (m, 2, l): d(X1, X2)/d(deviations `names`) at frame points, fixed (t, theta).

        Units: metres per microradian (P, R, Y), metres per metre (AT, CT, RAD).
        """
        unknown = set(names) - set(DEVIATIONS)
        if unknown:
            raise InputError(f"unknown deviations {sorted(unknown)}; known: {DEVIATIONS}")
        t, theta = self.time_and_angle(points)
        m = len(t)
        columns = [DEVIATIONS.index(name) for name in names]
        steps = np.zeros((2 * len(columns), 6))
        for k, j in enumerate(columns):
            steps[2 * k, j], steps[2 * k + 1, j] = _STEPS[j], -_STEPS[j]
        delta = np.repeat(steps, m, axis=0)
        x = self.image(np.tile(t, len(steps)), np.tile(theta, len(steps)), delta).reshape(len(steps), m, 2)
        mu = (x[0::2] - x[1::2]) / (2 * _STEPS[columns][:, None, None])
        return np.transpose(mu, (1, 2, 0))
