"""A bundle testbed of physical pushbroom images: do the adjusted parameters recover the truth?

Images are base images of the synthetic testbed (:mod:`gtsam_mig.experiments.synthetic`,
WorldView-1-like, 36 N 117.5 W), delivered as DigitalGlobe ISDs would be: the pushbroom model
with an EPH/ATT covariance (position sigma per axis, attitude sigma per angle, nothing for the
rates) and an RPC fitted to it (ERR_RAND 0: the measurement noise is the matching sigma). Each
draw takes true corrections of the adjusted groups from that prior, p_true ~ N(0, C_p,s), and
measures tie points (uniform over +/- `half_size_deg`, 1600..1800 m) through the true models
with N(0, sigma^2) matching noise; the bundle sees the models as delivered (p = 0) with the prior.

Coverage (:func:`coverage_draws`): if the adjustment is honest, each image's error
e = p_hat - p_true against its posterior C_post falls inside the 90% ellipsoid,
e' C_post^-1 e <= chi^2_k(0.90), in 90% of draws, and each parameter's |e_k| / sigma_k <= 1.645
likewise. :func:`write_isd_files` writes the images as ISD files (for ``gtsam-mig bundle``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.experiments.synthetic import TRUTH_LATLONH, _geometries
from gtsam_mig.geodesy.frames import ECEF, GEODETIC, transform
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.imagery.rpc_bundle import build_problem
from gtsam_mig.imagery.stack import StackImage
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.sensors.dg_isd import DigitalGlobeImage
from gtsam_mig.sensors.dg_isd_writer import write_isd
from gtsam_mig.sensors.parameter_subset import pushbroom_indices
from gtsam_mig.sensors.pushbroom import N_PARAMETERS, PushbroomModel
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_fit import fit_rpc

#: The ISD-style prior: position sigma (m per orbital axis) and attitude sigma (rad per angle), the paper's (sec 2.3).
POSITION_SIGMA = 1.0
ATTITUDE_SIGMA = 5e-6
#: The base images used: forward and aft of two stereo pairs (convergence 36..48 deg).
IMAGES = (0, 1, 2, 3)


def prior_covariance(
    position_sigma: float = POSITION_SIGMA, attitude_sigma: float = ATTITUDE_SIGMA
) -> NDArray[np.float64]:
    """C_p (18 x 18) of an ISD that states position and attitude covariances only."""
    sigma = np.zeros(N_PARAMETERS)
    sigma[0:3], sigma[9:12] = position_sigma, attitude_sigma
    return np.diag(sigma**2)


@lru_cache(maxsize=4)
def _rpcs(images: tuple[int, ...], half_size_deg: float) -> tuple[RPCModel, ...]:
    lat, lon, _ = TRUTH_LATLONH
    box = ((lon - half_size_deg, lon + half_size_deg), (lat - half_size_deg, lat + half_size_deg), (1500.0, 1900.0))
    out = []
    for k in images:
        geometry = _geometries()[k]
        fit = fit_rpc(PushbroomModel(geometry, reference_height=TRUTH_LATLONH[2]), *box, err_bias=None, err_rand=0.0)
        out.append(RPCModel(fit.coefficients, name=geometry.name))
    return tuple(out)


def stack_images(
    images: tuple[int, ...] = IMAGES,
    position_sigma: float = POSITION_SIGMA,
    attitude_sigma: float = ATTITUDE_SIGMA,
    half_size_deg: float = 0.02,
) -> list[StackImage]:
    """The images as a bundle stack: each an ISD (in memory) with its pushbroom model and fitted RPC."""
    covariance = prior_covariance(position_sigma, attitude_sigma)
    out = []
    for k, rpc in zip(images, _rpcs(tuple(images), half_size_deg)):
        geometry = _geometries()[k]
        c = rpc.coefficients
        corners = np.array(
            [
                [c.lon_offset + sx * c.lon_scale, c.lat_offset + sy * c.lat_scale, c.height_offset]
                for sx, sy in ((-1, 1), (1, 1), (1, -1), (-1, -1))
            ]
        )
        view = {"InTrackViewAngle": 0.0, "CrossTrackViewAngle": 0.0, "OffNadirViewAngle": 0.0, "GSD": 0.5}
        isd = DigitalGlobeImage(geometry, rpc, covariance, "WV01", view, corners, "")
        out.append(
            StackImage(
                geometry.name,
                f"{geometry.name}.xml",
                rpc,
                (geometry.camera.n_samples, geometry.n_lines),
                False,
                isd=isd,
            )
        )
    return out


@dataclass(frozen=True)
class PhysicalDraw:
    """One draw of the testbed: true corrections and tie points measured through the true models."""

    truth: NDArray[np.float64]  # (N, 18) true corrections
    points_lonlath: NDArray[np.float64]  # (P, 3)
    ties: TiePoints


def draw(
    images: list[StackImage],
    groups: str,
    n_points: int,
    rng: np.random.Generator,
    pixel_sigma: float = 0.3,
    half_size_deg: float = 0.015,
) -> PhysicalDraw:
    """True corrections of `groups` from the images' prior, and `n_points` tie points seen by every image."""
    indices = np.array(pushbroom_indices(groups))
    truth = np.zeros((len(images), N_PARAMETERS))
    for i, im in enumerate(images):
        assert im.isd is not None
        c = im.isd.parameter_covariance[np.ix_(indices, indices)]
        truth[i, indices] = rng.multivariate_normal(np.zeros(len(indices)), c)
    lat, lon, _ = TRUTH_LATLONH
    lonlath = np.column_stack(
        [
            lon + rng.uniform(-half_size_deg, half_size_deg, n_points),
            lat + rng.uniform(-half_size_deg, half_size_deg, n_points),
            rng.uniform(1600.0, 1800.0, n_points),
        ]
    )
    ecef = transform(lonlath, GEODETIC, ECEF)
    pixels = np.stack(
        [PushbroomModel(im.isd.geometry).ground_to_image(ecef, truth[i]) for i, im in enumerate(images)], axis=1
    )
    pixels = pixels + rng.normal(0.0, pixel_sigma, pixels.shape)
    n = len(images)
    ties = TiePoints(
        [f"p{j}" for j in range(n_points)],
        [im.image_id for im in images],
        np.repeat(np.arange(n_points), n),
        np.tile(np.arange(n), n_points),
        pixels.reshape(-1, 2),
        np.full((n_points * n, 2), pixel_sigma),
    )
    return PhysicalDraw(truth, lonlath, ties)


@dataclass(frozen=True)
class Coverage:
    """A Monte Carlo of the adjusted parameters against the truth (module docstring).

    Attributes
    ----------
    joint : (D, N) bool
        Per draw and image: e' C_post^-1 e <= chi^2_k(0.90).
    marginal : (D, N, k) bool
        Per parameter: |e| / sigma <= z_0.95.
    mahalanobis : (D, N)
        e' C_post^-1 e.
    """

    joint: NDArray[np.bool_]
    marginal: NDArray[np.bool_]
    mahalanobis: NDArray[np.float64]

    @property
    def joint_rate(self) -> float:
        return float(self.joint.mean())

    @property
    def marginal_rate(self) -> float:
        return float(self.marginal.mean())

    def binomial_sigma(self, rate: float = 0.9) -> float:
        """The standard error of the joint rate if the draws' images were independent."""
        return float(np.sqrt(rate * (1 - rate) / self.joint.size))


def coverage_draws(
    n_draws: int,
    groups: str = "position+attitude",
    n_points: int = 10,
    seed: int = 0,
    images: tuple[int, ...] = IMAGES,
    pixel_sigma: float = 0.3,
    progress: Progress | None = None,
) -> Coverage:
    """`n_draws` adjustments of fresh draws (:func:`draw`), each by :func:`~gtsam_mig.estimation.bundle.solve_bundle`.

    Raises
    ------
    InputError
        `n_draws` < 1.
    """
    if n_draws < 1:
        raise InputError(f"n_draws must be at least 1, got {n_draws}")
    stack = stack_images(images)
    indices = np.array(pushbroom_indices(groups))
    k = len(indices)
    limit, z = stats.chi2.ppf(0.9, k), stats.norm.ppf(0.95)
    rng = np.random.default_rng(seed)
    joint = np.zeros((n_draws, len(stack)), dtype=bool)
    marginal = np.zeros((n_draws, len(stack), k), dtype=bool)
    distance = np.zeros((n_draws, len(stack)))
    for d in range(n_draws):
        sample = draw(stack, groups, n_points, rng, pixel_sigma)
        setup = build_problem(stack, sample.ties, pixel_sigma=pixel_sigma, physical=groups)
        solution = solve_bundle(setup.problem)
        for i in range(len(stack)):
            error = solution.parameters[i] - sample.truth[i, indices]
            covariance = solution.parameter_covariance(i)
            distance[d, i] = float(error @ np.linalg.solve(covariance, error))
            joint[d, i] = distance[d, i] <= limit
            marginal[d, i] = np.abs(error) / np.sqrt(np.diag(covariance)) <= z
        if progress is not None:
            progress(d + 1, n_draws, f"coverage {joint[: d + 1].mean():.3f}")
    return Coverage(joint, marginal, distance)


def write_isd_files(
    folder: str | Path,
    template: str | Path,
    images: tuple[int, ...] = IMAGES,
    epoch: str = "2020-06-01T18:00:00.000000",
) -> list[Path]:
    """The stack's images as ISD files ``<name>.xml`` in `folder` (:func:`~gtsam_mig.sensors.dg_isd_writer.write_isd`
    on `template`, a real ISD whose other sections are kept), with the prior's EPH/ATT covariances."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [
        write_isd(
            template,
            folder / f"{im.image_id}.xml",
            im.isd.geometry,
            im.rpc.coefficients,
            np.datetime64(epoch, "ns"),
            im.isd.parameter_covariance,
        )
        for im in stack_images(images)
        if im.isd is not None
    ]


@dataclass(frozen=True)
class BlockFiles:
    """A mixed block on disk (:func:`write_block`)."""

    images: list[Path]  # ISD files, then the RPC file
    ties: Path
    truth: NDArray[np.float64]  # (N, 18) true corrections of every image's physical model
    points_lonlath: NDArray[np.float64]


def write_block(
    folder: str | Path,
    template: str | Path,
    n_points: int = 12,
    seed: int = 0,
    n_isd: int = 3,
    rpc_err_bias: float = 2.5,
    groups: str = "position+attitude",
    pixel_sigma: float = 0.3,
) -> BlockFiles:
    """`n_isd` images as ISDs and the next one as an RPC text file (ERR_BIAS `rpc_err_bias` m, its bias
    the true corrections of its physical model), with tie points seen by all, in `folder`."""
    from gtsam_mig.io.rpc_writer import write_rpc_text
    from gtsam_mig.io.tiepoints import write_tiepoints

    folder = Path(folder)
    stack = stack_images(tuple(range(n_isd + 1)))
    sample = draw(stack, groups, n_points, np.random.default_rng(seed), pixel_sigma)
    isd_files = write_isd_files(folder, template, tuple(range(n_isd)))
    rpc = stack[n_isd].rpc.coefficients
    from dataclasses import replace

    rpc_file = write_rpc_text(
        folder / f"{stack[n_isd].image_id}_rpc.txt", replace(rpc, err_bias=rpc_err_bias, err_rand=0.0)
    )
    names = [p.name for p in isd_files] + [rpc_file.name]
    ties = TiePoints(
        sample.ties.point_ids,
        names,
        sample.ties.point_index,
        sample.ties.image_index,
        sample.ties.pixels,
        sample.ties.sigmas,
    )
    ties_file = write_tiepoints(folder / "ties.csv", ties, "physical_bundle.write_block")
    return BlockFiles(isd_files + [rpc_file], ties_file, sample.truth, sample.points_lonlath)
