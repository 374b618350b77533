"""The paper's synthetic 1000-image testbed, rebuilt on the physical pushbroom model (sec 2.3).

Ten WorldView-1-like base images see the ground truth 36 N 117.5 W 1700 m HAE: five passes of a
496 km, 97.5 deg sun-synchronous orbit on the descending node, each with a forward and an aft
look (five stereo pairs of different azimuth and obliquity, up to ~45 deg off nadir). The camera
is WorldView-1's (7949.165 mm principal distance, 35,180 detectors of 8 um, 24,000 lines/s); the
satellite slews so that its line of sight sweeps the ground at one pixel per line, as WorldView
collects do. Each base image is perturbed 99 times with very large parameter changes: the 1000
*truth* models. The truth point's projections through them are the measurements. The
*perturbed* set P draws an error from the paper's model (1 m, 0.1 m/s, 0.01 m/s^2;
5 urad, 0.5 urad/s, 0.05 urad/s^2) for every model; MIG sees the perturbed models, the truth
measurements, and the same error model as C_p.

The base images are deterministic; everything random comes from one seed, so the testbed is
regenerated in a second or saved compactly (:meth:`SyntheticTestbed.save`: parameters and
measurements, ~0.3 MB).
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy import optimize
from scipy.spatial.transform import Rotation

from gtsam_mig.geodesy.frames import ECEF, GEODETIC, WGS84_A, LocalFrame, transform
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import FileFormatError, InputError, MigError
from gtsam_mig.plumbing.validation import finite_array, index_array
from gtsam_mig.sensors.pushbroom import (
    EARTH_ROTATION,
    N_PARAMETERS,
    PAPER_PARAMETER_SIGMAS,
    Attitude,
    Ephemeris,
    LinearArrayCamera,
    PushbroomGeometry,
    PushbroomModel,
    rotate_z,
)
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_fit import fit_rpc

if TYPE_CHECKING:
    from gtsam_mig.estimation.batch import BatchObservations

#: Ground truth of the paper's testbed: latitude, longitude (deg), ellipsoidal height (m).
TRUTH_LATLONH = (36.0, -117.5, 1700.0)
GM = 3.986004418e14
ALTITUDE = 496e3
INCLINATION_DEG = 97.5
#: WorldView-1's camera (the real ISD files' GEO section) and image size.
PRINCIPAL_DISTANCE_MM = 7949.165
PITCH_MM = 0.008
N_SAMPLES = 35180
N_LINES = 26828
LINE_RATE = 24000.0
#: Five stereo pairs: (cross-track look angle, in-track look angle of the forward/aft images), deg.
PAIRS = ((0.0, 18.0), (12.0, 22.0), (-20.0, 22.0), (26.0, 20.0), (-25.0, 26.0))
#: Sigmas of the "very large" perturbations that turn each base image into 100 truth models.
PERTURBATION_SIGMAS = np.repeat([300.0, 0.5, 0.02, 200e-6, 5e-6, 0.2e-6], 3)
N_BASE = 10
N_PER_BASE = 100


def _truth_ecef() -> NDArray[np.float64]:
    lat, lon, h = TRUTH_LATLONH
    return transform(np.array([lon, lat, h]), GEODETIC, ECEF)


def base_geometry(cross_deg: float, in_track_deg: float, name: str) -> PushbroomGeometry:
    """One WorldView-1-like image of the truth point (module docstring).

    The orbit's ground track passes the truth point at the cross-track look angle; the image's
    middle line is taken when the in-track look angle reaches `in_track_deg` (positive: forward).
    """
    truth = _truth_ecef()
    frame = LocalFrame(truth)
    radius = WGS84_A + ALTITUDE
    lat = np.radians(TRUTH_LATLONH[0])
    heading = np.pi + np.arcsin(np.cos(np.radians(INCLINATION_DEG)) / np.cos(lat))  # descending, SSW
    along_enu = np.array([np.sin(heading), np.cos(heading), 0.0])
    right_enu = np.array([along_enu[1], -along_enu[0], 0.0])  # to the right of the motion
    rotation = frame.jacobian_to_crs(np.zeros(3), ECEF)  # ENU -> ECEF directions
    along, right = rotation @ along_enu, rotation @ right_enu
    up = truth / np.linalg.norm(truth)
    r_truth = np.linalg.norm(truth)

    def nadir_angle(gamma: float) -> float:  # look angle from a satellite gamma radians of arc away
        return np.arctan2(r_truth * np.sin(gamma), radius - r_truth * np.cos(gamma))

    def arc_for(angle_deg: float) -> float:
        target = np.radians(abs(angle_deg))
        gamma = optimize.brentq(lambda g: nadir_angle(g) - target, 0.0, 0.5) if target > 0 else 0.0
        return np.sign(angle_deg) * gamma

    cross_arc = arc_for(cross_deg)
    # abeam point: the satellite is to the left of the point for a positive (rightward) look
    abeam = np.cos(cross_arc) * up - np.sin(cross_arc) * right
    motion = np.sqrt(GM / radius**3)  # rad/s
    # in-track: the middle line is when the satellite is `arc` before (forward look) the abeam point
    t_mid = -arc_for(in_track_deg) / motion
    duration = N_LINES / LINE_RATE
    times = np.arange(t_mid - duration / 2 - 1.0, t_mid + duration / 2 + 1.0, 0.02)
    angle = motion * times
    inertial = radius * (np.cos(angle)[:, None] * abeam + np.sin(angle)[:, None] * along)
    inertial_v = radius * motion * (-np.sin(angle)[:, None] * abeam + np.cos(angle)[:, None] * along)
    position = rotate_z(-EARTH_ROTATION * times, inertial)
    velocity = rotate_z(-EARTH_ROTATION * times, inertial_v) - EARTH_ROTATION * np.column_stack(
        [-position[:, 1], position[:, 0], np.zeros(len(times))]
    )
    # attitude: the boresight tracks a ground line through the truth point at one pixel per line
    slant = np.linalg.norm(position[np.argmin(np.abs(times - t_mid))] - truth)
    sweep = slant * PITCH_MM / PRINCIPAL_DISTANCE_MM * LINE_RATE
    aim = truth + np.outer((times - t_mid) * sweep, along)
    z = aim - position
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = along - (z @ along)[:, None] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    quaternions = Rotation.from_matrix(np.stack([x, y, z], axis=2)).as_quat()
    camera = LinearArrayCamera(PRINCIPAL_DISTANCE_MM, 0.0, PITCH_MM * N_SAMPLES / 2, PITCH_MM, N_SAMPLES)
    return PushbroomGeometry(
        Ephemeris(times - times[0], position, velocity),
        Attitude(times - times[0], quaternions),
        camera,
        first_line_time=t_mid - duration / 2 - times[0],
        line_rate=LINE_RATE,
        n_lines=N_LINES,
        name=name,
    )


def base_geometries() -> list[PushbroomGeometry]:
    """The ten base images, forward and aft of each pair."""
    return [
        base_geometry(cross, sign * in_track, f"pair{k}-{'fwd' if sign > 0 else 'aft'}")
        for k, (cross, in_track) in enumerate(PAIRS)
        for sign in (1.0, -1.0)
    ]


@dataclass(frozen=True)
class SyntheticTestbed:
    """The 1000 truth models, their measurements of the truth point and the perturbed set P.

    Attributes
    ----------
    seed : int
    truth_parameters : (1000, 18)
        Model i = base image i // 100 with these parameters (row 100 b is the base itself).
    errors : (1000, 18)
        The draws of the paper's error model: P's models have truth_parameters + errors.
    measurements : (1000, 2)
        The truth point through the truth models, (sample, line).
    """

    seed: int
    truth_parameters: NDArray[np.float64]
    errors: NDArray[np.float64]
    measurements: NDArray[np.float64]

    @classmethod
    def generate(cls, seed: int = 2017) -> SyntheticTestbed:
        rng = np.random.default_rng(seed)
        truth = rng.normal(0.0, PERTURBATION_SIGMAS, size=(N_BASE * N_PER_BASE, N_PARAMETERS))
        truth[::N_PER_BASE] = 0.0
        errors = rng.normal(0.0, PAPER_PARAMETER_SIGMAS, size=truth.shape)
        measurements = np.empty((len(truth), 2))
        point = _truth_ecef()
        for b, geometry in enumerate(_geometries()):
            rows = slice(b * N_PER_BASE, (b + 1) * N_PER_BASE)
            measurements[rows] = geometry.ground_to_image(np.tile(point, (N_PER_BASE, 1)), truth[rows])
        return cls(seed, truth, errors, measurements)

    def save(self, path: str | Path) -> None:
        """Parameters and measurements as a compressed .npz (the geometry is regenerated)."""
        np.savez_compressed(path, seed=self.seed, truth_parameters=self.truth_parameters, errors=self.errors, measurements=self.measurements)

    @classmethod
    def load(cls, path: str | Path) -> SyntheticTestbed:
        """Read a testbed written by :meth:`save`.

        Raises
        ------
        FileFormatError
            Not such a file, or arrays of the wrong shape.
        """
        try:
            with np.load(path) as data:
                fields = {k: data[k] for k in ("seed", "truth_parameters", "errors", "measurements")}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise FileFormatError(f"not a synthetic testbed file: {exc}", path) from exc
        n = N_BASE * N_PER_BASE
        shapes = {"truth_parameters": (n, N_PARAMETERS), "errors": (n, N_PARAMETERS), "measurements": (n, 2)}
        try:
            arrays = {k: finite_array(fields[k], shape, k) for k, shape in shapes.items()}
            seed = index_array(fields["seed"].reshape(-1), np.iinfo(np.int32).max, "seed")
        except MigError as exc:
            raise FileFormatError(f"not a synthetic testbed file: {exc}", path) from exc
        if seed.shape != (1,):
            raise FileFormatError("not a synthetic testbed file: seed must be one integer", path)
        return cls(int(seed[0]), arrays["truth_parameters"], arrays["errors"], arrays["measurements"])

    @property
    def truth_ecef(self) -> NDArray[np.float64]:
        return _truth_ecef()

    def base_index(self, i: int) -> int:
        return i // N_PER_BASE

    @cached_property
    def geometries(self) -> list[PushbroomGeometry]:
        return _geometries()

    def truth_model(self, i: int) -> PushbroomModel:
        return PushbroomModel(self.geometries[self.base_index(i)], self.truth_parameters[i], reference_height=TRUTH_LATLONH[2])

    def perturbed_model(self, i: int) -> PushbroomModel:
        """Model i of the perturbed set P, with the paper's error model as C_p."""
        return PushbroomModel(
            self.geometries[self.base_index(i)], self.truth_parameters[i] + self.errors[i], reference_height=TRUTH_LATLONH[2]
        )

    def observations(self, indices: NDArray[np.intp] | None = None) -> list[ImageObservation]:
        """MIG input: the perturbed models and the truth measurements (no measurement noise)."""
        chosen = range(len(self.measurements)) if indices is None else index_array(indices, len(self.measurements), "image indices")
        return [
            ImageObservation(self.perturbed_model(int(i)), self.measurements[int(i)], image_id=f"{self.geometries[self.base_index(int(i))].name}-{int(i) % N_PER_BASE:02d}")
            for i in chosen
        ]

    def observation_set(self) -> ObservationSet:
        return ObservationSet(self.observations())


_GEOMETRY_CACHE: list[PushbroomGeometry] = []


def _geometries() -> list[PushbroomGeometry]:
    """The base geometries, built once per process (they are deterministic)."""
    if not _GEOMETRY_CACHE:
        _GEOMETRY_CACHE.extend(base_geometries())
    return _GEOMETRY_CACHE


def balanced_indices(n: int) -> NDArray[np.intp]:
    """n / 10 perturbations of each base image (n a multiple of 10)."""
    if n % N_BASE or not 0 < n <= N_BASE * N_PER_BASE:
        raise InputError(f"n must be a multiple of {N_BASE} in 10..1000, got {n}")
    return (np.arange(N_BASE)[:, None] * N_PER_BASE + np.arange(n // N_BASE)[None, :]).ravel()


def rpc_images(n_images: int = 5, half_size_deg: float = 0.02, err_bias: float = 1.0, err_rand: float = 0.3) -> list[RPCModel]:
    """RPC00B fits of the first `n_images` base images over a box around the truth point.

    The box is +/- `half_size_deg` in latitude and longitude and 1500-1900 m in height; the fit
    residuals are micro-pixels (:func:`~gtsam_mig.sensors.rpc_fit.fit_rpc`). `err_bias` and
    `err_rand` (m) fill the RPC's accuracy fields, so that a
    :class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel` needs no assumption. Cached: the fits take about a second.
    """
    return list(_rpc_images(n_images, half_size_deg, err_bias, err_rand))


@lru_cache(maxsize=4)
def _rpc_images(n_images: int, half_size_deg: float, err_bias: float, err_rand: float) -> tuple[RPCModel, ...]:
    if not 1 <= n_images <= N_BASE:
        raise InputError(f"n_images must be in 1..{N_BASE}, got {n_images}")
    lat, lon, _ = TRUTH_LATLONH
    models = []
    for geometry in _geometries()[:n_images]:
        fit = fit_rpc(
            PushbroomModel(geometry, reference_height=TRUTH_LATLONH[2]),
            (lon - half_size_deg, lon + half_size_deg), (lat - half_size_deg, lat + half_size_deg), (1500.0, 1900.0),
            err_bias=err_bias, err_rand=err_rand,
        )
        models.append(RPCModel(fit.coefficients, name=geometry.name))
    return tuple(models)


def rpc_block(
    n_points: int, n_images: int = 5, pixel_sigma: float = 0.3, seed: int = 0, half_size_deg: float = 0.015
) -> tuple[BatchObservations, NDArray[np.float64]]:
    """A simulated block: `n_points` ground points, each measured in all `n_images` RPC images.

    Ground truth is uniform over +/- `half_size_deg` around the truth point and 1600-1800 m;
    the measurements are its projections plus N(0, `pixel_sigma`^2) matching noise. The sensors
    are :class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel` of :func:`rpc_images`; C_m is their
    ERR_RAND in pixels plus the matching noise.

    Returns
    -------
    observations : BatchObservations
    truth : (n_points, 3)
        Longitude, latitude (degrees), ellipsoidal height (m).
    """
    from gtsam_mig.estimation.batch import BatchObservations
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel

    rpcs = rpc_images(n_images)
    models = [BiasedRPCModel(r) for r in rpcs]
    rng = np.random.default_rng(seed)
    lat, lon, _ = TRUTH_LATLONH
    truth = np.column_stack([
        lon + rng.uniform(-half_size_deg, half_size_deg, n_points),
        lat + rng.uniform(-half_size_deg, half_size_deg, n_points),
        rng.uniform(1600.0, 1800.0, n_points),
    ])
    measurements = np.stack([r.ground_to_image(truth) for r in rpcs], axis=1)
    measurements += rng.normal(0.0, pixel_sigma, measurements.shape)
    covariances = np.stack([m.random_covariance + pixel_sigma**2 * np.eye(2) for m in models])
    observations = BatchObservations(
        models,
        np.repeat(np.arange(n_points), n_images),
        np.tile(np.arange(n_images), n_points),
        measurements.reshape(-1, 2),
        np.tile(covariances, (n_points, 1, 1)),
        image_ids=[r.name for r in rpcs],
    )
    return observations, truth
