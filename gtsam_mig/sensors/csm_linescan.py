"""The Community Sensor Model linescan camera of USGS usgscsm (``USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL``).

Written from usgscsm's documentation and its ISD fields (``UsgsAstroLsSensorModel``); the ISD is
read by :mod:`gtsam_mig.sensors.csm_isd`. Image coordinates are returned in the package's order
(x, y) = (sample, line) but in **CSM's pixel convention**: the centre of the upper-left pixel is
(0.5, 0.5) (ISIS's (1, 1); so csm = isis - 0.5). Ground points are body-fixed Cartesian metres of
the ISD's body (:attr:`CsmLinescanModel.crs`, from :mod:`gtsam_mig.geodesy.bodies`).

The model, for image line L and sample s (Settergren & Merickel 2017, sec 2.1: g(p, X)):

1. **Time of a line** (the ISD's ``line_scan_rate`` blocks [start line L_k, start time T_k,
   integration time dt_k], times from ``center_ephemeris_time``): t = T_k + dt_k (L - L_k + 0.5)
   for the last block with L_k <= L.
2. **Sensor state**: positions, velocities and camera-to-body quaternions on uniform time grids
   (made by the reader as usgscsm makes them), interpolated by usgscsm's Lagrange scheme: 8 nodes
   around t, fewer (6, 4, 2) near the ends of the grid, each quaternion component separately and
   the result normalised.
3. **Adjustable parameters** (usgscsm's 16, all in metres or "scaled to metres"): the position is
   moved in the orbital frame of the nominal state (radial r = C/|C|, cross-track c = C x V/|C x V|,
   in-track i = c x r) by p0..p2 + (p3..p5 / T_half) (t - t_eph0), with t_eph0 the first ephemeris
   time and T_half half the image's duration. The camera look is rotated by
   E = Rz(kappa) Ry(phi) Rx(omega) with omega = (p6 + p9 n + p12 n^2) / H, phi = (p7 + p10 n + p13 n^2) / H,
   kappa = (p8 + p11 n + p14 n^2) / W, n = (t - t_quat0) / T_half, H the flying height and W the
   half swath (so 1 m of any angle parameter moves the ground by ~1 m); the focal length is
   f (1 - p15 / W). (usgscsm's own ground-to-image uses f + p15 instead, which is not the inverse
   of its image-to-ground; here both directions use f (1 - p15 / W).)
4. **Focal plane**: the ray X - C into the camera, u = f_adj (look_x, look_y) / look_z (look
   along +z), the ISD's distortion applied (:mod:`gtsam_mig.sensors.csm_distortion`), then
   ``focal2pixel_lines/samples`` (a0 + a1 x + a2 y), the detector centre, starting detector
   line/sample and summing: r = (line_d + line_centre - starting_line) / line_summing (the offset of
   the point from the detector line), s = (sample_d + sample_centre - starting_sample) / sample_summing.

Ground-to-image is the root L of r(t(L)) = 0 by usgscsm's secant line search started from a
projective approximation of the image (fitted to image-to-ground points, clamped to the image),
then s at that line. Its safeguards as in usgscsm (start clamped, a zero secant slope stops, an
iteration cap), but the stopping rule is on the *line step* (|delta L| < 1e-9), not on r
(usgscsm issue #433), and a cap reached raises ConvergenceError instead of a warning.

Image-to-ground at height h intersects the ray with the ellipsoid of semi-axes (a + h, a + h,
b + h), as usgscsm does: exact on the axes and off the true ellipsoidal height h elsewhere, by
2.4 mm per km of h at 18-23 N on Mars (the CTX images; see the tests).

Partials: B = dg/dX and A = dg/dp from the implicit function theorem at the root: with
G(L, X, p) = r, dL/dz = -G_z / G_L and ds/dz = s_z + s_L dL/dz; G_z and s_z analytic (the chain
through rotation, projection, distortion and the pixel map), G_L and s_L by a central
difference of 2e-3 line (inside one piece of the piecewise Lagrange interpolants).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.geodesy.bodies import Body
from gtsam_mig.plumbing.errors import ConvergenceError, InputError, OutsideImageError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array
from gtsam_mig.sensors.base import Projection, SensorModel, SensorStack, StackProjection
from gtsam_mig.sensors.csm_distortion import Distortion

N_PARAMETERS = 16
#: usgscsm's linescan parameters, in its order (UsgsAstroLsSensorModel::PARAMETER_NAME).
PARAMETER_NAMES = (
    "in-track position bias",
    "cross-track position bias",
    "radial position bias",
    "in-track velocity bias",
    "cross-track velocity bias",
    "radial velocity bias",
    "omega bias",
    "phi bias",
    "kappa bias",
    "omega rate",
    "phi rate",
    "kappa rate",
    "omega acceleration",
    "phi acceleration",
    "kappa acceleration",
    "focal length bias",
)
#: usgscsm: "all parameters are meters or scaled to meters".
PARAMETER_UNITS = ("m",) * N_PARAMETERS

#: Line search: stop when the line step is below this (lines); at most LINE_ITERATIONS steps
#: (usgscsm's cap is 15 secant steps after its two starting points).
LINE_TOLERANCE = 1e-9
LINE_ITERATIONS = 15
#: The search may leave the image by this many lines (a point just outside converges and is then
#: reported as outside, rather than stalling at the edge).
SEARCH_MARGIN_LINES = 64.0
#: How far (pixels) outside the image's edges [0, size] a point may project and still count as inside
#: (the round trip of an edge point lands within ~1e-12 of it, on either side).
BOUNDS_TOLERANCE = 1e-6
#: Half-step (lines) of the central difference giving G_L and s_L: small, because the Lagrange
#: interpolants' derivatives jump at the grid nodes (CTX attitude: every 64 lines) and a wide
#: difference straddling one gives an average slope; r's rounding (~1e-10 px) costs < 1e-7 of it.
LINE_STEP = 1e-3


def lagrange_interpolate(
    values: NDArray[np.float64], t0: float, dt: float, t: NDArray[np.float64]
) -> NDArray[np.float64]:
    """usgscsm's Lagrange interpolation of samples on a uniform grid t0 + k dt at times t (m,).

    8 nodes (index - 3 .. index + 4 around the interval [index, index + 1] holding t) where the grid
    allows, else 6, 4 or 2 (usgscsm's ``lagrangeInterp``); times off the grid extrapolate the end
    polynomial. `values` is (n, d); returns (m, d).
    """
    n = len(values)
    position = (t - t0) / dt
    index = np.clip(np.trunc(position).astype(np.intp), 0, n - 2)
    order = np.full(len(t), 2, dtype=np.intp)
    order[(index >= 1) & (index < n - 2)] = 4
    order[(index >= 2) & (index < n - 3)] = 6
    order[(index >= 3) & (index < n - 4)] = 8
    out = np.empty((len(t), values.shape[1]))
    for k in np.unique(order):
        rows = np.flatnonzero(order == k)
        first = index[rows] - k // 2 + 1
        u = position[rows] - first
        nodes = np.arange(k)
        # w_j = prod_{i != j} (u - i) / (j - i)
        differences = u[:, None] - nodes[None, :]
        weights = np.empty((len(rows), k))
        for j in range(k):
            others = nodes != j
            weights[:, j] = np.prod(differences[:, others], axis=1) / np.prod(j - nodes[others])
        out[rows] = np.einsum("mk,mkd->md", weights, values[first[:, None] + nodes[None, :]])
    return out


def quaternion_matrices(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (m, 3, 3) of quaternions (m, 4) stored (x, y, z, w), normalised first."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), w * w - x * x + y * y - z * z, 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), w * w - x * x - y * y + z * z], axis=1),
        ],
        axis=1,
    )


def euler_matrices(angles: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """E = Rz(kappa) Ry(phi) Rx(omega) (m, 3, 3) of (omega, phi, kappa) (m, 3), and dE/dangle (m, 3, 3, 3).

    usgscsm's ``calculateRotationMatrixFromEuler``: the attitude correction applied to camera looks.
    """
    ca, sa = np.cos(angles[:, 0]), np.sin(angles[:, 0])
    cb, sb = np.cos(angles[:, 1]), np.sin(angles[:, 1])
    cc, sc = np.cos(angles[:, 2]), np.sin(angles[:, 2])
    one, zero = np.ones_like(ca), np.zeros_like(ca)

    def stack(rows: list[list[NDArray[np.float64]]]) -> NDArray[np.float64]:
        return np.stack([np.stack(r, axis=1) for r in rows], axis=1)

    rx = stack([[one, zero, zero], [zero, ca, -sa], [zero, sa, ca]])
    ry = stack([[cb, zero, sb], [zero, one, zero], [-sb, zero, cb]])
    rz = stack([[cc, -sc, zero], [sc, cc, zero], [zero, zero, one]])
    drx = stack([[zero, zero, zero], [zero, -sa, -ca], [zero, ca, -sa]])
    dry = stack([[-sb, zero, cb], [zero, zero, zero], [-cb, zero, -sb]])
    drz = stack([[-sc, -cc, zero], [cc, -sc, zero], [zero, zero, zero]])
    e = rz @ ry @ rx
    de = np.stack([rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx], axis=1)
    return e, de


@dataclass(frozen=True, eq=False)
class LinescanGeometry:
    """The fixed part of a CSM linescan image: time model, sensor state grids, camera, body.

    Times are seconds from the image's ``center_ephemeris_time``; the state grids are usgscsm's
    uniform resamplings (see :func:`gtsam_mig.sensors.csm_isd.read_csm_isd`).

    Attributes
    ----------
    name, platform, sensor : str
    n_lines, n_samples : int
    scan_lines, scan_times, scan_periods : (k,)
        The ``line_scan_rate`` blocks: start line, start time (s from centre), integration time (s).
    center_time : float
        ``center_ephemeris_time`` (s past J2000, TDB).
    ephemeris_t0, ephemeris_dt : float
        First time and spacing of `positions` and `velocities`.
    positions, velocities : (n, 3)
        Body-fixed sensor positions (m) and velocities (m/s).
    quaternion_t0, quaternion_dt : float
    quaternions : (n, 4)
        Camera-to-body rotations, stored (x, y, z, w).
    focal_length : float
        mm.
    focal2pixel_lines, focal2pixel_samples : (3,)
        Detector line / sample = a0 + a1 x + a2 y of focal-plane (x, y) mm.
    detector_line_origin, detector_sample_origin : float
        ``detector_center``.
    starting_detector_line, starting_detector_sample : float
    line_summing, sample_summing : float
    distortion : RadialDistortion or TransverseDistortion
    body : Body
        The ellipsoid (``radii``) and its CRSs.
    height_range : (float, float)
        ``reference_height`` minimum and maximum (m).
    """

    name: str
    platform: str
    sensor: str
    n_lines: int
    n_samples: int
    scan_lines: NDArray[np.float64]
    scan_times: NDArray[np.float64]
    scan_periods: NDArray[np.float64]
    center_time: float
    ephemeris_t0: float
    ephemeris_dt: float
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    quaternion_t0: float
    quaternion_dt: float
    quaternions: NDArray[np.float64]
    focal_length: float
    focal2pixel_lines: NDArray[np.float64]
    focal2pixel_samples: NDArray[np.float64]
    detector_line_origin: float
    detector_sample_origin: float
    starting_detector_line: float
    starting_detector_sample: float
    line_summing: float
    sample_summing: float
    distortion: Distortion
    body: Body
    height_range: tuple[float, float]
    #: usgscsm's derived scales (``updateState``): ground sample distance (m), flying height (m),
    #: half swath (m), half the image's duration (s), and the image centre on the ellipsoid.
    #: +1 when the camera looks along +z of its frame (ray (x, y, f), CTX), -1 along -z (ray
    #: -(x, y, f), usgscsm's synthetic test cameras): usgscsm intersects the line either way and
    #: projects by f (look_x, look_y) / look_z, the same on both sides; here the side is fixed once,
    #: from the image centre, so that a ground point behind the camera is refused.
    look_sign: float = field(init=False)
    gsd: float = field(init=False)
    flying_height: float = field(init=False)
    half_swath: float = field(init=False)
    half_time: float = field(init=False)
    reference_point: NDArray[np.float64] = field(init=False)
    _projective: tuple[NDArray[np.float64], NDArray[np.float64], float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.n_lines < 1 or self.n_samples < 1:
            raise InputError(f"the image needs lines and samples, got {self.n_lines} x {self.n_samples}")
        if np.any(np.diff(self.scan_lines) <= 0) or np.any(self.scan_periods <= 0):
            raise InputError("line_scan_rate blocks need increasing start lines and positive integration times")
        if self.ephemeris_dt <= 0 or self.quaternion_dt <= 0 or len(self.positions) < 2 or len(self.quaternions) < 2:
            raise InputError("the sensor state needs at least two samples at increasing times")
        matrix = np.array([self.focal2pixel_lines[1:], self.focal2pixel_samples[1:]])
        if abs(np.linalg.det(matrix)) < 1e-12 * np.max(np.abs(matrix)) ** 2:
            raise InputError("focal2pixel_lines and focal2pixel_samples are not invertible")
        half_time = 0.5 * (
            self.scan_times[-1] - self.scan_times[0] + self.scan_periods[-1] * (self.n_lines - self.scan_lines[-1])
        )
        object.__setattr__(self, "half_time", float(half_time))
        # updateState: the scales come from the nominal model (their own parameters then unused)
        object.__setattr__(self, "flying_height", 1.0)
        object.__setattr__(self, "half_swath", 1.0)
        centre = np.array(
            [[self.n_samples / 2.0, self.n_lines / 2.0], [self.n_samples / 2.0 + 1, self.n_lines / 2.0 + 1]]
        )
        zero = np.zeros((2, N_PARAMETERS))
        # which side of the focal plane the camera looks out of: the one whose centre ray meets the body
        object.__setattr__(self, "look_sign", 1.0)
        try:
            ground = self.image_to_ground(centre, 0.0, zero)
        except OutsideImageError:
            object.__setattr__(self, "look_sign", -1.0)
            ground = self.image_to_ground(centre, 0.0, zero)
        gsd = float(np.linalg.norm(ground[1] - ground[0]) / np.sqrt(2.0))
        position, _, _ = self.state(self.time_of_line(centre[:1, 1]), zero[:1])
        object.__setattr__(self, "reference_point", ground[0])
        object.__setattr__(self, "gsd", gsd)
        object.__setattr__(self, "flying_height", float(np.linalg.norm(position[0] - ground[0])))
        object.__setattr__(self, "half_swath", gsd * self.n_samples / 2.0)
        object.__setattr__(self, "_projective", self._fit_projective())

    @property
    def crs(self) -> CRS:
        return self.body.geocentric

    # ------------------------------------------------------------------ time and state
    def time_of_line(self, line: NDArray[np.float64]) -> NDArray[np.float64]:
        """t (s from the centre time) of image lines (m,): usgscsm's ``getImageTime``."""
        k = np.clip(np.searchsorted(self.scan_lines, line, side="right") - 1, 0, len(self.scan_lines) - 1)
        return self.scan_times[k] + self.scan_periods[k] * (line - self.scan_lines[k] + 0.5)

    def orbital_frame(self, position: NDArray[np.float64], velocity: NDArray[np.float64]) -> NDArray[np.float64]:
        """(m, 3, 3) with columns in-track, cross-track, radial (usgscsm's ``ecfFromIcr``)."""
        radial = position / np.linalg.norm(position, axis=1, keepdims=True)
        cross = np.cross(position, velocity)
        cross /= np.linalg.norm(cross, axis=1, keepdims=True)
        return np.stack([np.cross(cross, radial), cross, radial], axis=2)

    def _angles(
        self, t: NDArray[np.float64], p: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(omega, phi, kappa) (m, 3) and their derivatives by the nine angle parameters' factors (m, 3)."""
        n = (t - self.quaternion_t0) / self.half_time
        powers = np.stack([np.ones_like(n), n, n * n], axis=1)  # bias, rate, acceleration factors
        scale = np.array([self.flying_height, self.flying_height, self.half_swath])
        coefficients = p[:, 6:15].reshape(-1, 3, 3)  # [m, power, axis]
        angles = np.einsum("mk,mka->ma", powers, coefficients) / scale
        return angles, powers

    def state(
        self, t: NDArray[np.float64], p: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, NDArray[np.float64]]]:
        """Adjusted sensor position C (m, 3), camera-to-body rotation M = Q E (m, 3, 3), and the pieces
        of the parameter partials."""
        nominal = lagrange_interpolate(self.positions, self.ephemeris_t0, self.ephemeris_dt, t)
        velocity = lagrange_interpolate(self.velocities, self.ephemeris_t0, self.ephemeris_dt, t)
        frame = self.orbital_frame(nominal, velocity)
        drift = (t - self.ephemeris_t0) / self.half_time
        offset = p[:, 0:3] + p[:, 3:6] * drift[:, None]
        position = nominal + np.einsum("mij,mj->mi", frame, offset)
        q = quaternion_matrices(lagrange_interpolate(self.quaternions, self.quaternion_t0, self.quaternion_dt, t))
        angles, powers = self._angles(t, p)
        e, de = euler_matrices(angles)
        parts = {"frame": frame, "drift": drift, "q": q, "e": e, "de": de, "powers": powers}
        return position, q @ e, parts

    def focal_length_of(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """The adjusted focal length f (1 - p15 / W) (mm), (m,)."""
        return self.focal_length * (1.0 - p[:, 15] / self.half_swath)

    # ------------------------------------------------------------------ the focal plane
    def _pixel_matrix(self) -> NDArray[np.float64]:
        """d(r, s)/d(distorted x, y) (2, 2): focal2pixel over summing."""
        return np.array(
            [self.focal2pixel_lines[1:] / self.line_summing, self.focal2pixel_samples[1:] / self.sample_summing]
        )

    def _pixels(self, distorted: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(r, s): offset from the detector line and image sample of distorted focal-plane points."""
        fl, fs = self.focal2pixel_lines, self.focal2pixel_samples
        x, y = distorted[:, 0], distorted[:, 1]
        r = (
            fl[0] + fl[1] * x + fl[2] * y + self.detector_line_origin - self.starting_detector_line
        ) / self.line_summing
        s = (
            fs[0] + fs[1] * x + fs[2] * y + self.detector_sample_origin - self.starting_detector_sample
        ) / self.sample_summing
        return r, s

    def view(
        self, line: NDArray[np.float64], ground: NDArray[np.float64], p: NDArray[np.float64], partials: bool = False
    ) -> tuple[NDArray[np.float64], ...]:
        """(r, s) (m,) of ground points seen at the times of `line`; with `partials` also
        d(r, s)/dX (m, 2, 3) and d(r, s)/dp (m, 2, 16) at fixed line.

        Raises
        ------
        OutsideImageError
            A point behind the camera.
        """
        t = self.time_of_line(line)
        position, rotation, parts = self.state(t, p)
        ray = ground - position
        look = np.einsum("mji,mj->mi", rotation, ray)  # M^T (X - C)
        if np.any(self.look_sign * look[:, 2] <= 0):
            raise OutsideImageError("the ground point is behind the camera")
        f = self.focal_length_of(p)
        ratio = look[:, :2] / look[:, 2:3]
        distorted, jacobian = self.distortion.apply(f[:, None] * ratio)
        r, s = self._pixels(distorted)
        if not partials:
            return r, s
        pixel = self._pixel_matrix() @ jacobian  # d(r, s)/d(undistorted focal plane), (m, 2, 2)
        lz = look[:, 2]
        d_focal = np.zeros((len(t), 2, 3))
        d_focal[:, 0, 0] = d_focal[:, 1, 1] = f / lz
        d_focal[:, :, 2] = -f[:, None] * ratio / lz[:, None]
        k = pixel @ d_focal  # d(r, s)/d look, (m, 2, 3)
        d_ground = k @ np.transpose(rotation, (0, 2, 1))
        d_params = np.zeros((len(t), 2, N_PARAMETERS))
        # position biases: dC/dp = frame columns, times the drift for the velocity biases
        d_position = -d_ground @ parts["frame"]
        d_params[:, :, 0:3] = d_position
        d_params[:, :, 3:6] = d_position * parts["drift"][:, None, None]
        # angles: d look / d angle_a = (dE/da)^T Q^T (X - C)
        camera = np.einsum("mji,mj->mi", parts["q"], ray)
        d_look = np.einsum("majk,mj->mka", parts["de"], camera)  # (m, 3 look, 3 angles)
        d_angle = k @ d_look / np.array([self.flying_height, self.flying_height, self.half_swath])
        for power in range(3):
            d_params[:, :, 6 + 3 * power : 9 + 3 * power] = d_angle * parts["powers"][:, power, None, None]
        d_params[:, :, 15] = np.einsum("mij,mj->mi", pixel, ratio) * (-self.focal_length / self.half_swath)
        return r, s, d_ground, d_params

    # ------------------------------------------------------------------ image to ground
    def look_direction(
        self, image: NDArray[np.float64], p: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Sensor positions and unit look directions (body-fixed, (m, 3)) of image points (m, 2).

        usgscsm's ``losToEcf``: the sample on detector line 0 (starting detector line) back through
        the pixel map to the distorted focal plane, distortion removed, look (x, y, f_adj).
        """
        fl, fs = self.focal2pixel_lines, self.focal2pixel_samples
        line_offset = np.full(len(image), self.starting_detector_line - self.detector_line_origin - fl[0])
        sample_offset = (
            image[:, 0] * self.sample_summing + self.starting_detector_sample - self.detector_sample_origin - fs[0]
        )
        distorted = np.linalg.solve(np.array([fl[1:], fs[1:]]), np.stack([line_offset, sample_offset])).T
        undistorted = self.distortion.remove(distorted)
        camera = self.look_sign * np.column_stack([undistorted, self.focal_length_of(p)])
        position, rotation, _ = self.state(self.time_of_line(image[:, 1]), p)
        look = np.einsum("mij,mj->mi", rotation, camera)
        return position, look / np.linalg.norm(look, axis=1, keepdims=True)

    def image_to_ground(
        self, image: NDArray[np.float64], height: float, p: NDArray[np.float64], nearest_if_missed: bool = False
    ) -> NDArray[np.float64]:
        """Body-fixed points (m, 3) where the rays of image points (m, 2) meet the ellipsoid raised by `height`.

        usgscsm's ``losEllipsoidIntersect``: the ellipsoid of semi-axes (a + h, a + h, b + h), the
        first intersection in front of the sensor. With `nearest_if_missed`, a ray that misses gives,
        as in usgscsm, its point of closest approach in the ellipsoid's scaled metric (the projective
        approximation is fitted to the image corners even when they look past the body).

        Raises
        ------
        OutsideImageError
            A ray that misses that ellipsoid (unless `nearest_if_missed`) or meets it only behind the sensor.
        """
        origin, direction = self.look_direction(image, p)
        scale = 1.0 / (np.array([self.body.semi_major_m, self.body.semi_major_m, self.body.semi_minor_m]) + height)
        o, d = origin * scale, direction * scale
        a, b, c = np.sum(d * d, axis=1), 2 * np.sum(o * d, axis=1), np.sum(o * o, axis=1) - 1
        disc = b * b - 4 * a * c
        if nearest_if_missed:
            disc = np.maximum(disc, 0.0)
        elif np.any(disc < 0):
            raise OutsideImageError(f"the line of sight misses the {self.body.name} ellipsoid raised by {height:g} m")
        s = (-b - np.sqrt(disc)) / (2 * a)
        if np.any(s < 0):
            raise OutsideImageError("the line of sight meets the ellipsoid behind the sensor")
        return origin + s[:, None] * direction

    # ------------------------------------------------------------------ ground to image
    def _fit_projective(self) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """usgscsm's projective approximation: line = (u0 + u.X) / (1 + v.X) fitted to a 3 x 3 image grid
        at heights 0 and 100 m (ground centred on the reference point and scaled, for conditioning)."""
        fractions = np.array([0.0, 0.5, 1.0])
        grid = np.array([[v * self.n_samples, u * self.n_lines] for u in fractions for v in fractions])
        zero = np.zeros((len(grid), N_PARAMETERS))
        ground = np.concatenate([self.image_to_ground(grid, h, zero, nearest_if_missed=True) for h in (0.0, 100.0)])
        lines = np.concatenate([grid[:, 1], grid[:, 1]])
        centre, spread = self.reference_point, max(self.half_swath, 1.0)
        x = (ground - centre) / spread
        design = np.column_stack([np.ones(len(x)), x, -lines[:, None] * x])
        coefficients = np.linalg.lstsq(design, lines, rcond=None)[0]
        return coefficients, centre, spread

    def approximate_line(self, ground: NDArray[np.float64]) -> NDArray[np.float64]:
        """The projective approximation's line of ground points (m,), clamped to the image."""
        u, centre, spread = self._projective
        x = (ground - centre) / spread
        numerator = u[0] + x @ u[1:4]
        denominator = 1.0 + x @ u[4:7]
        line = np.where(
            np.abs(denominator) > 1e-12, numerator / np.where(denominator == 0, 1, denominator), self.n_lines / 2
        )
        return np.clip(np.nan_to_num(line, nan=self.n_lines / 2), 0.0, float(self.n_lines))

    def solve_line(self, ground: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
        """The line L (m,) at whose time each ground point lies on the detector line: r(t(L)) = 0.

        Raises
        ------
        OutsideImageError
            The root lies beyond the search range (far outside the image), or behind the camera.
        ConvergenceError
            The secant steps did not shrink below LINE_TOLERANCE within LINE_ITERATIONS.
        """
        low, high = -SEARCH_MARGIN_LINES, self.n_lines + SEARCH_MARGIN_LINES
        line0 = self.approximate_line(ground)
        line1 = line0 + 0.1
        g0 = self.view(line0, ground, p)[0]
        g1 = self.view(line1, ground, p)[0]
        active = np.arange(len(ground))
        result = line1.copy()
        at_bound = np.zeros(len(ground), dtype=bool)
        for _ in range(LINE_ITERATIONS):
            slope = g1 - g0
            flat = slope == 0  # usgscsm stops here (no secant); it is a root only if g is zero
            if np.any(flat & (np.abs(g1) > 1e-9)):
                raise ConvergenceError("ground-to-image: the detector-line offset does not change with the line")
            step = -g1 * (line1 - line0) / np.where(flat, 1.0, slope)
            step[flat] = 0.0
            line2 = np.clip(line1 + step, low, high)
            bounded = (line2 == low) | (line2 == high)
            if np.any(bounded & at_bound[active]):
                raise OutsideImageError("the ground point is imaged far outside the image's lines")
            at_bound[active] = bounded
            g2 = self.view(line2, ground[active], p[active])[0]
            done = np.abs(line2 - line1) < LINE_TOLERANCE
            result[active] = line2
            keep = ~done
            active, line0, g0, line1, g1 = active[keep], line1[keep], g1[keep], line2[keep], g2[keep]
            if len(active) == 0:
                return result
        raise ConvergenceError(
            f"ground-to-image line search did not converge in {LINE_ITERATIONS} steps "
            f"(last step {np.max(np.abs(line1 - line0)):.2e} lines)"
        )

    def check_bounds(self, image: NDArray[np.float64]) -> None:
        """Raise OutsideImageError when an image point (sample, line) lies outside the image."""
        e = BOUNDS_TOLERANCE
        outside = (
            (image[:, 0] < -e)
            | (image[:, 0] > self.n_samples + e)
            | (image[:, 1] < -e)
            | (image[:, 1] > self.n_lines + e)
        )
        if np.any(outside):
            k = int(np.argmax(outside))
            raise OutsideImageError(
                f"ground point projects to (sample {image[k, 0]:.1f}, line {image[k, 1]:.1f}), outside the "
                f"{self.n_samples} x {self.n_lines} image {self.name}"
            )

    def ground_to_image(
        self, ground: NDArray[np.float64], p: NDArray[np.float64], check_bounds: bool = True
    ) -> NDArray[np.float64]:
        """(sample, line) (m, 2) of body-fixed ground points under parameters p (m, 16)."""
        line = self.solve_line(ground, p)
        image = np.column_stack([self.view(line, ground, p)[1], line])
        if check_bounds:
            self.check_bounds(image)
        return image

    def project(
        self, ground: NDArray[np.float64], p: NDArray[np.float64], check_bounds: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """g (m, 2), B (m, 2, 3) and A (m, 2, 16) (module docstring: the implicit function theorem)."""
        line = self.solve_line(ground, p)
        _, s, dx, dp = self.view(line, ground, p, partials=True)
        steps = np.array([LINE_STEP, -LINE_STEP])
        r_pm, s_pm = self.view(
            np.concatenate([line + LINE_STEP, line - LINE_STEP]),
            np.concatenate([ground, ground]),
            np.concatenate([p, p]),
        )
        m = len(line)
        g_line = (r_pm[:m] - r_pm[m:]) / (steps[0] - steps[1])
        s_line = (s_pm[:m] - s_pm[m:]) / (steps[0] - steps[1])
        if np.any(g_line == 0):
            raise ConvergenceError("the detector-line offset does not change with the line: no line partials")
        d_line_x = -dx[:, 0] / g_line[:, None]
        d_line_p = -dp[:, 0] / g_line[:, None]
        b = np.stack([dx[:, 1] + s_line[:, None] * d_line_x, d_line_x], axis=1)
        a = np.stack([dp[:, 1] + s_line[:, None] * d_line_p, d_line_p], axis=1)
        image = np.column_stack([s, line])
        if check_bounds:
            self.check_bounds(image)
        return image, b, a

    def default_covariance(self) -> NDArray[np.float64]:
        """usgscsm's a-priori parameter covariance (``updateState``, "~1 pixel"): gsd^2 for the
        position, angle and focal biases, gsd^2 / 2 for the velocity biases and angle rates, gsd^2 / 4
        for the angle accelerations (its parameter time runs over [0, 2])."""
        g2 = self.gsd**2
        variances = [g2] * 3 + [g2 / 2] * 3 + [g2] * 3 + [g2 / 2] * 3 + [g2 / 4] * 3 + [g2]
        return np.diag(variances)


class CsmLinescanModel(SensorModel):
    """A CSM linescan image (usgscsm ``USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL``) as a :class:`SensorModel`.

    Image points are (sample, line) in CSM pixels (first pixel centre (0.5, 0.5)); ground points
    are body-fixed metres in :attr:`crs`; the 16 parameters are usgscsm's
    (:data:`PARAMETER_NAMES`, all in metres).

    Parameters
    ----------
    geometry : LinescanGeometry
    parameters : (16,), optional
        The model's own parameter values (usgscsm's ``m_currentParameterValue``); default zero.
    parameter_covariance : (16, 16), optional
        C_p of the corrections; default usgscsm's (:meth:`LinescanGeometry.default_covariance`).
    reference_height : float, optional
        Default the middle of the ISD's ``reference_height`` range.
    check_bounds : bool
        Refuse ground points that project outside the image (OutsideImageError; default). An
        adjustment turns it off (:meth:`with_bounds_check`): a measured point lies inside, but an
        estimate on its way may project a fraction of a pixel past the edge, where the model
        still holds (the line search still refuses points far outside).
    """

    def __init__(
        self,
        geometry: LinescanGeometry,
        parameters: ArrayLike | None = None,
        parameter_covariance: ArrayLike | None = None,
        reference_height: float | None = None,
        check_bounds: bool = True,
    ):
        self.geometry = geometry
        self.crs = geometry.crs
        self.parameters = (
            np.zeros(N_PARAMETERS) if parameters is None else finite_array(parameters, (N_PARAMETERS,), "parameters")
        )
        covariance = geometry.default_covariance() if parameter_covariance is None else parameter_covariance
        self._covariance = covariance_matrix(covariance, N_PARAMETERS, "parameter_covariance", allow_singular=True)
        self.check_bounds = bool(check_bounds)
        self._reference_height = (
            float(np.mean(geometry.height_range)) if reference_height is None else float(reference_height)
        )

    @property
    def n_parameters(self) -> int:
        return N_PARAMETERS

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._covariance

    @property
    def reference_height(self) -> float:
        return self._reference_height

    @property
    def body(self) -> Body:
        return self.geometry.body

    def with_parameters(self, parameters: ArrayLike, parameter_covariance: ArrayLike | None = None) -> CsmLinescanModel:
        """The same image with other nominal parameter values (and covariance)."""
        cov = self._covariance if parameter_covariance is None else parameter_covariance
        return CsmLinescanModel(self.geometry, parameters, cov, self._reference_height, self.check_bounds)

    def with_bounds_check(self, check_bounds: bool) -> CsmLinescanModel:
        """The same image, refusing points outside it or not (the class docstring's `check_bounds`)."""
        return CsmLinescanModel(self.geometry, self.parameters, self._covariance, self._reference_height, check_bounds)

    def _parameters(self, parameters: ArrayLike | None, m: int) -> NDArray[np.float64]:
        return np.broadcast_to(self.parameters + self.checked_parameters(parameters), (m, N_PARAMETERS)).copy()

    def ground_to_image(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        array = np.asarray(ground, dtype=float)
        points = finite_array(np.atleast_2d(array), (None, 3), "ground points (body-fixed)")
        image = self.geometry.ground_to_image(points, self._parameters(parameters, len(points)), self.check_bounds)
        return image[0] if array.ndim == 1 else image

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        points = finite_array(ground, (None, 3), "ground points (body-fixed)")
        image, b, a = self.geometry.project(points, self._parameters(parameters, len(points)), self.check_bounds)
        return Projection(image, b, a)

    def image_to_ground(
        self, image: ArrayLike, height: float, parameters: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """The body-fixed point where the ray of `image` (sample, line) meets the ellipsoid (a + h, a + h, b + h)."""
        target = finite_array(image, (2,), "image point")
        return self.geometry.image_to_ground(target[None, :], float(height), self._parameters(parameters, 1))[0]

    def image_to_ground_many(self, images: ArrayLike, height: float) -> NDArray[np.float64]:
        targets = finite_array(images, (None, 2), "image points")
        return self.geometry.image_to_ground(targets, float(height), self._parameters(None, len(targets)))

    @classmethod
    def stack(cls, models: Sequence[SensorModel]) -> SensorStack:
        return CsmLinescanStack(models)


class CsmLinescanStack(SensorStack):
    """CSM linescan models evaluated together: one vectorised call per shared geometry."""

    def __init__(self, models: Sequence[SensorModel]):
        super().__init__(models)
        groups: dict[int, list[int]] = {}
        for i, model in enumerate(self.models):
            if not isinstance(model, CsmLinescanModel):
                raise InputError(f"a CSM linescan stack holds CsmLinescanModel objects, got {type(model).__name__}")
            groups.setdefault(id(model.geometry), []).append(i)
        self._groups = [
            (np.array(idx), self.models[idx[0]].geometry, np.array([self.models[i].parameters for i in idx]))
            for idx in groups.values()
        ]
        self._covariances = np.array([m.parameter_covariance for m in self.models])

    def project(self, ground: NDArray[np.float64]) -> StackProjection:
        n = len(self.models)
        image, b, acat = np.empty((n, 2)), np.empty((n, 2, 3)), np.empty((n, 2, 2))
        for idx, geometry, params in self._groups:
            g, bb, aa = geometry.project(np.broadcast_to(ground, (len(idx), 3)).copy(), params)
            image[idx], b[idx] = g, bb
            acat[idx] = aa @ self._covariances[idx] @ np.transpose(aa, (0, 2, 1))
        return StackProjection(image, b, acat)

    def image_to_ground(self, images: NDArray[np.float64], height: float) -> NDArray[np.float64]:
        out = np.empty((len(self.models), 3))
        for idx, geometry, params in self._groups:
            out[idx] = geometry.image_to_ground(images[idx], height, params)
        return out
