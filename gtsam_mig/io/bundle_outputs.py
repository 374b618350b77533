"""The files of an adjusted bundle: adjusted RPCs, per-image, per-point and GCP reports.

:func:`write_outputs` writes what :func:`gtsam_mig.imagery.rpc_bundle.adjust` found: each
image's adjusted RPC (:mod:`gtsam_mig.io.rpc_writer`, read back and checked) and the reports
(:mod:`gtsam_mig.io.reports`) behind ``gtsam-mig bundle --out``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.imagery.rpc_bundle import GLOBAL_ALPHA, AdjustmentResult
from gtsam_mig.io.reports import POINT_HEADER, RELIABILITY_HEADER, point_rows, write_csv, write_points_geojson
from gtsam_mig.io.rpc_writer import write_rpc_text, write_rpc_vrt
from gtsam_mig.sensors.rpc import RPCValidityWarning
from gtsam_mig.sensors.rpc_error import BiasedRPCModel, ground_to_pixel_scale
from gtsam_mig.sensors.rpc_readers import read_rpc

IMAGE_HEADER = ("image", "observations", "inliers", "mean_col_before_px", "mean_row_before_px", "rms_col_before_px",
                "rms_row_before_px", "mean_col_after_px", "mean_row_after_px", "rms_col_after_px", "rms_row_after_px",
                "bias_col_px", "bias_row_px", "sigma_bias_col_px", "sigma_bias_row_px", "bias_correlation", "rpc_exact")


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
    """The header and rows of ``points.csv`` (:func:`gtsam_mig.io.reports.point_rows`, with reliability)."""
    setup = result.setup
    kinds = ["gcp" if g else "tie" for g in setup.is_gcp]
    header = POINT_HEADER + (("dem_dh",) if result.dem_difference is not None else ()) + RELIABILITY_HEADER
    reliability = (result.largest_mdb_px, np.array([p.max_shift for p in result.point_reliability]),
                   np.array([not p.untestable for p in result.point_reliability]))
    rows = point_rows(setup.point_ids, kinds, result.points_lonlath, result.covariances_enu, result.ce90, result.le90,
                      result.views, result.residual_rms, result.point_inlier, result.dem_difference, reliability)
    return header, rows


def write_outputs(result: AdjustmentResult, out: str | Path, global_alpha: float = GLOBAL_ALPHA) -> dict[str, object]:
    """Adjusted RPCs and reports into folder `out`; each RPC is read back and checked.

    Files: ``<image>_rpc.txt`` (GDAL RPC text; also the sidecar name GDAL looks for next to
    ``<image>.tif``), ``<image>.vrt`` for raster inputs (the image with the adjusted RPC),
    ``images.csv``, ``points.csv``, ``points.geojson``, ``residuals.csv`` (every image
    observation: :data:`RESIDUAL_HEADER`), ``gcp_report.csv`` (with GCPs) and ``summary.json``.
    Returns the summary, with ``rpc_check``: for every image, the largest
    pixel difference between the re-read RPC (by :func:`read_rpc`) and the adjusted model at the
    adjusted points, and the global test at level `global_alpha`.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    setup = result.setup
    problem = setup.problem
    written: list[str] = []
    checks = {}
    for i, (image, stats, model) in enumerate(zip(setup.images, result.images, setup.models)):
        coefficients = stats.folded.coefficients
        # ERR_BIAS: the prior was an assumption -> unknown (-1); from the file -> the posterior bias in metres
        coefficients = replace(coefficients, err_bias=None, err_rand=image.rpc.coefficients.err_rand)
        if image.rpc.coefficients.err_bias is not None:
            coefficients = replace(coefficients, err_bias=_bias_metres(model, stats.bias_covariance[:2, :2]))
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
                difference = reread.ground_to_image(ground) - model.ground_to_image(ground, result.solution.parameters[i])
            checks[image.image_id] = float(np.max(np.abs(difference)))
    image_rows = []
    for s in result.images:
        sd = np.sqrt(np.diag(s.bias_covariance))[:2]
        correlation = s.bias_covariance[0, 1] / (sd[0] * sd[1]) if np.all(sd > 0) else float("nan")
        image_rows.append([s.image_id, s.observations, s.inliers, *map(float, s.mean_before), *map(float, s.rms_before),
                           *map(float, s.mean_after), *map(float, s.rms_after), *map(float, s.bias[:2]), *map(float, sd),
                           float(correlation), int(s.folded.exact)])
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
    summary = result.to_dict(global_alpha)
    summary["rpc_check_max_px"] = checks
    summary["files"] = written + [str(out / "summary.json")]
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float), encoding="utf-8")
    return summary


def output_names(image_ids: Sequence[str]) -> list[str]:
    """The names of the files :func:`write_outputs` may write for images `image_ids` (checked before a run)."""
    per_image = [name for i in image_ids for name in (f"{i}_rpc.txt", f"{i}.vrt")]
    return per_image + ["images.csv", "points.csv", "points.geojson", "gcp_report.csv", "summary.json"]


def _bias_metres(model: BiasedRPCModel, covariance_px: NDArray[np.float64]) -> float:
    """RPC00B ERR_BIAS (RMS m per horizontal axis) of a bias covariance in pixels: B_h^-1 C B_h^-T."""
    inverse = np.linalg.inv(ground_to_pixel_scale(model.rpc))
    metres = inverse @ covariance_px @ inverse.T
    return float(np.sqrt(np.trace(metres) / 2))
