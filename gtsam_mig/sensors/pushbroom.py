"""A physical pushbroom (linescan) sensor model with the 18 adjustable parameters of MIG.

Settergren & Merickel (2017), sec 2.1 and 2.3: the image of line y was taken at time
t = t_first + y / line_rate by a linear detector array in the focal plane of a camera whose
position and attitude come from sampled ephemeris and attitude; MIG adjusts 18 parameters:
position, velocity and acceleration offsets in the orbital frame (along-track a, cross-track c,
radial r), and roll, pitch, yaw offsets (about a, c, r), their rates and accelerations.

Ground-to-image (the function MIG linearises) for an ECEF ground point X:

1. Solve for the line time t at which X lies in the detector's plane: the focal-plane
   along-track coordinate x_fp(t) of X equals the array's DETORIGINX. Newton's method on
   f(t) = (x_fp(t) - x0) / pitch (detector pixels), with the derivative from a one-line
   difference (a physical step, never a tiny one) and the stopping rule on the *line step*
   |delta line| < 1e-7, with step halving on overshoot: the failures of usgscsm issues #433
   (a stopping rule on f that can stop early or iterate on noise with WorldView's ~2e6-pixel
   focal length) and #357 (overshooting steps) cannot occur.
2. The sample from the focal-plane across-track coordinate: (y0 - y_fp) / pitch.

The direction to X is the *apparent* one, corrected for (each switchable in
:class:`Corrections`): atmospheric refraction (X seen displaced away from nadir by
D = (n0 - 1) H tan z sec^2 z exp(-h / H), the plane-parallel bending of an exponential
atmosphere), light time (the Earth turns by omega |X - S| / c while the light travels) and
velocity aberration (the sensor moves at v + omega x S in the inertial frame: u' = u + v/c).
Together they move a WorldView-1 pixel by ~26 pixels; without them the model disagrees with the
file's own RPC by that much (see the validation test).

Image coordinates are (x, y) = (sample, line), zero-based. The ground frame is ECEF: the model
is Earth's by nature (WGS84 heights, the Earth's rotation and atmosphere in its corrections), so
its :attr:`PushbroomModel.crs` is always EPSG:4978 and a frame on another body refuses it
(:func:`gtsam_mig.geodesy.bodies.common_body`); planetary linescan cameras are the CSM model's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from gtsam_mig.geodesy.frames import ECEF, GEODETIC, WGS84_A, WGS84_E2, intersect_ellipsoid, transform
from gtsam_mig.plumbing.errors import ConvergenceError, InputError, OutsideImageError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array
from gtsam_mig.sensors.base import Projection, SensorModel, SensorStack, StackProjection

N_PARAMETERS = 18
PARAMETER_NAMES = tuple(
    f"{quantity} {axis}"
    for quantity in ("position", "velocity", "acceleration")
    for axis in ("along", "cross", "radial")
) + tuple(
    f"{angle}{suffix}" for suffix in ("", " rate", " acceleration") for angle in ("roll", "pitch", "yaw")
)
#: Units of the parameters, in the order of :data:`PARAMETER_NAMES`.
PARAMETER_UNITS = ("m",) * 3 + ("m/s",) * 3 + ("m/s^2",) * 3 + ("rad",) * 3 + ("rad/s",) * 3 + ("rad/s^2",) * 3
#: The paper's error model (sec 2.3): 1 m, 0.1 m/s, 0.01 m/s^2; 5 urad, 0.5 urad/s, 0.05 urad/s^2.
PAPER_PARAMETER_SIGMAS = np.repeat([1.0, 0.1, 0.01, 5e-6, 0.5e-6, 0.05e-6], 3)

#: Central-difference steps of the sensor partials A, per parameter (m, m/s, m/s^2, rad, rad/s,
#: rad/s^2). g is linear in the rate and acceleration terms to ~1e-9 over these steps and smooth
#: in the rest (truncation O(step^2)); each moves the image by up to a pixel or two, far above
#: the line-time tolerance, so the quotient's rounding stays below 1e-7 pixel per unit.
PARAMETER_STEPS = np.repeat([1.0, 1.0, 1.0, 1e-6, 1e-6, 1e-6], 3)
#: Central-difference step of the ground partials B (m).
GROUND_STEP = 1.0

SPEED_OF_LIGHT = 299_792_458.0
EARTH_ROTATION = 7.2921150e-5  # rad/s (IERS)
#: Refractivity n0 - 1 of sea-level air (15 C, 1013.25 hPa, 550 nm; Ciddor 1996) and the density
#: scale height (m) of the lower atmosphere.
REFRACTIVITY = 2.77e-4
SCALE_HEIGHT = 8400.0

#: Line-time iteration: stop when the line step is below this (lines, ~50 nm on the ground; the
#: focal-plane offset itself is computed to ~1e-9 pixel); at most MAX_ITERATIONS steps.
LINE_TOLERANCE = 1e-7
MAX_ITERATIONS = 40


@dataclass(frozen=True, eq=False)
class Ephemeris:
    """Sampled ECEF positions and velocities, interpolated by cubic Hermite.

    Cubic Hermite uses the samples' own velocities, is C^1, and its error bound
    h^4 |r''''| / 384 is ~1e-14 m for 0.02 s samples of a low orbit (|r''''| ~ omega^4 r); a
    high-order Lagrange fit through positions alone gains nothing and rings near the ends.

    Attributes
    ----------
    times : (K,)
        Seconds from the model's epoch, strictly increasing.
    positions, velocities : (K, 3)
    covariances : (K, 3, 3) or None
        Position covariance of each sample (m^2).
    """

    times: NDArray[np.float64]
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    covariances: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        times = finite_array(self.times, (None,), "ephemeris times")
        if len(times) < 2 or np.any(np.diff(times) <= 0):
            raise InputError("ephemeris times must be at least two, strictly increasing")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "positions", finite_array(self.positions, (len(times), 3), "ephemeris positions"))
        object.__setattr__(self, "velocities", finite_array(self.velocities, (len(times), 3), "ephemeris velocities"))
        if self.covariances is not None:
            object.__setattr__(self, "covariances", finite_array(self.covariances, (len(times), 3, 3), "ephemeris covariances"))

    @property
    def span(self) -> tuple[float, float]:
        return float(self.times[0]), float(self.times[-1])

    def at(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions and velocities (m, 3) at times t (m,)."""
        i = np.clip(np.searchsorted(self.times, t) - 1, 0, len(self.times) - 2)
        h = self.times[i + 1] - self.times[i]
        s = ((t - self.times[i]) / h)[:, None]
        p0, p1 = self.positions[i], self.positions[i + 1]
        v0, v1 = self.velocities[i] * h[:, None], self.velocities[i + 1] * h[:, None]
        s2, s3 = s * s, s * s * s
        position = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * v1
        velocity = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * v1) / h[:, None]
        return position, velocity

    def covariance_at(self, t: float) -> NDArray[np.float64] | None:
        """Position covariance at t, linearly interpolated between samples."""
        if self.covariances is None:
            return None
        i = int(np.clip(np.searchsorted(self.times, t) - 1, 0, len(self.times) - 2))
        w = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        return (1 - w) * self.covariances[i] + w * self.covariances[i + 1]


@dataclass(frozen=True, eq=False)
class Attitude:
    """Sampled body-to-ECEF rotations, interpolated by slerp.

    Attributes
    ----------
    times : (J,)
    quaternions : (J, 4)
        (q1, q2, q3, q4) with q4 the scalar part, unit norm, rotating body vectors into ECEF.
    covariances : (J, 4, 4) or None
        Covariance of the quaternion components.
    """

    times: NDArray[np.float64]
    quaternions: NDArray[np.float64]
    covariances: NDArray[np.float64] | None = None
    _slerp: Slerp = field(init=False, repr=False)

    def __post_init__(self) -> None:
        times = finite_array(self.times, (None,), "attitude times")
        if len(times) < 2 or np.any(np.diff(times) <= 0):
            raise InputError("attitude times must be at least two, strictly increasing")
        q = finite_array(self.quaternions, (len(times), 4), "attitude quaternions")
        norm = np.linalg.norm(q, axis=1)
        if np.any(np.abs(norm - 1.0) > 1e-6):
            k = int(np.argmax(np.abs(norm - 1.0)))
            raise InputError(f"attitude quaternion {k} is not a unit quaternion (norm {norm[k]:.9f})")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "quaternions", q / norm[:, None])
        if self.covariances is not None:
            object.__setattr__(self, "covariances", finite_array(self.covariances, (len(times), 4, 4), "attitude covariances"))
        object.__setattr__(self, "_slerp", Slerp(times, Rotation.from_quat(q / norm[:, None])))

    @property
    def span(self) -> tuple[float, float]:
        return float(self.times[0]), float(self.times[-1])

    def at(self, t: NDArray[np.float64]) -> Rotation:
        return self._slerp(t)

    def angle_covariance_at(self, t: float) -> NDArray[np.float64] | None:
        """Covariance (3x3, rad^2) of the small body-frame rotation of the quaternion at t.

        For q = q_nominal (x) dq, the rotation vector is 2 dq_vec; to first order
        dq_vec = Xi(q)' d(q) with Xi(q) = [[q4 I + [q_v]x], [-q_v']] (4x3), so the covariance is
        4 Xi' C_q Xi.
        """
        if self.covariances is None:
            return None
        i = int(np.clip(np.searchsorted(self.times, t) - 1, 0, len(self.times) - 2))
        w = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        cq = (1 - w) * self.covariances[i] + w * self.covariances[i + 1]
        x, y, z, s = self.at(np.array([t])).as_quat()[0]
        xi = np.array([[s, -z, y], [z, s, -x], [-y, x, s], [-x, -y, -z]])
        return 4.0 * xi.T @ cq @ xi


@dataclass(frozen=True)
class LinearArrayCamera:
    """A linear detector array in the focal plane (DigitalGlobe GEO conventions, millimetres).

    Detector sample s sits at focal-plane (x, y) = (x0, y0) + s pitch (sin(rot), -cos(rot)); the
    camera looks along +z, with the look vector (x, y, principal_distance) in the camera frame.
    `perspective_center` is the camera's offset from the ephemeris point in the body frame (m).
    """

    principal_distance: float
    origin_x: float
    origin_y: float
    pitch: float
    n_samples: int
    rotation_angle: float = 0.0
    camera_to_body: Rotation = field(default_factory=Rotation.identity)
    perspective_center: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "perspective_center", finite_array(self.perspective_center, (3,), "perspective centre"))
        for name in ("principal_distance", "pitch"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise InputError(f"camera {name} must be positive, got {getattr(self, name)}")
        if self.n_samples <= 0:
            raise InputError(f"the detector array needs samples, got {self.n_samples}")

    def sample_of(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Focal-plane (x, y) -> (sample, across-array offset from the array line in pixels)."""
        dx, dy = x - self.origin_x, y - self.origin_y
        s, c = np.sin(self.rotation_angle), np.cos(self.rotation_angle)
        return (s * dx - c * dy) / self.pitch, (c * dx + s * dy) / self.pitch

    def focal_plane(self, sample: NDArray[np.float64]) -> NDArray[np.float64]:
        """Sample -> focal-plane (x, y) (m, 2)."""
        s, c = np.sin(self.rotation_angle), np.cos(self.rotation_angle)
        return np.column_stack([self.origin_x + sample * self.pitch * s, self.origin_y - sample * self.pitch * c])


@dataclass(frozen=True)
class Corrections:
    """Which physical corrections of the line of sight the model applies."""

    aberration: bool = True
    light_time: bool = True
    refraction: bool = True


def refraction_displacement(zenith: NDArray[np.float64], height: NDArray[np.float64]) -> NDArray[np.float64]:
    """D (m): how far from the true ground point the straight apparent ray lands, away from nadir.

    A plane-parallel atmosphere with refractivity (n0 - 1) exp(-h / H) bends a ray of zenith
    angle z by (n - 1) tan z; integrating the horizontal offset over height gives
    D = (n0 - 1) H exp(-h / H) tan z sec^2 z (~1.3 m at z = 26 deg).
    """
    return REFRACTIVITY * SCALE_HEIGHT * np.exp(-height / SCALE_HEIGHT) * np.tan(zenith) / np.cos(zenith) ** 2


def _ellipsoid_normal(points: NDArray[np.float64]) -> NDArray[np.float64]:
    n = points * np.array([1.0, 1.0, 1.0 / (1.0 - WGS84_E2)])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _surface(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Ellipsoid normals and ellipsoidal heights of ECEF points."""
    return _ellipsoid_normal(points), transform(points, ECEF, GEODETIC)[:, 2]


def rotate_z(angle: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotate vectors v (m, 3) about the z axis by angles (m,): the Earth's turn during light time."""
    c, s = np.cos(angle), np.sin(angle)
    return np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]])


class PushbroomGeometry:
    """The fixed part of a pushbroom model: orbit, attitude, camera, timing, corrections.

    Parameters
    ----------
    ephemeris : Ephemeris
    attitude : Attitude
    camera : LinearArrayCamera
    first_line_time : float
        Time of line 0 (s from the epoch).
    line_rate : float
        Lines per second.
    n_lines : int
    reference_time : float, optional
        Origin of the parameters' time polynomials; default the image's middle line.
    corrections : Corrections
    name : str
    """

    def __init__(
        self,
        ephemeris: Ephemeris,
        attitude: Attitude,
        camera: LinearArrayCamera,
        first_line_time: float,
        line_rate: float,
        n_lines: int,
        reference_time: float | None = None,
        corrections: Corrections = Corrections(),
        name: str = "",
    ):
        if not np.isfinite(line_rate) or line_rate <= 0:
            raise InputError(f"line rate must be positive, got {line_rate}")
        if n_lines <= 0:
            raise InputError(f"the image needs lines, got {n_lines}")
        self.ephemeris, self.attitude, self.camera = ephemeris, attitude, camera
        self.first_line_time, self.line_rate, self.n_lines = float(first_line_time), float(line_rate), int(n_lines)
        self.corrections, self.name = corrections, name
        last = self.first_line_time + (self.n_lines - 1) / self.line_rate
        low = max(ephemeris.span[0], attitude.span[0])
        high = min(ephemeris.span[1], attitude.span[1])
        if self.first_line_time < low or last > high:
            raise InputError(
                f"the image lines span {self.first_line_time:.4f}..{last:.4f} s, outside the ephemeris/attitude span "
                f"{low:.4f}..{high:.4f} s"
            )
        self.span = (low, high)
        self.reference_time = 0.5 * (self.first_line_time + last) if reference_time is None else float(reference_time)

    def with_corrections(self, corrections: Corrections) -> PushbroomGeometry:
        """The same geometry with other line-of-sight corrections."""
        return PushbroomGeometry(
            self.ephemeris, self.attitude, self.camera, self.first_line_time, self.line_rate, self.n_lines,
            self.reference_time, corrections, self.name,
        )

    def orbital_frame(self, position: NDArray[np.float64], velocity: NDArray[np.float64]) -> NDArray[np.float64]:
        """(m, 3, 3): rows a (along), c (cross), r (radial) in ECEF."""
        r = position / np.linalg.norm(position, axis=1, keepdims=True)
        c = np.cross(r, velocity)
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        a = np.cross(c, r)
        return np.stack([a, c, r], axis=1)

    def state(self, t: NDArray[np.float64], p: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Adjusted camera position, velocity (m, 3) and camera-to-ECEF rotations (m, 3, 3) at t."""
        if np.any(t < self.span[0]) or np.any(t > self.span[1]):
            bad = t[(t < self.span[0]) | (t > self.span[1])][0]
            raise InputError(f"time {bad:.4f} s is outside the ephemeris/attitude span {self.span[0]:.4f}..{self.span[1]:.4f} s")
        position, velocity = self.ephemeris.at(t)
        frame = self.orbital_frame(position, velocity)
        tau = (t - self.reference_time)[:, None]
        offset = p[:, 0:3] + p[:, 3:6] * tau + 0.5 * p[:, 6:9] * tau * tau
        rate = p[:, 3:6] + p[:, 6:9] * tau
        angles = p[:, 9:12] + p[:, 12:15] * tau + 0.5 * p[:, 15:18] * tau * tau
        position = position + np.einsum("mij,mi->mj", frame, offset)
        velocity = velocity + np.einsum("mij,mi->mj", frame, rate)
        body = Rotation.from_rotvec(np.einsum("mij,mi->mj", frame, angles)) * self.attitude.at(t)
        if np.any(self.camera.perspective_center):
            position = position + body.apply(self.camera.perspective_center)
        return position, velocity, (body * self.camera.camera_to_body).as_matrix()

    def apparent_direction(
        self, ground: NDArray[np.float64], position: NDArray[np.float64], velocity: NDArray[np.float64],
        surface: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    ) -> NDArray[np.float64]:
        """Unit direction (ECEF) in which the sensor at `position` sees `ground` (module docstring).

        `surface` is the ellipsoid normal and height of the ground points, when already known.
        """
        target = ground
        if self.corrections.refraction:
            normal, height = _surface(ground) if surface is None else surface
            line = position - ground
            up = np.sum(line * normal, axis=1)
            horizontal = line - up[:, None] * normal
            length = np.linalg.norm(horizontal, axis=1, keepdims=True)
            zenith = np.arctan2(length[:, 0], up)
            away = -horizontal / np.where(length > 0, length, 1.0)
            target = ground + refraction_displacement(zenith, height)[:, None] * away
        if self.corrections.light_time:
            delay = np.linalg.norm(target - position, axis=1) / SPEED_OF_LIGHT
            target = rotate_z(-EARTH_ROTATION * delay, target)
        u = target - position
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        if self.corrections.aberration:
            inertial = velocity + EARTH_ROTATION * np.column_stack([-position[:, 1], position[:, 0], np.zeros(len(position))])
            u = u + inertial / SPEED_OF_LIGHT
            u /= np.linalg.norm(u, axis=1, keepdims=True)
        return u

    def _focal_plane(
        self, ground: NDArray[np.float64], t: NDArray[np.float64], p: NDArray[np.float64],
        surface: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(sample, offset from the detector line in pixels) of ground points seen at times t."""
        position, velocity, body = self.state(t, p)
        u = np.einsum("mji,mj->mi", body, self.apparent_direction(ground, position, velocity, surface))
        if np.any(u[:, 2] <= 0):
            raise OutsideImageError("the ground point is behind the sensor")
        f = self.camera.principal_distance
        return self.camera.sample_of(f * u[:, 0] / u[:, 2], f * u[:, 1] / u[:, 2])

    def ground_to_image(self, ground: NDArray[np.float64], p: NDArray[np.float64], check_bounds: bool = True) -> NDArray[np.float64]:
        """(sample, line) (m, 2) of ECEF ground points under parameters p (m, 18).

        Raises
        ------
        OutsideImageError
            Behind the sensor, or (with `check_bounds`) outside the image's lines or samples.
        ConvergenceError
            The line-time iteration did not meet its stopping rule.
        InputError
            The solution needs times outside the ephemeris span.
        """
        m = len(ground)
        surface = _surface(ground) if self.corrections.refraction else None

        def offset(points: NDArray[np.intp], times: NDArray[np.float64]) -> NDArray[np.float64]:
            sub = None if surface is None else (surface[0][points], surface[1][points])
            return self._focal_plane(ground[points], times, p[points], sub)[1]

        step = 1.0 / self.line_rate
        low, high = self.span[0], self.span[1] - step
        t = np.full(m, self.first_line_time + 0.5 * (self.n_lines - 1) * step)
        everyone = np.arange(m)
        f = offset(everyone, t)
        active = everyone
        for _ in range(MAX_ITERATIONS):
            slope = (offset(active, t[active] + step) - f[active]) / step
            if np.any(slope == 0) or not np.all(np.isfinite(slope)):
                raise ConvergenceError("the ground point does not cross the detector line")
            delta = -f[active] / slope
            new = np.clip(t[active] + delta, low, high)
            f_new = offset(active, new)
            # overshoot guard (usgscsm #357): halve the step while it makes things worse
            worse = (np.abs(f_new) > np.abs(f[active])) & (np.abs(f[active]) > 1e-10)
            for _ in range(30):
                if not np.any(worse):
                    break
                delta[worse] *= 0.5
                new[worse] = np.clip(t[active][worse] + delta[worse], low, high)
                f_new[worse] = offset(active[worse], new[worse])
                worse = (np.abs(f_new) > np.abs(f[active])) & (np.abs(f[active]) > 1e-10)
            moved = np.abs(new - t[active]) * self.line_rate
            t[active], f[active] = new, f_new
            stuck = ((new <= low) | (new >= high)) & (np.abs(f_new) > 1e-3)
            if np.any(stuck):
                raise InputError(
                    "the ground point would be imaged outside the ephemeris/attitude span: it is far outside the image"
                )
            active = active[moved >= LINE_TOLERANCE]
            if len(active) == 0:
                break
        else:
            raise ConvergenceError(f"ground-to-image line time did not converge in {MAX_ITERATIONS} iterations")
        sample, _ = self._focal_plane(ground, t, p, surface)
        line = (t - self.first_line_time) * self.line_rate
        image = np.column_stack([sample, line])
        if check_bounds:
            self.check_bounds(image)
        return image

    def check_bounds(self, image: NDArray[np.float64]) -> None:
        """Raise OutsideImageError when an image point is outside the lines and samples."""
        sample, line = image[:, 0], image[:, 1]
        outside = (line < -0.5) | (line > self.n_lines - 0.5) | (sample < -0.5) | (sample > self.camera.n_samples - 0.5)
        if np.any(outside):
            k = int(np.argmax(outside))
            raise OutsideImageError(
                f"ground point projects to (sample {sample[k]:.1f}, line {line[k]:.1f}), outside the "
                f"{self.camera.n_samples} x {self.n_lines} image {self.name}"
            )

    def straight_ray(self, image: NDArray[np.float64], p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Sensor position and uncorrected look direction (ECEF) of image points (m, 2)."""
        t = self.first_line_time + image[:, 1] / self.line_rate
        position, _, body = self.state(t, p)
        xy = self.camera.focal_plane(image[:, 0])
        look = np.column_stack([xy, np.full(len(xy), self.camera.principal_distance)])
        look = np.einsum("mij,mj->mi", body, look)
        return position, look / np.linalg.norm(look, axis=1, keepdims=True)


class PushbroomModel(SensorModel):
    """A pushbroom image: a :class:`PushbroomGeometry` with its nominal parameter values.

    Parameters
    ----------
    geometry : PushbroomGeometry
    parameters : (18,), optional
        The model's own parameter values (zero: the geometry as delivered). The synthetic testbed
        builds a thousand models as one geometry with different values.
    parameter_covariance : (18, 18), optional
        C_p of the corrections p (positive semidefinite); default the paper's error model.
    reference_height : float
        A typical ellipsoidal height of the scene (m), where rays are sampled for seeding.
    """

    crs = ECEF

    def __init__(
        self,
        geometry: PushbroomGeometry,
        parameters: ArrayLike | None = None,
        parameter_covariance: ArrayLike | None = None,
        reference_height: float = 0.0,
    ):
        self.geometry = geometry
        self._reference_height = float(reference_height)
        self.parameters = np.zeros(N_PARAMETERS) if parameters is None else finite_array(parameters, (N_PARAMETERS,), "parameters")
        covariance = np.diag(PAPER_PARAMETER_SIGMAS**2) if parameter_covariance is None else parameter_covariance
        self._covariance = covariance_matrix(covariance, N_PARAMETERS, "parameter_covariance", allow_singular=True)

    @property
    def n_parameters(self) -> int:
        return N_PARAMETERS

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._covariance

    @property
    def reference_height(self) -> float:
        return self._reference_height

    def with_parameters(self, parameters: ArrayLike, parameter_covariance: ArrayLike | None = None) -> PushbroomModel:
        """The same image with other nominal parameter values (and covariance)."""
        cov = self._covariance if parameter_covariance is None else parameter_covariance
        return PushbroomModel(self.geometry, parameters, cov, self._reference_height)

    def _parameters(self, parameters: ArrayLike | None, m: int) -> NDArray[np.float64]:
        return np.broadcast_to(self.parameters + self.checked_parameters(parameters), (m, N_PARAMETERS)).copy()

    def ground_to_image(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        array = np.asarray(ground, dtype=float)
        points = finite_array(np.atleast_2d(array), (None, 3), "ground points (ECEF)")
        image = self.geometry.ground_to_image(points, self._parameters(parameters, len(points)))
        return image[0] if array.ndim == 1 else image

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        points = finite_array(ground, (None, 3), "ground points (ECEF)")
        image, b, a = _project_with_partials(self.geometry, points, self._parameters(parameters, len(points)))
        return Projection(image, b, a)

    def image_to_ground(self, image: ArrayLike, height: float, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        """ECEF point where the line of sight of `image` meets ellipsoidal `height` (Newton on g)."""
        target = finite_array(image, (2,), "image point")
        p = self._parameters(parameters, 1)
        return _image_to_ground(self.geometry, target[None, :], float(height), p)[0]

    @classmethod
    def stack(cls, models: Sequence[SensorModel]) -> SensorStack:
        return PushbroomStack(models)


def _project_with_partials(geometry: PushbroomGeometry, ground: NDArray[np.float64], p: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """g, B (m, 2, 3) and A (m, 2, 18) by central differences, all in one vectorised call."""
    m = len(ground)
    ground_steps = GROUND_STEP * np.vstack([np.eye(3), -np.eye(3)])
    param_steps = np.vstack([np.diag(PARAMETER_STEPS), -np.diag(PARAMETER_STEPS)])
    points = np.concatenate([ground[None], ground[None] + ground_steps[:, None, :], np.broadcast_to(ground, (36, m, 3))])
    params = np.concatenate([p[None], np.broadcast_to(p, (6, m, N_PARAMETERS)), p[None] + param_steps[:, None, :]])
    image = geometry.ground_to_image(points.reshape(-1, 3), params.reshape(-1, N_PARAMETERS), check_bounds=False)
    image = image.reshape(43, m, 2)
    b = ((image[1:4] - image[4:7]) / (2 * GROUND_STEP)).transpose(1, 2, 0)
    a = ((image[7:25] - image[25:43]) / (2 * PARAMETER_STEPS[:, None, None])).transpose(1, 2, 0)
    geometry.check_bounds(image[0])
    return image[0], b, a


#: Image-to-ground stops when the Newton step on the ground is below this (m): ~2e-7 pixel.
GROUND_TOLERANCE = 1e-7
#: Newton iterations of image-to-ground at most (it converges in 3-5 from the straight ray).
GROUND_ITERATIONS = 12


def _image_to_ground(geometry: PushbroomGeometry, image: NDArray[np.float64], height: float, p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Newton on g over (longitude, latitude) at exactly the ellipsoidal `height`, from the straight ray.

    The unknowns are geodetic, so every iterate is a point *at* `height` by construction (one
    geodetic -> ECEF evaluation, no ECEF -> geodetic round trip): re-projecting an ECEF iterate
    onto the height surface instead moves it by up to ~7e-7 m at 9 km (PROJ's inverse is iterative),
    more than the step tolerance, and the iteration then cycles without converging. The Jacobian
    is g's change per metre East and North (one-metre probes), and the step in metres is
    turned into degrees by the meridian and prime-vertical radii of curvature at the iterate.
    """
    origin, look = geometry.straight_ray(image, p)
    lonlat = transform(intersect_ellipsoid(origin, look, height), ECEF, GEODETIC)[:, :2]
    m = len(image)
    for _ in range(GROUND_ITERATIONS):
        ground = transform(np.column_stack([lonlat, np.full(m, height)]), GEODETIC, ECEF)
        lon, lat = np.radians(lonlat[:, 0]), np.radians(lonlat[:, 1])
        east = np.column_stack([-np.sin(lon), np.cos(lon), np.zeros(m)])
        north = np.column_stack([-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)])
        probes = np.concatenate([ground, ground + east, ground + north])
        g = geometry.ground_to_image(probes, np.concatenate([p, p, p]), check_bounds=False).reshape(3, m, 2)
        jac = np.stack([g[1] - g[0], g[2] - g[0]], axis=-1)  # pixels per metre East / North
        step = np.linalg.solve(jac, (image - g[0])[:, :, None])[:, :, 0]
        w = 1.0 - WGS84_E2 * np.sin(lat) ** 2
        prime_vertical = WGS84_A / np.sqrt(w) + height
        meridian = WGS84_A * (1.0 - WGS84_E2) / w**1.5 + height
        lonlat = lonlat + np.degrees(np.column_stack([step[:, 0] / (prime_vertical * np.cos(lat)), step[:, 1] / meridian]))
        if np.max(np.abs(step)) < GROUND_TOLERANCE:
            return transform(np.column_stack([lonlat, np.full(m, height)]), GEODETIC, ECEF)
    raise ConvergenceError(
        f"pushbroom image-to-ground did not converge in {GROUND_ITERATIONS} iterations at h = {height:g} m "
        f"(last step {np.max(np.abs(step)):.2e} m)"
    )


class PushbroomStack(SensorStack):
    """Pushbroom models evaluated together: one vectorised call per shared geometry."""

    def __init__(self, models: Sequence[SensorModel]):
        super().__init__(models)
        groups: dict[int, list[int]] = {}
        for i, model in enumerate(self.models):
            groups.setdefault(id(model.geometry), []).append(i)
        self._groups = [
            (np.array(idx), self.models[idx[0]].geometry, np.array([self.models[i].parameters for i in idx]))
            for idx in groups.values()
        ]
        self._covariances = np.array([m.parameter_covariance for m in self.models])

    def project(self, ground: NDArray[np.float64]) -> StackProjection:
        n = len(self.models)
        image, b, acat = np.empty((n, 2)), np.empty((n, 2, 3)), np.empty((n, 2, 2))
        a = np.empty((n, 2, N_PARAMETERS))
        for idx, geometry, params in self._groups:
            g, bb, aa = _project_with_partials(geometry, np.broadcast_to(ground, (len(idx), 3)).copy(), params)
            image[idx], b[idx], a[idx] = g, bb, aa
            acat[idx] = aa @ self._covariances[idx] @ np.transpose(aa, (0, 2, 1))
        return StackProjection(image, b, acat, tuple(a))

    def image_to_ground(self, images: NDArray[np.float64], height: float) -> NDArray[np.float64]:
        out = np.empty((len(self.models), 3))
        for idx, geometry, params in self._groups:
            out[idx] = _image_to_ground(geometry, images[idx], height, params)
        return out
