"""The files of an adjusted bundle: adjusted RPCs, per-image, per-point and GCP reports.

:func:`write_outputs` writes what :func:`gtsam_mig.imagery.rpc_bundle.adjust` found: each
image's adjusted RPC (:mod:`gtsam_mig.io.rpc_writer`, read back and checked), an ISD image's
adjusted ISD (:mod:`gtsam_mig.sensors.dg_isd_writer`, read back and checked) and the reports
(:mod:`gtsam_mig.io.reports`) behind ``gtsam-mig bundle --out``.

The accuracy written back (:func:`accuracy_written`): every adjusted RPC carries the
adjustment's own accuracy of its image, so that a tool reading it (GDAL, rpcm, ``gtsam-mig
locate``) works with the adjusted accuracy. ERR_BIAS is the image covariance of the adjustment
at the image centre, C = A C_p,post A' (px; an RPC image's posterior bias covariance), carried
to the ground at the image's scale B_h (:func:`~gtsam_mig.sensors.rpc_error.ground_to_pixel_scale`,
px per metre East / North at the RPC's offset point), C_g = B_h^-1 C B_h^-T, and written as RMS
per horizontal axis, sqrt(trace(C_g) / 2): the scalar RPC00B field cannot carry C_g's
anisotropy or the posterior correlation between images. ERR_RAND is the point-to-point error
the adjustment used (the file's, or the stated assumption). When the prior rested on an
assumption (``--assumed-bias-m``), the posterior is valid given it and is written all the same;
``summary.json``'s ``accuracy_written`` says so per image. A fixed image is not adjusted: its
RPC and accuracy are written as given.
"""

from __future__ import annotations

import csv
import json
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.imagery.rpc_bundle import GLOBAL_ALPHA, AdjustmentResult, ImageStatistics
from gtsam_mig.imagery.stack import StackImage
from gtsam_mig.io.posterior_correlation import FILE_NAME as POSTERIOR_FILE
from gtsam_mig.io.posterior_correlation import posterior_correlation
from gtsam_mig.io.reports import POINT_HEADER, RELIABILITY_HEADER, point_rows, write_csv, write_points_geojson
from gtsam_mig.io.rpc_writer import write_rpc_text, write_rpc_vrt
from gtsam_mig.plumbing.errors import CovarianceError, FileFormatError, GeometryError, InputError
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.dg_isd_writer import adjusted_samples, write_adjusted_isd
from gtsam_mig.sensors.parameter_subset import ParameterSubset
from gtsam_mig.sensors.pushbroom import PushbroomModel
from gtsam_mig.sensors.rpc import RPCCoefficients, RPCModel, RPCValidityWarning
from gtsam_mig.sensors.rpc_error import ground_to_pixel_scale
from gtsam_mig.sensors.rpc_readers import read_rpc

IMAGE_HEADER = ("image", "observations", "inliers", "mean_col_before_px", "mean_row_before_px", "rms_col_before_px",
                "rms_row_before_px", "mean_col_after_px", "mean_row_after_px", "rms_col_after_px", "rms_row_after_px",
                "bias_col_px", "bias_row_px", "sigma_bias_col_px", "sigma_bias_row_px", "bias_correlation", "rpc_exact",
                "model", "err_bias_m", "err_rand_m", "rpc_fit_max_px", "median_convergence_deg")


#: One row per image observation (tie point or GCP measurement; the DEM's height measurements are
#: counted in summary.json): its pixel, residual (measured - projected, px) at the adjustment, the
#: test (for inliers the final fit's in-fit statistic; for a rejected observation the statistic
#: that rejected it: withheld against the plain fit of the rest, or the robust fit's when its
#: point went with it; for one dropped with its point, its withheld statistic, untestable), Baarda's
#: redundancy number and MDB (in-fit only), the outcome and the robust pass that rejected it.
RESIDUAL_HEADER = ("image", "point_id", "kind", "col", "row", "residual_col_px", "residual_row_px", "statistic", "dof",
                   "p_value", "redundancy", "mdb_px", "status", "rejected_in_pass")


def residual_rows(result: AdjustmentResult) -> list[list[object]]:
    """The rows of ``residuals.csv`` (:data:`RESIDUAL_HEADER`), in the problem's observation order."""
    setup = result.setup
    problem = setup.problem
    statistics = result.solution.observation_statistics()
    status, passes = result.observation_status, result.rejection_pass
    fitted = status == "inlier"
    statistic, dof, p_value = statistics.statistic.copy(), statistics.dof.copy(), statistics.p_value.copy()
    for r in getattr(result.robust, "rejected", []):
        statistic[r.index], dof[r.index], p_value[r.index] = r.statistic, 2, r.p_value
    rows = []
    for m in np.flatnonzero(~setup.dem_rows):
        j, i = int(problem.point_index[m]), int(problem.image_index[m])
        mdb = float(result.reliability.mdb[m]) if fitted[m] and np.isfinite(result.reliability.mdb[m]) else float("nan")
        rows.append([setup.images[i].image_id, setup.point_ids[j], "gcp" if setup.is_gcp[j] else "tie",
                     *map(float, problem.measurements[m]), *map(float, result.residuals[m]), float(statistic[m]),
                     int(dof[m]), float(p_value[m]),
                     float(result.reliability.redundancy[m]) if fitted[m] else float("nan"), mdb, str(status[m]),
                     int(passes[m]) or ""])
    return rows


def point_table(result: AdjustmentResult) -> tuple[tuple[str, ...], list[list[object]]]:
    """The header and rows of ``points.csv`` (:func:`gtsam_mig.io.reports.point_rows`, with reliability
    and each point's median convergence angle)."""
    setup = result.setup
    kinds = ["gcp" if g else "tie" for g in setup.is_gcp]
    header = POINT_HEADER + (("dem_dh",) if result.dem_difference is not None else ()) + RELIABILITY_HEADER + ("convergence_deg",)
    reliability = (result.largest_mdb_px, np.array([p.max_shift for p in result.point_reliability]),
                   np.array([not p.untestable for p in result.point_reliability]))
    rows = point_rows(setup.point_ids, kinds, result.points_lonlath, result.covariances_enu, result.ce90, result.le90,
                      result.views, result.residual_rms, result.point_inlier, result.dem_difference, reliability)
    convergence = result.convergence.point_median_deg if result.convergence is not None else np.full(len(rows), np.nan)
    for row, angle in zip(rows, convergence):
        row.append(float(angle))
    return header, rows


#: ``pairs.csv`` (``gtsam-mig bundle --pairs``): per pair of points, the distance and the ellipsoidal
#: height difference (second - first) with their sigmas and 90% intervals from the points' joint
#: covariance (:meth:`~gtsam_mig.estimation.bundle.BundleSolution.relative_accuracy`), and the
#: sigmas were the two points' errors independent (what their shared images save); status "ok" or
#: why a pair has no numbers (a point rejected from the fit).
PAIR_HEADER = ("point_id_1", "point_id_2", "distance_m", "distance_sigma_m", "distance_low90_m", "distance_high90_m",
               "height_difference_m", "height_difference_sigma_m", "height_difference_low90_m",
               "height_difference_high90_m", "independent_distance_sigma_m", "independent_height_difference_sigma_m",
               "status")


def read_point_pairs(path: str | Path) -> list[tuple[str, str]]:
    """The point-id pairs of a ``--pairs`` file: CSV of two ids a row; an optional header row
    ``point_id_1,point_id_2``; blank rows and rows starting with # are skipped.

    Raises
    ------
    FileFormatError
        A row without exactly two non-empty ids, a pair of one point with itself, or no pair.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"cannot read the point pairs: {exc}", path) from exc
    pairs = []
    for line, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        ids = [v.strip() for v in row]
        if line == 1 and ids == ["point_id_1", "point_id_2"]:
            continue
        if len(ids) != 2 or not all(ids):
            raise FileFormatError(f"expected two point ids, got {row!r}", path, line)
        if ids[0] == ids[1]:
            raise FileFormatError(f"point {ids[0]!r} paired with itself: a distance needs two points", path, line)
        pairs.append((ids[0], ids[1]))
    if not pairs:
        raise FileFormatError("no point pairs", path)
    return pairs


def check_point_pairs(pairs: Sequence[tuple[str, str]], point_ids: Sequence[str], path: str | Path) -> None:
    """Refuse (before the adjustment) a pair naming a point the bundle does not have."""
    known = set(point_ids)
    for a, b in pairs:
        for name in (a, b):
            if name not in known:
                raise InputError(f"--pairs {path}: point {name!r} is not a tie point or GCP of the bundle")


def pair_rows(result: AdjustmentResult, pairs: Sequence[tuple[str, str]]) -> list[list[object]]:
    """The rows of ``pairs.csv`` (:data:`PAIR_HEADER`)."""
    index = {name: j for j, name in enumerate(result.setup.point_ids)}
    rows = []
    for a, b in pairs:
        try:
            r = result.solution.relative_accuracy(index[a], index[b])
        except (GeometryError, CovarianceError) as exc:
            rows.append([a, b, *[float("nan")] * 10, str(exc)])
            continue
        rows.append([a, b, r.distance, r.distance_sigma, *map(float, r.distance_interval90), r.height_difference,
                     r.height_difference_sigma, *map(float, r.height_difference_interval90), r.independent_distance_sigma,
                     r.independent_height_difference_sigma, "ok"])
    return rows


def write_outputs(result: AdjustmentResult, out: str | Path, global_alpha: float = GLOBAL_ALPHA,
                  pairs: Sequence[tuple[str, str]] | None = None) -> dict[str, object]:
    """Adjusted RPCs and reports into folder `out`; each RPC is read back and checked.

    Files: ``<image>_rpc.txt`` (GDAL RPC text; also the sidecar name GDAL looks for next to
    ``<image>.tif``), ``<image>.vrt`` for raster inputs (the image with the adjusted RPC),
    ``images.csv``, ``points.csv``, ``points.geojson``, ``residuals.csv`` (every image
    observation: :data:`RESIDUAL_HEADER`), ``gcp_report.csv`` (with GCPs), ``pairs.csv`` (with
    `pairs`: :data:`PAIR_HEADER`), ``posterior_correlation.json`` (the adjusted RPC images' full posterior, for
    ``locate-many --correlation``: :mod:`gtsam_mig.io.posterior_correlation`) and ``summary.json``.
    Returns the summary, with ``rpc_check``: for every image, the largest
    pixel difference between the re-read RPC (by :func:`read_rpc`) and the adjusted model at the
    adjusted points, and the global test at level `global_alpha`.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    setup = result.setup
    problem = setup.problem
    written: list[str] = []
    checks, isd_checks = {}, {}
    accuracy = accuracy_written(result)
    for i, (image, stats, model) in enumerate(zip(setup.images, result.images, setup.models)):
        coefficients = replace(stats.folded.coefficients, err_bias=accuracy[i]["err_bias_m"], err_rand=accuracy[i]["err_rand_m"])
        if isinstance(model, ParameterSubset) and isinstance(model.base, PushbroomModel) and model.n_parameters and image.isd:
            isd, isd_checks[image.image_id] = _write_isd(out, image, model, stats, coefficients, result, i)
            written.append(str(isd))
        text = write_rpc_text(out / f"{image.image_id}_rpc.txt", coefficients)
        written.append(str(text))
        if image.raster and image.size is not None:
            written.append(str(write_rpc_vrt(out / f"{image.image_id}.vrt", coefficients, image.path, image.size, image.dtype or "uint16")))
        reread = read_rpc(text).model
        rows = np.flatnonzero(problem.image_index == i)
        if len(rows):
            ground = result.points_lonlath[problem.point_index[rows]]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RPCValidityWarning)
                native = problem.frame.to_crs(result.points_enu[problem.point_index[rows]], model.crs)
                difference = reread.ground_to_image(ground) - model.ground_to_image(native, result.solution.parameters[i])
            checks[image.image_id] = float(np.max(np.abs(difference)))
    image_rows = []
    for s, written_accuracy in zip(result.images, accuracy):
        sd = np.sqrt(np.diag(s.shift_covariance_px))
        correlation = s.shift_covariance_px[0, 1] / (sd[0] * sd[1]) if np.all(sd > 0) else float("nan")
        image_rows.append([s.image_id, s.observations, s.inliers, *map(float, s.mean_before), *map(float, s.rms_before),
                           *map(float, s.mean_after), *map(float, s.rms_after), *map(float, s.shift_px), *map(float, sd),
                           float(correlation), int(s.folded.exact), s.model,
                           *(float("nan") if written_accuracy[k] is None else float(written_accuracy[k]) for k in ("err_bias_m", "err_rand_m")),
                           float(s.folded.max_error), float(s.median_convergence_deg)])
    written.append(str(write_csv(out / "images.csv", IMAGE_HEADER, image_rows)))
    header, rows = point_table(result)
    written.append(str(write_csv(out / "points.csv", header, rows)))
    written.append(str(write_points_geojson(out / "points.geojson", problem.frame, result.points_enu, header, rows,
                                            result.covariances_enu)))
    if result.gcp_rows:
        gcp_table = [[g["gcp"], *g["offset_enu_m"], g["horizontal_offset_m"], g["ce90_m"], g["le90_m"],
                      ";".join(f"{k}:{v[0]:+.3f}/{v[1]:+.3f}" for k, v in g["image_residuals_px"].items()), g["status"],
                      ";".join(f"{k}:{v['statistic']:.4g}{'' if v['used'] else '(rejected)'}" for k, v in g["images"].items())]
                     for g in result.gcp_rows]
        written.append(str(write_csv(out / "gcp_report.csv", ("gcp", "d_east_m", "d_north_m", "d_up_m", "horizontal_m", "ce90_m",
                                                              "le90_m", "image_residuals_col_row_px", "status",
                                                              "image_statistics"), gcp_table)))
    written.append(str(write_csv(out / "residuals.csv", RESIDUAL_HEADER, residual_rows(result))))
    if pairs:
        written.append(str(write_csv(out / "pairs.csv", PAIR_HEADER, pair_rows(result, pairs))))
    document, posterior = posterior_correlation(result)
    if document is not None:
        path = out / POSTERIOR_FILE
        path.write_text(json.dumps(document, indent=1), encoding="utf-8")
        written.append(str(path))
    summary = result.to_dict(global_alpha)
    summary["posterior_correlation"] = posterior
    summary["rpc_check_max_px"] = checks
    summary["accuracy_written"] = accuracy
    if isd_checks:
        summary["isd_check_max_px"] = isd_checks
    summary["files"] = written + [str(out / "summary.json")]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float), encoding="utf-8")
    return summary


def output_names(image_ids: Sequence[str]) -> list[str]:
    """The names of the files :func:`write_outputs` may write for images `image_ids` (checked before a run)."""
    per_image = [name for i in image_ids for name in (f"{i}_rpc.txt", f"{i}.vrt", f"{i}_isd.xml")]
    return per_image + ["images.csv", "points.csv", "points.geojson", "gcp_report.csv", "residuals.csv", "summary.json",
                        "report.html", "pairs.csv", POSTERIOR_FILE]


def _bias_metres(rpc: RPCModel, covariance_px: NDArray[np.float64]) -> float:
    """RPC00B ERR_BIAS (RMS m per horizontal axis) of a bias covariance in pixels: B_h^-1 C B_h^-T."""
    inverse = np.linalg.inv(ground_to_pixel_scale(rpc))
    metres = inverse @ covariance_px @ inverse.T
    return float(np.sqrt(np.trace(metres) / 2))


def _error_metres(model: SensorModel, rpc: RPCModel) -> float | None:
    """The ERR_RAND (m) the adjustment used for an image: the measurement part of its model."""
    base = model.base if isinstance(model, ParameterSubset) else model
    stated = rpc.coefficients.err_rand
    if stated is not None:
        return stated
    source = getattr(base, "error_source", "") or getattr(model, "error_source", "")
    marker = "ERR_RAND "
    if marker in source:  # "ERR_RAND 0.3 m (assumed; file: unknown)"
        return float(source.split(marker, 1)[1].split(" ", 1)[0])
    return None


def accuracy_written(result: AdjustmentResult) -> list[dict]:
    """Per image, the ERR_BIAS / ERR_RAND (m) its adjusted RPC carries and where they come from (module docstring)."""
    rows = []
    for image, stats, model in zip(result.setup.images, result.images, result.setup.models):
        source = getattr(model, "error_source", "")
        assumed = "assumed" in source
        rand = _error_metres(model, image.rpc)
        if model.n_parameters == 0:
            rows.append({"image": image.image_id, "err_bias_m": image.rpc.coefficients.err_bias, "err_rand_m": rand,
                         "source": "fixed image: its RPC's accuracy as given", "rests_on_assumption": assumed})
            continue
        rows.append({"image": image.image_id, "err_bias_m": _bias_metres(image.rpc, stats.shift_covariance_px), "err_rand_m": rand,
                     "source": "posterior image covariance A C_p A' at the image centre, in metres at the image's scale "
                     "(RMS per horizontal axis)", "rests_on_assumption": assumed,
                     "image_covariance_ground_m2": _ground_covariance(image.rpc, stats).tolist()})
    return rows


def _ground_covariance(rpc: RPCModel, stats: ImageStatistics) -> NDArray[np.float64]:
    """C_g = B_h^-1 C B_h^-T (m^2, East / North): the anisotropic form ERR_BIAS summarises."""
    inverse = np.linalg.inv(ground_to_pixel_scale(rpc))
    return inverse @ stats.shift_covariance_px @ inverse.T


def _write_isd(out: Path, image: StackImage, model: ParameterSubset, stats: ImageStatistics, rpc: RPCCoefficients,
               result: AdjustmentResult, i: int) -> tuple[Path, float]:
    """``<image>_isd.xml``: the ISD with the adjusted samples, posterior covariances and refitted RPC,
    re-read and compared with the adjusted model at the adjusted points (px)."""
    base = model.base
    assert isinstance(base, PushbroomModel)
    full = base.parameters + model.full(stats.bias)
    covariance = np.zeros((len(full), len(full)))
    covariance[np.ix_(model.indices, model.indices)] = stats.bias_covariance
    estimated = np.zeros(len(full), dtype=bool)
    estimated[model.indices] = True
    ephemeris, attitude = adjusted_samples(base.geometry, full, covariance, estimated)
    path = write_adjusted_isd(image.path, out / f"{image.image_id}_isd.xml", ephemeris, attitude, rpc)
    reread = read_digitalglobe_isd(path).model()
    problem = result.setup.problem
    rows = np.flatnonzero(problem.image_index == i)
    if not len(rows):
        return path, 0.0
    ground = problem.frame.to_crs(result.points_enu[problem.point_index[rows]], base.crs)
    difference = reread.geometry.ground_to_image(ground, np.zeros((len(ground), len(full))), check_bounds=False) - \
        base.geometry.ground_to_image(ground, np.broadcast_to(full, (len(ground), len(full))).copy(), check_bounds=False)
    return path, float(np.max(np.abs(difference)))
