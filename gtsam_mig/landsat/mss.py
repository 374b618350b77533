"""Landsat-4/5 MSS scene geometry and the partial derivatives mu of Levine (1981, eq 1).

A frame point is imaged at time t (from the scene centre) and scan angle theta of the MSS
cross-track scanning mirror. The spacecraft flies the nominal orbit of the WRS-2 path
(:class:`~gtsam_mig.landsat.som.LandsatOrbit`: circular, 705 km, 98.2 deg, the orbit of PROJ's
``+proj=lsat``); its orbital (body) frame is radial r (geocentric), cross-track c (to the right
of the motion) and along-track a = r x c. The look vector at scan angle theta is
-cos(theta) r + sin(theta) c: at theta = 0 it sees the sub-satellite point, the SOM's ground
track.

**Which motion.** By default (``body_frame="earth_fixed"``) c is normal to the spacecraft's
*Earth-fixed* velocity, i.e. to the ground track, so pitch moves the image along the track and
roll across it. An attitude control that keeps the frame on the *inertial* velocity
(``body_frame="inertial"``: v + omega x p, omega the Earth's turn relative to the orbit plane)
is yawed from it by the skew between the orbit plane and the ground track (3.05 deg on WRS-2
row 34, 37.5 deg N; 3.85 deg at the equator): every image displacement turns by that angle against
the track, so pitch and roll each move the image partly along and partly across it (P and R mix;
Y and RAD turn by the same ~5%).

The deviations delta of eq (1), in Levine's order and units:
P pitch, R roll, Y yaw (microradians; rotations about c, a and -r) and AT, CT, RAD position
offsets along a, c, r (metres).

**mu is eq (1)'s**: X = X0 + mu delta, X the local SOM (cross-track, along-track) position at
which the systematically corrected image (the nominal geometry onto the h = 0 ellipsoid) shows a
ground point X0 of ellipsoidal height h when the spacecraft deviates by delta. With G_h(t,
theta, delta) the point of the h-raised ellipsoid seen at (t, theta), the point is seen where
G_h = X0, so mu = -J_0 J_h^-1 dG_h/d(delta) with J_h = dG_h/d(t, theta): central differences
through the whole chain orbit -> look vector -> ray/ellipsoid intersection
(:func:`gtsam_mig.geodesy.frames.intersect_ellipsoid`) -> pyproj geodetic -> pyproj SOM. At h = 0,
mu = -dG_0/d(delta). The displacement of a point at height h carries, besides mu delta, the
relief displacement X_nominal - X0 (:meth:`MSSGeometry.relief_displacement`, 72 m at the scan
edge for 500 m), which the h = 0 systematic correction leaves in the image.

(Before the heights entered, mu was dG_0/d(delta), the opposite sign: estimated deviations
changed sign, every error and standard deviation is unchanged.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.geodesy.frames import ECEF, GEODETIC, intersect_ellipsoid, transform
from gtsam_mig.landsat.som import SceneFrame
from gtsam_mig.plumbing.errors import ConvergenceError, InputError, OutsideImageError
from gtsam_mig.plumbing.validation import finite_array, finite_number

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
#: Central-difference steps in (t, theta) for J_h: 1 ms and 10 urad, ~7 m on the ground each.
_TANGENT_STEPS = np.array([1e-3, 1e-5])
BODY_FRAMES = ("earth_fixed", "inertial")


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
    body_frame : {"earth_fixed", "inertial"}
        Which velocity the along-track axis of the body frame follows (module docstring).
    """

    scene: SceneFrame = SceneFrame()
    swath: float = 185e3
    length: float = 170e3
    body_frame: str = "earth_fixed"

    def __post_init__(self) -> None:
        if not isinstance(self.scene, SceneFrame):
            raise InputError(f"scene must be a SceneFrame(lsat, path, row), got {type(self.scene).__name__}")
        for name in ("swath", "length"):
            finite_number(getattr(self, name), f"the frame's {name} (m)", minimum=0.0, strict=True)
        if not isinstance(self.body_frame, str) or self.body_frame not in BODY_FRAMES:
            raise InputError(f"body_frame must be one of {BODY_FRAMES}, got {self.body_frame!r}")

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
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 2:
            raise InputError(f"the grid needs an integer n >= 2 points per side, got {n!r}")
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
        motion = position[2 * m :] - position[m : 2 * m]  # Earth-fixed velocity x 2 dt
        if self.body_frame == "inertial":
            omega = orbit.rotation_ratio * orbit.mean_motion  # the Earth's turn relative to the orbit plane
            motion = motion + 2 * dt * np.cross([0.0, 0.0, omega], position[:m])
        c = np.cross(motion, r)
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        a = np.cross(r, c)
        return position[:m], a, c, r

    def image(
        self, t: ArrayLike, theta: ArrayLike, deviations: ArrayLike | None = None, heights: ArrayLike = 0.0
    ) -> NDArray[np.float64]:
        """Local SOM (X1, X2) of the ground point seen at times t, scan angles theta (rad): G_h.

        Parameters
        ----------
        deviations : (m, 6) or (6,), optional
            P, R, Y (urad), AT, CT, RAD (m); zero by default.
        heights : float or (m,)
            Ellipsoidal height (m) of the surface the looks meet; 0 by default.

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
        h = np.broadcast_to(np.asarray(heights, dtype=float), t.shape)
        lon, lat, _ = transform(intersect_ellipsoid(origin, look, h), ECEF, GEODETIC).T
        return self.scene.to_local(lon, lat)

    def _heights(self, heights: ArrayLike | None, m: int) -> NDArray[np.float64]:
        if heights is None:
            return np.zeros(m)
        h = finite_array(np.broadcast_to(np.asarray(heights, dtype=float), (m,)), (m,), "heights")
        if np.any(h < -500.0) or np.any(h > 9000.0):
            raise InputError(f"ellipsoidal heights must lie in [-500, 9000] m, got {h.min():g} .. {h.max():g}")
        return h

    def time_and_angle(
        self, points: ArrayLike, heights: ArrayLike | None = None, deviations: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(t, theta) at which the geometry images local frame points (m, 2) of height `heights`.

        Newton's method on G_h(t, theta, deviations) = point from t = X2 / v, theta = atan(X1 / H).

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
        m = len(p)
        h = np.tile(self._heights(heights, m), 3)
        delta = None if deviations is None else np.tile(np.broadcast_to(np.asarray(deviations, dtype=float), (m, 6)), (3, 1))
        t = p[:, 1] / self.scene.ground_speed
        theta = np.arctan2(p[:, 0], self.scene.orbit.altitude)
        for _ in range(8):
            x = self.image(np.concatenate([t, t + 1e-3, t]), np.concatenate([theta, theta, theta + 1e-7]), delta, h)
            now, dt, dth = x[:m], (x[m : 2 * m] - x[:m]) / 1e-3, (x[2 * m :] - x[:m]) / 1e-7
            jac = np.stack([dt, dth], axis=-1)
            step = np.linalg.solve(jac, (p - now)[:, :, None])[:, :, 0]
            t, theta = t + step[:, 0], theta + step[:, 1]
            if np.max(np.abs(p - now)) < 1e-3:
                return t, theta
        raise ConvergenceError("frame point to (time, scan angle) did not converge to 1 mm")

    def relief_displacement(self, points: ArrayLike, heights: ArrayLike | None = None) -> NDArray[np.float64]:
        """X_nominal - X0 (m, 2): where the h = 0 systematic correction puts points of height h.

        Zero at h = 0; ~h tan(incidence) cross-track, the incidence measured from the ellipsoid
        normal at the ground (72 m at the scan edge for 500 m: incidence 8.25 deg where the scan
        angle theta is 7.38 deg, so h tan(theta) would be 11% low). The scan angle is measured
        from the geocentric radial (the body frame's r), which leans 0.19 deg from the geodetic
        normal here: a raised point shifts ~3 mm per metre of height along track even at nadir.
        """
        p = finite_array(np.atleast_2d(points), (None, 2), "frame points")
        h = self._heights(heights, len(p))
        if not np.any(h):
            return np.zeros_like(p)
        t, theta = self.time_and_angle(p, h)
        return self.image(t, theta) - p

    def partials(
        self, points: ArrayLike, names: tuple[str, ...] = DEVIATIONS, heights: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """mu (m, 2, l): dX/d(deviations `names`) of eq (1) at frame points of height `heights`.

        Units: metres per microradian (P, R, Y), metres per metre (AT, CT, RAD). The image
        position of a fixed ground point (module docstring): -J_0 J_h^-1 dG_h/d(delta).
        """
        unknown = set(names) - set(DEVIATIONS)
        if unknown:
            raise InputError(f"unknown deviations {sorted(unknown)}; known: {DEVIATIONS}")
        p = finite_array(np.atleast_2d(points), (None, 2), "frame points")
        m = len(p)
        h = self._heights(heights, m)
        t, theta = self.time_and_angle(p, h)
        columns = [DEVIATIONS.index(name) for name in names]
        steps = np.zeros((2 * len(columns), 6))
        for k, j in enumerate(columns):
            steps[2 * k, j], steps[2 * k + 1, j] = _STEPS[j], -_STEPS[j]
        delta = np.repeat(steps, m, axis=0)
        x = self.image(np.tile(t, len(steps)), np.tile(theta, len(steps)), delta, np.tile(h, len(steps)))
        x = x.reshape(len(steps), m, 2)
        seen = np.transpose((x[0::2] - x[1::2]) / (2 * _STEPS[columns][:, None, None]), (1, 2, 0))  # dG_h/d(delta)
        if not np.any(h):
            return -seen
        return -self._tangent(t, theta, np.zeros(m)) @ np.linalg.solve(self._tangent(t, theta, h), seen)

    def _tangent(self, t: NDArray[np.float64], theta: NDArray[np.float64], h: NDArray[np.float64]) -> NDArray[np.float64]:
        """J_h = dG_h/d(t, theta) (m, 2, 2) by central differences."""
        dt, dth = _TANGENT_STEPS
        x = self.image(np.concatenate([t + dt, t - dt, t, t]), np.concatenate([theta, theta, theta + dth, theta - dth]),
                       None, np.tile(h, 4)).reshape(4, len(t), 2)
        return np.stack([(x[0] - x[1]) / (2 * dt), (x[2] - x[3]) / (2 * dth)], axis=-1)
