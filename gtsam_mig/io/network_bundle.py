"""Bundle adjustment of a control network's CSM images, and its outputs (the ``bundle-network`` command).

:func:`adjust_network` builds the problem of
:meth:`~gtsam_mig.io.control_network_observations.NetworkImages.bundle_problem` (the a-priori
points as a height prior, usgscsm's parameter priors), solves it with robust data snooping
(:func:`~gtsam_mig.estimation.bundle.adjust_rejecting_outliers`: Cauchy-weighted solve, Baarda's
test at `alpha`, plain re-solve of the inliers, whose covariances are the honest ones) and reports
the residual RMS per image before (a-priori points, nominal parameters) and after (inliers), the
adjusted parameters against their prior sigmas, and every point's covariance in its own local
East-North-Up (Up its ellipsoid normal on the images' body) with CE90 / LE90.

:func:`write_network_outputs` writes the adjusted ``.net`` (points and covariances in body-fixed
metres, residuals measured minus computed, rejected measures flagged ``jigsaw_rejected``),
``points.csv`` / ``points.geojson`` in the body's geodetic coordinates (:mod:`gtsam_mig.io.reports`)
and ``summary.json``; optionally ``mig_points.csv``, the MIG of every point from its measures
alone with the CSM parameter covariance folded in (:func:`locate_network_points`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.batch import BatchResult, geoposition_many
from gtsam_mig.estimation.bundle import BundleSolution, RobustBundleResult, adjust_rejecting_outliers
from gtsam_mig.io.control_network_observations import NetworkImages, local_to_frame_rotations
from gtsam_mig.io.isis_controlnet import write_control_network
from gtsam_mig.io.reports import POINT_HEADER, point_rows, write_csv, write_points_geojson
from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.sensors.csm_linescan import N_PARAMETERS, PARAMETER_NAMES, CsmLinescanModel
from gtsam_mig.sensors.parameter_subset import ParameterSubset

#: Defaults of the command and the example, justified in the README section: a-priori points
#: from a DEM known to 75 m in height and only loosely (1 km) in position; 0.5 px per axis for
#: ISIS sub-pixel registration (the network states none).
PIXEL_SIGMA = 0.5
HEIGHT_SIGMA = 75.0
HORIZONTAL_SIGMA = 1000.0
#: Named choices of adjusted parameters (indices into usgscsm's 16).
PARAMETER_SETS = {
    "all": tuple(range(N_PARAMETERS)),
    "position-attitude": (0, 1, 2, 6, 7, 8),
    "attitude": (6, 7, 8),
}


def parse_parameter_set(text: str) -> tuple[int, ...]:
    """A name of :data:`PARAMETER_SETS` or comma-separated indices 0..15."""
    if text in PARAMETER_SETS:
        return PARAMETER_SETS[text]
    try:
        indices = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise InputError(
            f"parameters must be one of {', '.join(PARAMETER_SETS)} or indices like 0,1,2, got {text!r}"
        ) from None
    if any(not 0 <= i < N_PARAMETERS for i in indices) or len(set(indices)) != len(indices):
        raise InputError(f"parameter indices must be distinct, in 0..{N_PARAMETERS - 1}: got {text!r}")
    return indices


def residual_rms(
    residuals: NDArray[np.float64], image_index: NDArray[np.intp], n_images: int, mask: NDArray[np.bool_] | None = None
) -> NDArray[np.float64]:
    """(N, 2) RMS of the [sample, line] residuals of each image's rows in `mask` (NaN for none)."""
    keep = np.ones(len(residuals), dtype=bool) if mask is None else mask
    counts = np.bincount(image_index[keep], minlength=n_images)
    out = np.full((n_images, 2), np.nan)
    for axis in range(2):
        sums = np.bincount(image_index[keep], weights=residuals[keep, axis] ** 2, minlength=n_images)
        out[:, axis] = np.where(counts > 0, np.sqrt(sums / np.maximum(counts, 1)), np.nan)
    return out


@dataclass
class NetworkAdjustment:
    """The outcome of :func:`adjust_network`.

    Attributes
    ----------
    images : NetworkImages
    robust : RobustBundleResult
        Its ``solution`` is the plain fit of the inliers.
    active : tuple of int
        The adjusted CSM parameters (indices into :data:`PARAMETER_NAMES`).
    residuals_before : (M, 2)
        Measured minus computed at the a-priori points with nominal parameters (px).
    covariances_local : (P, 3, 3)
        Each point's covariance in its own local ENU (m^2); NaN for points left without an estimate.
    ce90, le90 : (P,)
        From `covariances_local` (m).
    settings : dict
        pixel_sigma, height_sigma, horizontal_sigma, loss, alpha.
    seconds : float
        Wall time of the adjustment.
    """

    images: NetworkImages
    robust: RobustBundleResult
    active: tuple[int, ...]
    residuals_before: NDArray[np.float64]
    covariances_local: NDArray[np.float64]
    ce90: NDArray[np.float64]
    le90: NDArray[np.float64]
    settings: dict[str, Any]
    seconds: float

    @property
    def solution(self) -> BundleSolution:
        return self.robust.solution

    def points_ecef(self) -> NDArray[np.float64]:
        """(P, 3) adjusted points, body-fixed metres."""
        return self.solution.problem.frame.to_ecef(self.solution.points).reshape(-1, 3)

    def covariances_ecef(self) -> NDArray[np.float64]:
        """(P, 3, 3) their covariances in body-fixed axes (m^2), as ISIS stores them."""
        frame = self.solution.problem.frame
        jacobian = frame.jacobian_to_crs(self.solution.points.reshape(-1, 3), frame.body.geocentric)
        return jacobian @ self.solution.point_covariances() @ np.transpose(jacobian, (0, 2, 1))

    def rms_before(self) -> NDArray[np.float64]:
        """(N, 2) per-image [sample, line] RMS (px) at the a-priori points, nominal parameters."""
        return residual_rms(self.residuals_before, self.images.image_index, len(self.images.models))

    def rms_after(self) -> NDArray[np.float64]:
        """(N, 2) per-image RMS (px) of the inliers after the adjustment."""
        return residual_rms(
            self.solution.residuals(), self.images.image_index, len(self.images.models), self.robust.inlier
        )

    def parameters(self) -> list[NDArray[np.float64]]:
        """Each image's adjusted 16 usgscsm parameters (zero where not active)."""
        return [self._full(i, self.solution.parameters[i]) for i in range(len(self.images.models))]

    def _full(self, i: int, values: NDArray[np.float64]) -> NDArray[np.float64]:
        image = self.solution.problem.images[i]
        return image.full(values) if isinstance(image, ParameterSubset) else np.asarray(values, dtype=float)

    def adjusted_models(self) -> list[CsmLinescanModel]:
        """The images' models with the adjusted parameters as their nominal values and the
        adjustment's parameter covariance (active block; zero for the parameters held)."""
        out = []
        for i, (model, values) in enumerate(zip(self.images.models, self.parameters())):
            covariance = self.solution.parameter_covariance(i)
            image = self.solution.problem.images[i]
            full = image.full_covariance(covariance) if isinstance(image, ParameterSubset) else covariance
            out.append(model.with_parameters(model.parameters + values, full))
        return out

    def parameter_table(self) -> list[dict[str, Any]]:
        """Per image and active parameter: value, prior and posterior sigma (m), value / prior sigma."""
        rows = []
        for i, name in enumerate(self.images.names):
            prior = np.sqrt(np.diag(self.images.models[i].parameter_covariance))[list(self.active)]
            posterior = np.sqrt(np.diag(self.solution.parameter_covariance(i)))
            for k, index in enumerate(self.active):
                value = float(self.solution.parameters[i][k])
                rows.append(
                    {
                        "image": name,
                        "index": index,
                        "parameter": PARAMETER_NAMES[index],
                        "value_m": value,
                        "prior_sigma_m": float(prior[k]),
                        "posterior_sigma_m": float(posterior[k]),
                        "prior_sigmas": value / float(prior[k]),
                    }
                )
        return rows

    def accuracy_by_view_set(self) -> dict[str, dict[str, float]]:
        """Per set of images ("P15+P17", ...): points and median CE90 / LE90 (m) of those estimated."""
        labels = np.array(self.images.view_sets())
        out = {}
        for label in sorted(set(labels), key=lambda s: (-s.count("+"), s)):
            rows = (labels == label) & np.isfinite(self.le90)
            out[label] = {
                "points": int(np.sum(labels == label)),
                "estimated": int(rows.sum()),
                "median_ce90_m": float(np.median(self.ce90[rows])) if rows.any() else float("nan"),
                "median_le90_m": float(np.median(self.le90[rows])) if rows.any() else float("nan"),
            }
        return out

    def summary(self) -> dict[str, Any]:
        """A JSON-ready summary (``summary.json``)."""
        solution, robust = self.solution, self.robust
        before, after = self.rms_before(), self.rms_after()
        images = []
        for i, (name, serial) in enumerate(zip(self.images.names, self.images.serial_numbers)):
            rows = self.images.image_index == i
            images.append(
                {
                    "image": name,
                    "serial_number": serial,
                    "measures": int(rows.sum()),
                    "inliers": int(np.sum(rows & robust.inlier)),
                    "rms_before_px": {"sample": float(before[i, 0]), "line": float(before[i, 1])},
                    "rms_after_px": {"sample": float(after[i, 0]), "line": float(after[i, 1])},
                }
            )
        return {
            "body": self.images.body.name,
            "frame_origin_lonlath": solution.problem.frame.origin_lonlath.tolist(),
            "settings": self.settings,
            "adjusted_parameters": [PARAMETER_NAMES[k] for k in self.active],
            "points": self.images.n_points,
            "measures": len(self.images.image_index),
            "rejected_measures": len(robust.rejected),
            "unresolved_points": robust.unresolved_points.tolist(),
            "passes": [p.to_dict() for p in robust.passes],
            "reference_variance": solution.reference_variance,
            "dof": solution.dof,
            "converged": solution.converged,
            "iterations": solution.iterations,
            "images": images,
            "parameters": self.parameter_table(),
            "accuracy_by_view_set": self.accuracy_by_view_set(),
            "seconds": self.seconds,
        }


def adjust_network(
    images: NetworkImages,
    *,
    pixel_sigma: float = PIXEL_SIGMA,
    height_sigma: float = HEIGHT_SIGMA,
    horizontal_sigma: float = HORIZONTAL_SIGMA,
    active: Sequence[int] | None = None,
    loss: str | None = "cauchy",
    alpha: float = 0.001,
    passes: int = 3,
    progress: Progress | None = None,
) -> NetworkAdjustment:
    """Bundle-adjust the network's images (module docstring); `active` default all 16 parameters."""
    started = time.perf_counter()
    chosen = tuple(range(N_PARAMETERS)) if active is None else tuple(int(i) for i in active)
    wrapped = None if chosen == tuple(range(N_PARAMETERS)) else chosen  # all 16: the models themselves
    problem = images.bundle_problem(pixel_sigma, height_sigma, horizontal_sigma, wrapped)
    before = np.empty((len(images.image_index), 2))
    apriori = images.apriori_points()
    for i, model in enumerate(images.models):
        rows = np.flatnonzero(images.image_index == i)
        # the start may project a little outside the image: no bounds check for the 'before' figure
        unbounded = model.with_bounds_check(False)
        before[rows] = images.pixels[rows] - unbounded.ground_to_image(apriori[images.point_index[rows]])
    robust = adjust_rejecting_outliers(problem, loss=loss, alpha=alpha, passes=passes, progress=progress)
    covariances = robust.solution.point_covariances()
    rotations = local_to_frame_rotations(problem.frame, apriori)
    local = np.transpose(rotations, (0, 2, 1)) @ covariances @ rotations  # R' C R: frame ENU -> the point's own
    estimated = np.all(np.isfinite(local), axis=(1, 2))
    ce90 = np.full(len(local), np.nan)
    le90 = np.full(len(local), np.nan)
    for j in np.flatnonzero(estimated):
        ce90[j] = accuracy.ce90(local[j, :2, :2])
        le90[j] = accuracy.le90(local[j, 2, 2])
    settings = {
        "pixel_sigma": float(pixel_sigma),
        "height_sigma": float(height_sigma),
        "horizontal_sigma": float(horizontal_sigma),
        "loss": loss,
        "alpha": float(alpha),
    }
    return NetworkAdjustment(images, robust, chosen, before, local, ce90, le90, settings, time.perf_counter() - started)


def locate_network_points(
    images: NetworkImages, pixel_sigma: float = PIXEL_SIGMA, points: Sequence[int] | None = None
) -> BatchResult:
    """MIG of every point (or of `points`) from its measures alone, the CSM parameter covariance
    folded in (C_m + A C_p A', eq 5), started at the a-priori point; body-fixed metres."""
    chosen = np.arange(images.n_points) if points is None else np.asarray(points, dtype=np.intp)
    return geoposition_many(
        images.batch_observations(pixel_sigma, chosen),
        initial=images.apriori_points()[chosen],
        crs=images.body.geocentric,
    )


MIG_HEADER = (
    "point_id",
    "views",
    "status",
    "lon",
    "lat",
    "height",
    "sigma_e",
    "sigma_n",
    "sigma_u",
    "ce90",
    "le90",
    "reference_variance",
    "converged",
)


def write_network_outputs(
    adjustment: NetworkAdjustment, out: str | Path, mig: BatchResult | None = None
) -> dict[str, Path]:
    """The adjusted ``.net``, ``points.csv``, ``points.geojson``, ``summary.json`` (and with `mig`
    ``mig_points.csv``) in the folder `out` (created). Returns the paths by kind."""
    folder = Path(out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FileFormatError(f"cannot create the output folder: {exc}", folder) from exc
    images, solution, robust = adjustment.images, adjustment.solution, adjustment.robust
    n_measures = images.network.n_measures
    residuals = np.zeros((n_measures, 2))
    residuals[images.measure_row] = solution.residuals()
    rejected = np.zeros(n_measures, dtype=bool)
    rejected[images.measure_row] = ~robust.inlier
    covariances = adjustment.covariances_ecef()
    if not np.all(np.isfinite(covariances)):  # every point has its surface prior, so this cannot happen silently
        raise InputError("the adjustment left a point without a covariance: cannot write the network")
    network = images.network.with_adjustment(adjustment.points_ecef(), covariances, residuals, rejected)
    name = f"{images.network.header.network_id or 'network'}_adjusted.net"
    paths = {"network": write_control_network(folder / name, network)}
    frame = solution.problem.frame
    lonlath = frame.to_geodetic(solution.points).reshape(-1, 3)
    views = images.views()
    inlier_views = np.bincount(images.point_index[robust.inlier], minlength=images.n_points)
    squares = np.bincount(
        images.point_index[robust.inlier],
        weights=np.sum(solution.residuals()[robust.inlier] ** 2, axis=1),
        minlength=images.n_points,
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(squares / (2 * inlier_views))
    kinds = images.view_sets()
    rows = point_rows(
        images.network.point_ids,
        kinds,
        lonlath,
        adjustment.covariances_local,
        adjustment.ce90,
        adjustment.le90,
        views,
        rms,
        inlier_views >= 1,
    )
    paths["points_csv"] = write_csv(folder / "points.csv", POINT_HEADER, rows)
    paths["points_geojson"] = write_points_geojson(
        folder / "points.geojson", frame, solution.points, POINT_HEADER, rows, solution.point_covariances()
    )
    summary = adjustment.summary()
    if mig is not None:
        paths["mig_csv"] = _write_mig(folder / "mig_points.csv", mig, images)
        summary["mig"] = mig_summary(mig, images)
    path = folder / "summary.json"
    try:
        path.write_text(json.dumps(_json_ready(summary), indent=2, allow_nan=False), encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"cannot write the summary: {exc}", path) from exc
    paths["summary"] = path
    return paths


def mig_summary(mig: BatchResult, images: NetworkImages) -> dict[str, dict[str, float]]:
    """Per view set: points located, converged (and the largest |Delta| one more Gauss-Newton step
    would make, m), median MIG CE90 / LE90 (m)."""
    labels = np.array(images.view_sets())
    ok = mig.ok
    out = {}
    for label in sorted(set(labels), key=lambda s: (-s.count("+"), s)):
        rows = (labels == label) & ok
        out[label] = {
            "points": int(np.sum(labels == label)),
            "located": int(rows.sum()),
            "converged": int(np.sum(mig.points["converged"][rows])),
            # the batch's 1e-6 m step test meets the CSM line search's rounding: say how far from converged
            "max_remaining_correction_m": float(np.max(mig.points["remaining_correction"][rows]))
            if rows.any()
            else 0.0,
            "median_ce90_m": float(np.median(mig.points["ce90"][rows])) if rows.any() else float("nan"),
            "median_le90_m": float(np.median(mig.points["le90"][rows])) if rows.any() else float("nan"),
        }
    return out


def _write_mig(path: Path, mig: BatchResult, images: NetworkImages) -> Path:
    p = mig.points
    labels = images.view_sets()
    rows = [
        [
            mig.point_ids[j],
            labels[j],
            str(p["status"][j]),
            *(float(v) for v in p["point_geodetic"][j]),
            *(float(v) for v in p["sigmas_enu"][j]),
            float(p["ce90"][j]),
            float(p["le90"][j]),
            float(p["reference_variance"][j]),
            int(bool(p["converged"][j])),
        ]
        for j in range(len(p))
    ]
    return write_csv(path, MIG_HEADER, rows)


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as the command prints it."""
    lines = [
        (
            f"{summary['points']} points, {summary['measures']} measures on {summary['body']}; adjusted "
            f"{len(summary['adjusted_parameters'])} CSM parameters per image; reference variance "
            f"{summary['reference_variance']:.3f} (dof {summary['dof']}); {summary['rejected_measures']} measures "
            f"rejected, {len(summary['unresolved_points'])} points unresolved; {summary['seconds']:.1f} s"
        ),
        f"{'image':<34} {'measures':>8} {'inliers':>7}  RMS before (s, l) px   RMS after (s, l) px",
    ]
    for image in summary["images"]:
        b, a = image["rms_before_px"], image["rms_after_px"]
        lines.append(
            f"{image['image']:<34} {image['measures']:>8} {image['inliers']:>7}  "
            f"{b['sample']:8.3f} {b['line']:8.3f}      {a['sample']:8.3f} {a['line']:8.3f}"
        )
    lines.append(f"{'view set':<14} {'points':>6}  median CE90 m  median LE90 m")
    for label, row in summary["accuracy_by_view_set"].items():
        lines.append(f"{label:<14} {row['points']:>6}  {row['median_ce90_m']:13.1f}  {row['median_le90_m']:13.1f}")
    worst = max(summary["parameters"], key=lambda r: abs(r["prior_sigmas"]))
    lines.append(
        f"largest parameter correction: {worst['image']} {worst['parameter']} {worst['value_m']:.2f} m "
        f"= {worst['prior_sigmas']:.2f} prior sigma"
    )
    if "mig" in summary:
        lines.append("MIG per point (measures alone, C_p folded in):")
        for label, row in summary["mig"].items():
            lines.append(
                f"  {label:<12} {row['located']:>4} located  median CE90 {row['median_ce90_m']:.1f} m  "
                f"LE90 {row['median_le90_m']:.1f} m"
            )
    return "\n".join(lines)


def _json_ready(value: Any) -> Any:
    """NaN and infinities as null (strict JSON); numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
