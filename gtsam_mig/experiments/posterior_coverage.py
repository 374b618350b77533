"""Monte Carlo: does a bundle's posterior document give a new point an honest CE90/LE90?

A check of :mod:`gtsam_mig.io.posterior_correlation` through the chain a user runs: each trial
draws true image biases b_i ~ N(0, C_p,i) from the images' ERR_BIAS prior (three RPC images of
:func:`~gtsam_mig.experiments.bundle_testbed.rpc_images`), measures tie points through the true
RPCs + b_i + N(0, C_rand + sigma^2 I) noise, adjusts them without control
(:func:`~gtsam_mig.imagery.rpc_bundle.build_problem`, :func:`~gtsam_mig.imagery.rpc_bundle.adjust`
with loss None, as ``gtsam-mig bundle --loss none``), writes the outputs
(:func:`~gtsam_mig.io.bundle_outputs.write_outputs`), reads the adjusted ``_rpc.txt`` files back
and locates check points (new ground points, measured like the tie points) as
``gtsam-mig locate-many`` does: once with the files alone (scalar ERR_BIAS, independent images)
and once with ``--correlation posterior_correlation.json``
(:func:`~gtsam_mig.io.correlation_spec.with_replaced_covariances` and the document's joint).

A check point's error e (ENU at the true point, m) is inside its CE90 when |e_EN| <= CE90 (the
horizontal 2x2 covariance's 90% circle) and inside LE90 when |e_U| <= LE90; honest figures are
inside 90% of the time, and e' C^-1 e (3-D) averages 3. Without control the block's datum
error (the biases' common part, which the tie points cannot see) dominates and is shared by every
check point of a trial, so the intervals are clustered by trial (:meth:`PosteriorCoverage.interval`).
"""

from __future__ import annotations

import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.batch.inputs import BatchObservations
from gtsam_mig.estimation.batch.solve import geoposition_many
from gtsam_mig.experiments.bundle_testbed import rpc_images
from gtsam_mig.experiments.synthetic import TRUTH_LATLONH
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.imagery.rpc_bundle import adjust, build_problem
from gtsam_mig.imagery.stack import StackImage
from gtsam_mig.io.bundle_outputs import write_outputs
from gtsam_mig.io.correlation_spec import read_image_correlation_spec, with_replaced_covariances
from gtsam_mig.io.images import load_images
from gtsam_mig.io.posterior_correlation import FILE_NAME, reader_id
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

#: The two ways of locating the check points: the adjusted files with the bundle's document, and alone.
ROUTES = ("posterior", "files alone")
#: Tie and check points: +/- this (m) east and north of the testbed's centre, +/- 60 m in height.
HALF_SIZE_M = 1500.0


@dataclass(frozen=True)
class PosteriorCoverage:
    """Per trial t, check point j and route r (:data:`ROUTES`): inside CE90, inside LE90, e' C^-1 e."""

    inside_ce90: NDArray[np.bool_]  # (T, m, 2)
    inside_le90: NDArray[np.bool_]  # (T, m, 2)
    mahalanobis: NDArray[np.float64]  # (T, m, 2), 3 degrees of freedom

    @property
    def trials(self) -> int:
        return self.inside_ce90.shape[0]

    def rate(self, figure: str, route: int) -> float:
        """The fraction of check points inside `figure` ("ce90" or "le90") on `route`."""
        return float(self._inside(figure)[:, :, route].mean())

    def interval(self, figure: str, route: int, level: float = 0.95) -> tuple[float, float]:
        """The `level` interval of :meth:`rate` in the normal approximation, its variance from the
        spread of the trials' rates (the check points of a trial share its datum error: not m*T
        independent draws)."""
        from scipy import stats

        per_trial = self._inside(figure)[:, :, route].mean(axis=1)
        half = (
            stats.norm.ppf(0.5 + level / 2) * per_trial.std(ddof=1) / np.sqrt(self.trials) if self.trials > 1 else 1.0
        )
        rate = float(per_trial.mean())
        return max(0.0, rate - half), min(1.0, rate + half)

    def _inside(self, figure: str) -> NDArray[np.bool_]:
        if figure not in ("ce90", "le90"):
            raise InputError(f"figure must be 'ce90' or 'le90', got {figure!r}")
        return self.inside_ce90 if figure == "ce90" else self.inside_le90


def _measure(
    images: list[StackImage],
    models: list[BiasedRPCModel],
    biases: NDArray[np.float64],
    prefix: str,
    n: int,
    frame: LocalFrame,
    pixel_sigma: float,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], TiePoints]:
    """n ground points (geodetic) and their measurements in every image through the true RPC + bias + noise."""
    enu = np.column_stack([rng.uniform(-HALF_SIZE_M, HALF_SIZE_M, (n, 2)), rng.uniform(-60.0, 60.0, n)])
    geodetic = frame.to_crs(enu, GEODETIC)
    rows = []
    for image, model, bias in zip(images, models, biases):
        noise = rng.multivariate_normal(np.zeros(2), model.random_covariance + pixel_sigma**2 * np.eye(2), size=n)
        pixels = image.rpc.ground_to_image(geodetic) + bias + noise
        rows += [(f"{prefix}{j}", image.image_id, pixels[j]) for j in range(n)]
    return geodetic, TiePoints.from_rows(*zip(*rows))


def _locate(folder: Path, checks: TiePoints, pixel_sigma: float, with_document: bool):
    """The check points located as ``locate-many --images <folder>/*_rpc.txt [--correlation <document>]``."""
    adjusted = load_images(sorted(folder.glob("*_rpc.txt")))
    sensors, extra = {}, {}
    for image in adjusted:
        model = BiasedRPCModel(image.rpc)  # the accuracy the written file states
        sensors[image.image_id], extra[image.image_id] = model, model.random_covariance
    document = folder / FILE_NAME
    if with_document:
        sensors = with_replaced_covariances(sensors, document)
    observations = BatchObservations.from_tiepoints(checks, sensors, pixel_sigma, extra)
    joint = None
    if with_document:
        joint = read_image_correlation_spec(
            document, list(observations.image_ids), [s.parameter_covariance for s in observations.sensors]
        )
    return geoposition_many(observations, correlation=joint)


def posterior_coverage_trials(
    n_trials: int,
    n_ties: int = 30,
    n_checks: int = 5,
    err_bias: float = 5.0,
    err_rand: float = 0.01,
    pixel_sigma: float = 0.2,
    seed: int = 0,
    progress: Progress | None = None,
) -> PosteriorCoverage:
    """`n_trials` independent adjustments and their check points (module docstring); the images'
    RPCs state ERR_BIAS `err_bias` and ERR_RAND `err_rand` (m), the matching sigma is `pixel_sigma`.

    Raises
    ------
    InputError
        Fewer than one trial or check point, or a check point that could not be located.
    """
    if n_trials < 1 or n_checks < 1:
        raise InputError(f"need at least one trial and one check point, got {n_trials} and {n_checks}")
    models, _ = rpc_images(3, err_bias=err_bias, err_rand=err_rand)
    images = [StackImage(f"image{i}", f"image{i}_rpc.txt", m.rpc, None, False) for i, m in enumerate(models)]
    lat, lon, h = TRUTH_LATLONH
    frame = LocalFrame.at([lon, lat, h], GEODETIC)
    rng = np.random.default_rng(seed)
    shape = (n_trials, n_checks, len(ROUTES))
    inside_ce90, inside_le90, mahalanobis = np.zeros(shape, bool), np.zeros(shape, bool), np.zeros(shape)
    for t in range(n_trials):
        biases = np.array([rng.multivariate_normal(np.zeros(2), m.parameter_covariance) for m in models])
        _, ties = _measure(images, models, biases, "t", n_ties, frame, pixel_sigma, rng)
        truth, checks = _measure(images, models, biases, "c", n_checks, frame, pixel_sigma, rng)
        # the adjusted files are named <image>_rpc: the check points' image ids as a reader of them has them
        checks = TiePoints.from_rows(
            [checks.point_ids[p] for p in checks.point_index],
            [reader_id(checks.image_ids[i], False) for i in checks.image_index],
            checks.pixels,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the bundle's notes and warnings are not what is measured
            result = adjust(build_problem(images, ties, pixel_sigma=pixel_sigma), loss=None)
        with tempfile.TemporaryDirectory() as folder:
            write_outputs(result, folder)
            for r, with_document in enumerate((True, False)):
                located = _locate(Path(folder), checks, pixel_sigma, with_document)
                if not located.ok.all():
                    raise InputError(f"trial {t}: check points not located: {located.errors}")
                for k, point_id in enumerate(located.point_ids):
                    j = int(point_id[1:])
                    row = located.points[k]
                    error = LocalFrame.at(truth[j], GEODETIC).from_crs(row["point_geodetic"][None], GEODETIC)[0]
                    inside_ce90[t, j, r] = np.hypot(error[0], error[1]) <= row["ce90"]
                    inside_le90[t, j, r] = abs(error[2]) <= row["le90"]
                    mahalanobis[t, j, r] = error @ np.linalg.solve(row["covariance_enu"], error)
        if progress is not None:
            progress(t + 1, n_trials, f"CE90 coverage {inside_ce90[: t + 1, :, 0].mean():.3f} with the posterior")
    return PosteriorCoverage(inside_ce90, inside_le90, mahalanobis)
