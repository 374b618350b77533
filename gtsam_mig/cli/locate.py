"""``gtsam-mig locate`` (plain or ``--robust``) and ``gtsam-mig convert``: one ground point from a file.

``locate FILE`` runs MIG on a projector log (``HOURMIG`` lines, ``.txt`` or ``.txt.xz``), a saved
synthetic testbed (``.npz``) or a JSON observation document (:mod:`gtsam_mig.io.observation_file`);
``--robust`` adds a robust loss and data snooping (:mod:`gtsam_mig.estimation.robust`). ``convert``
writes a projector log as a JSON observation document. ``--correlation SPEC.json`` (a
:mod:`gtsam_mig.io.correlation_spec` document) or ``--same-pass-rho R`` (the passes read from the
images' sensor files) declares known correlations between the images.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gtsam_mig.cli.common import LOSS_NAMES, add_force_argument, command, output_file, positive_float, probability
from gtsam_mig.plumbing.errors import CovarianceError, FileFormatError, InputError
from gtsam_mig.plumbing.progress import Progress, ProgressBar

if TYPE_CHECKING:  # the estimators, sensors and pyproj load when a command runs, not to print --help
    from pyproj import CRS

    from gtsam_mig.estimation.mig import GeopositionResult
    from gtsam_mig.estimation.robust import RobustGeopositionResult
    from gtsam_mig.geometry.correlation import JointParameterCovariance
    from gtsam_mig.geometry.observations import ImageObservation

#: Words that mark an RPC file in its first 4 kB (text, RPB, DIMAP, VRT, JSON crops).
RPC_MARKERS = ("LINE_OFF", "lineOffset", "LINE_NUM_COEFF", "Rational_Function_Model", "RPC00B", '"rpc"')
#: What `locate` reads; sensor-model files it recognises get a hint on how to wrap them.
SENSOR_FILE_HINT = (
    "locate needs the point's measurement in each image, not only a sensor model: write a JSON observation "
    'document, e.g. {{"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979", "images": '
    '[{{"measurement": [sample, line], "sensor": {{"type": "{kind}", "path": "{name}"}}}}, ...]}} '
    "(schema: gtsam_mig/io/observation_file.py; README, 'The JSON observation format')"
)


def _is_json(path: Path) -> bool:
    if path.suffix.lower() == ".json":
        return True
    try:
        with path.open("rb") as handle:
            return handle.read(64).removeprefix(b"\xef\xbb\xbf").lstrip().startswith(b"{")  # after a UTF-8 BOM
    except OSError as exc:
        raise FileFormatError(f"cannot read the file: {exc}", path) from exc


def _sensor_file_hint(path: Path) -> str | None:
    """How to wrap an RPC, ISD or GeoTIFF file in a JSON observation document; None for other files."""
    with path.open("rb") as handle:
        head = handle.read(4096)
    text = head.decode("latin-1")
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        what, kind, name = "a TIFF/GeoTIFF image", "rpc", f"{path.stem}.vrt"
        tail = f" (`gdal_translate -of VRT {path.name} {path.stem}.vrt` writes its RPC tags into a VRT the rpc sensor reads)"
    elif "<isd" in text or "<IMD" in text:
        what, kind, name, tail = "a DigitalGlobe ISD file", "digitalglobe_isd", path.name, ""
    elif path.suffix.lower() == ".rpb" or any(marker in text for marker in RPC_MARKERS):
        what, kind, name, tail = "an RPC file", "rpc", path.name, ""
    else:
        return None
    return f"{what}, not observations. " + SENSOR_FILE_HINT.format(kind=kind, name=name) + tail


def read_observations(path: str | Path, evaluation: int = 0) -> tuple[list[ImageObservation], np.ndarray | None, CRS | None]:
    """The observations, initial point and CRS of a projector log, ``.npz`` testbed or JSON document.

    Raises
    ------
    FileFormatError
        Missing, unreadable or unknown files; a sensor-model file (RPC, ISD, GeoTIFF) gets a hint
        on how to wrap it in a JSON observation document.
    """
    from gtsam_mig.io.observation_file import FORMAT_NAME, read_observation_file
    from gtsam_mig.io.projector_log import read_projector_log

    path = Path(path)
    if not path.exists():
        raise FileFormatError("no such file", path)
    if path.suffix == ".npz":
        from gtsam_mig.experiments.synthetic import SyntheticTestbed

        return SyntheticTestbed.load(path).observations(), None, None
    hint = _sensor_file_hint(path)
    if _is_json(path):
        try:
            document = read_observation_file(path)
        except FileFormatError as exc:
            if hint is None or FORMAT_NAME in path.read_text(encoding="latin-1"):
                raise  # an observation document's own error, not a sensor file
            raise FileFormatError(hint, path) from exc
        return document.observations, document.initial_point, document.crs
    if hint is not None:
        raise FileFormatError(hint, path)
    log = read_projector_log(path)
    return log.observations(evaluation=evaluation), log.start_point, log.crs


def _check_explicit_form(observations: Sequence[ImageObservation], path: Path) -> None:
    """--factor explicit carries only C_m on each measurement: refuse C_m = 0 before solving."""
    singular = [
        obs.image_id or str(i)
        for i, obs in enumerate(observations)
        if np.linalg.eigvalsh(obs.measurement_covariance)[0] <= 1e-12 * max(np.trace(obs.measurement_covariance), 1e-300)
    ]
    if singular:
        raise CovarianceError(
            f"{path.name}: --factor explicit needs a positive definite measurement covariance C_m in every image, "
            f"and {len(singular)} of {len(observations)} images have none (e.g. {singular[0]}; every file shipped "
            "with gtsam-mig has C_m = 0, all error being in C_p); use the folded form, --factor batched (the "
            "default) or per_image, which weights each image by W = (C_m + A C_p A')^-1"
        )


def read_correlation(
    path: str | Path, observations: Sequence[ImageObservation], spec: str | Path | None = None,
    same_pass_rho: float | None = None,
) -> JointParameterCovariance | None:
    """The joint C_p of `observations` (read from the file at `path`) from a correlation document
    `spec` or the same-pass fraction `same_pass_rho`, with sensor ids and times from the image
    files where they carry them; None when neither is given."""
    from gtsam_mig.geometry.correlation import ImageAcquisition
    from gtsam_mig.io.correlation_spec import declared_correlation, observation_file_acquisitions

    if spec is None and same_pass_rho is None:
        return None
    if spec is not None and same_pass_rho is not None:
        raise InputError("give --correlation or --same-pass-rho, not both")
    path = Path(path)
    acquisitions = (
        observation_file_acquisitions(path) if path.suffix != ".npz" and _is_json(path)
        else [ImageAcquisition(o.image_id) for o in observations]
    )
    return declared_correlation([o.image_id for o in observations], [o.sensor.parameter_covariance for o in observations],
                                acquisitions, spec, same_pass_rho, path.name)


def _with_replaced_covariances(observations: list[ImageObservation], spec: str | Path | None) -> list[ImageObservation]:
    """`observations` with the sensors' C_p that the correlation document `spec` replaces (a
    bundle's posterior, :func:`gtsam_mig.io.correlation_spec.with_replaced_covariances`)."""
    if spec is None:
        return observations
    from gtsam_mig.io.correlation_spec import with_replaced_covariances

    sensors = with_replaced_covariances({o.image_id: o.sensor for o in observations}, spec)
    return [dataclasses.replace(o, sensor=sensors[o.image_id]) for o in observations]


def locate_file(
    path: str | Path, evaluation: int = 0, factor: str = "batched", progress: Progress | None = None,
    correlation: str | Path | None = None, same_pass_rho: float | None = None,
) -> tuple[GeopositionResult, list[ImageObservation]]:
    """MIG from a projector log, a saved synthetic testbed (``.npz``) or a JSON observation document,
    optionally with known correlations (:func:`read_correlation`); the result and the observations
    it was fitted to."""
    from gtsam_mig.estimation.mig import geoposition

    observations, initial, crs = read_observations(path, evaluation)
    observations = _with_replaced_covariances(observations, correlation)
    if factor == "explicit":
        _check_explicit_form(observations, Path(path))
    joint = read_correlation(path, observations, correlation, same_pass_rho)
    result = geoposition(observations, initial, crs=crs, factor=factor, progress=progress, correlation=joint)  # type: ignore[arg-type]
    return result, observations


def reliability_dict(observations: Sequence[ImageObservation], result: GeopositionResult, alpha: float = 0.001) -> dict:
    """Baarda's reliability of a MIG fit for ``--json``: per image its redundancy, MDB (px) and
    testable directions, and for the point the largest shift an undetectable blunder can cause
    (None when some direction is untestable: a point seen twice, along its epipolar line).
    Written for independent images: with declared correlations it is not computed (a note says so)."""
    from gtsam_mig.estimation.reliability import mig_reliability
    from gtsam_mig.geometry.observations import ObservationSet

    if result.correlation is not None:
        return {"note": "not computed: the reliability figures assume independent images, and these are correlated"}
    blocks, point = mig_reliability(ObservationSet(observations), result, alpha)
    return {
        "alpha": blocks.alpha,
        "power": blocks.power,
        **point.to_dict(),
        "images": [
            {"image_id": o.image_id, "redundancy": float(blocks.redundancy[i]),
             "mdb_px": float(blocks.mdb[i]) if np.isfinite(blocks.mdb[i]) else None,
             "testable_directions": int(blocks.testable_directions[i]),
             "max_undetectable_shift_m": float(blocks.shift_norm[i])}
            for i, o in enumerate(observations)
        ],
    }


def format_reliability(reliability: dict) -> str:
    """One line of the text report: the largest undetectable shift, or why there is none."""
    if "note" in reliability:
        return f"reliability             {reliability['note']}"
    if reliability["untestable"]:
        return (f"reliability             not testable by residuals in some direction (a blunder there moves the "
                f"point {reliability['untestable_shift_per_sigma_m']:.3g} m per sigma unseen)")
    return (f"reliability             largest undetectable shift {reliability['max_undetectable_shift_m']:.4f} m "
            f"(alpha {reliability['alpha']:g}, power {reliability['power']:g})")


def crs_name(crs: CRS) -> str:
    """A label for printed coordinates: ECEF says so (pyproj names EPSG:4978 just "WGS 84"), and
    another body's Cartesian frame is "body-fixed"."""
    from gtsam_mig.geodesy.bodies import body_of
    from gtsam_mig.geodesy.frames import crs_label

    if crs.is_geocentric:
        if crs_label(crs) == "EPSG:4978":
            return "ECEF, EPSG:4978"
        return f"ECEF, {crs.name}" if body_of(crs).is_earth else crs.name
    label = crs_label(crs)
    return crs.name if label.startswith(("PROJCRS", "GEOGCRS", "COMPOUNDCRS", "BOUNDCRS")) else f"{crs.name}, {label}"


def convert_file(path: str | Path, output: str | Path, evaluation: int = 0) -> dict:
    """Write the observations of `path` as a JSON observation document at `output`; returns it."""
    from gtsam_mig.io.observation_file import observation_document

    if Path(path).suffix == ".npz":
        raise FileFormatError(
            "a synthetic testbed's physical pushbroom models have no JSON form; `gtsam-mig locate` reads the .npz", path
        )
    observations, initial, crs = read_observations(path, evaluation)
    document = observation_document(observations, crs or observations[0].sensor.crs, initial)
    Path(output).write_text(json.dumps(document, indent=1))
    return document


def locate_file_robust(
    path: str | Path, loss: str = "cauchy", threshold: float | None = None, alpha: float = 0.001,
    evaluation: int = 0, factor: str = "batched", correlation: str | Path | None = None,
    same_pass_rho: float | None = None,
) -> tuple[RobustGeopositionResult, list[ImageObservation]]:
    """Robust MIG with data snooping from any file `locate` reads; `loss` 'none': snooping only.
    Returns the result and the observations (all images, inliers and rejected)."""
    from gtsam_mig.estimation.robust import geoposition_robust
    from gtsam_mig.factors.losses import RobustLoss

    observations, initial, crs = read_observations(path, evaluation)
    observations = _with_replaced_covariances(observations, correlation)
    kernel = None if loss == "none" else RobustLoss(loss, threshold)  # type: ignore[arg-type]
    joint = read_correlation(path, observations, correlation, same_pass_rho)
    robust = geoposition_robust(observations, initial, loss=kernel, alpha=alpha, crs=crs, factor=factor,  # type: ignore[arg-type]
                                correlation=joint)
    return robust, observations


def format_robust(robust: RobustGeopositionResult) -> str:
    """The robust report: kernel, global tests, rejected images, then the inliers' MIG."""
    report = robust.report
    kernel = "none (data snooping only)" if robust.loss is None else f"{robust.loss.kind} at {robust.loss.threshold:g} sigma"

    def test(t) -> str:
        return f"{t.value:.4f}   (dof {t.dof}, p = {t.p_value:.3g})"

    lines = [
        f"robust loss             {kernel}; per-image test alpha = {report.alpha:g}",
        f"reference variance, all {test(report.global_before)}",
        f"reference variance, in  {test(report.global_after)}",
        f"rejected images         {len(report.rejected)} of {len(robust.image_ids)}",
    ]
    if report.unresolved:
        a, b = (robust.image_ids[i] for i in report.unresolved)
        lines.append(f"UNRESOLVED              images {a} and {b} cannot be told apart: neither is rejected, the fit holds "
                     "a blunder and the covariance below is not that of clean data")
    elif not report.identifiable:
        lines.append("                        the inliers' redundancy is too low to single out an image: global test only")
    if not report.global_test_passed:
        lines.append(f"GLOBAL TEST FAILS       p = {report.global_after.p_value:.3g} at alpha {report.alpha:g}: the inliers "
                     "are not explained by the stated errors; the covariance below is not to be trusted")
    if report.rejected:
        width = max(len(i) for i in robust.rejected_image_ids)
        lines.append(f"  {'image':<{width}}  {'statistic':>10}  {'p-value':>9}  {'redundancy':>10}")
        for image_id, r in zip(robust.rejected_image_ids, report.rejected):
            lines.append(f"  {image_id:<{width}}  {r.statistic:10.2f}  {r.p_value:9.2e}  {r.redundancy:10.3f}")
    return "\n".join(lines) + "\n" + format_result(robust.result)


def format_result(result: GeopositionResult, truth: np.ndarray | None = None) -> str:
    """A readable report of one MIG result."""
    e, n, u = result.sigmas_enu
    lon, lat, h = result.point_geodetic
    datum = "WGS 84" if result.body.is_earth else result.body.name
    lines = [
        f"images                  {result.n_images}",
        f"point ({crs_name(result.crs)})  " + "  ".join(f"{v:.4f}" for v in result.point),
        f"{f'lon, lat, h ({datum})':<23} {lon:.9f}  {lat:.9f} deg  {h:.4f} m",
        f"sigma E, N, U (m)       {e:.4f}  {n:.4f}  {u:.4f}",
        f"CE90 (m)                {result.ce90:.4f}   (circular-equivalent {result.ce90_circular:.4f})",
        f"LE90 (m)                {result.le90:.4f}",
        f"reference variance      {result.reference_variance.value:.4f}   "
        f"(dof {result.reference_variance.dof}, p = {result.reference_variance.p_value:.3f})",
        f"iterations              {result.iterations}   converged: {result.converged} ({result.convergence_reason})",
        f"Theorem 1               delta {result.theorem1.delta:.4g}, lambda_1 {result.theorem1.lambda_1:.4g} "
        f">= bound {result.theorem1.bound:.4g}: {result.theorem1.holds}",
    ]
    if result.correlation is not None:
        c = result.correlation
        floor = "none declared" if c.floor_enu is None else f"CE90 {c.floor_ce90:.4f} m, LE90 {c.floor_le90:.4f} m"
        lines += [
            (f"correlation             {c.model}: {c.n_groups} correlated groups, effective images "
             f"{c.effective_images:.1f} of {c.n_images}"),
            f"covariance floor        {floor}   (independence assumed: CE90 {c.independent_ce90:.4f} m)",
        ]
    if truth is not None:
        lines.insert(2, "error vs truth          " + "  ".join(f"{v:+.4f}" for v in result.point - truth))
    return "\n".join(lines)


def _add_robust_arguments(locate: argparse.ArgumentParser) -> None:
    locate.add_argument("--robust", action="store_true", help="robust loss + data snooping: reject blundered images")
    locate.add_argument("--loss", choices=(*LOSS_NAMES, "none"), help="robust kernel (default cauchy)")
    locate.add_argument("--threshold", type=positive_float, help="kernel threshold in sigmas (default: the kernel's own)")
    locate.add_argument("--alpha", type=probability, help="per-image test level (default 0.001)")


def run_locate_robust(args: argparse.Namespace) -> None:
    """The ``locate --robust`` command; the reliability is that of the final fit of the inliers."""
    alpha = 0.001 if args.alpha is None else args.alpha
    robust, observations = locate_file_robust(args.file, args.loss or "cauchy", args.threshold, alpha, args.evaluation,
                                              args.factor, args.correlation, args.same_pass_rho)
    inliers = [o for o, keep in zip(observations, robust.inlier) if keep]
    reliability = reliability_dict(inliers, robust.result, alpha)
    _print_and_report(args, {**robust.to_dict(), "reliability": reliability},
                      format_robust(robust) + "\n" + format_reliability(reliability))


def add_locate_parser(commands: argparse._SubParsersAction) -> None:
    locate = commands.add_parser(
        "locate", help="MIG of one ground point from an observation file",
        description="MIG of one ground point: its point, covariance, CE90/LE90 and reference variance from a "
        "projector log (the testbed format, .txt or .txt.xz), a saved synthetic testbed (.npz) or a JSON "
        "observation document (gtsam-mig convert writes one; an RPC or ISD file alone is a sensor model, "
        "not observations: wrap it in a JSON document). Geodetic output is longitude, latitude, height.",
    )
    locate.add_argument(
        "file", type=Path, help="projector log (.txt, .txt.xz), synthetic testbed (.npz) or JSON observation document"
    )
    locate.add_argument("--json", action="store_true", help="print one JSON object")
    locate.add_argument("--evaluation", type=int, default=0, help="projector log: which pass's partials (default 0)")
    locate.add_argument(
        "--factor", choices=("batched", "per_image", "explicit"), default="batched",
        help="graph form: batched (default; one vectorised factor, folded weight W = (C_m + A C_p A')^-1), "
        "per_image (one Python factor per image, the same weight; slow for many physical models) or explicit "
        "(sensor parameters as variables with prior C_p; needs a positive definite C_m in every image, which "
        "no shipped file has)",
    )
    locate.add_argument("--correlation", type=Path, metavar="SPEC.json",
                        help="known correlations between the images (a gtsam-mig-correlation JSON document)")
    locate.add_argument("--same-pass-rho", type=float, metavar="R",
                        help="images of one pass (from the images' sensor files) share a fraction R of each "
                        "parameter's error")
    _add_robust_arguments(locate)
    locate.add_argument("--report", type=Path, nargs="?", const=Path("report.html"), metavar="HTML",
                        help="also write a self-contained HTML page of the point's ellipse, residuals and tests "
                        "(default report.html; no extra needed)")
    add_force_argument(locate)
    locate.set_defaults(run=run_locate)


def _print_and_report(args: argparse.Namespace, document: dict, text: str) -> None:
    """The ``--json`` object or the text report on stdout, then ``--report``'s page of the object."""
    print(json.dumps(document, indent=2) if args.json else text)
    _write_report(args, document)


def _write_report(args: argparse.Namespace, document: dict) -> None:
    """``--report``: the page of the ``--json`` object."""
    if args.report is not None:
        from gtsam_mig.io.report_html import locate_report, write_report

        written = write_report(args.report, locate_report(document, f"gtsam-mig locate {args.file.name}"))
        print(f"wrote {written}", file=sys.stderr)


@command
def run_locate(args: argparse.Namespace) -> None:
    """The ``locate`` command, plain or ``--robust``."""
    if args.report is not None:
        output_file(args.report, "--report", args.force)
    if args.robust:
        run_locate_robust(args)
        return
    if (args.loss, args.threshold, args.alpha) != (None, None, None):
        raise InputError("--loss, --threshold and --alpha need --robust")
    bar = ProgressBar(delay=2.0, eta=False)  # Gauss-Newton steps: their number is not known ahead
    result, observations = locate_file(args.file, args.evaluation, args.factor, bar, args.correlation, args.same_pass_rho)
    reliability = reliability_dict(observations, result)
    _print_and_report(args, {**result.to_dict(), "reliability": reliability},
                      format_result(result) + "\n" + format_reliability(reliability))


def add_convert_parser(commands: argparse._SubParsersAction) -> None:
    convert = commands.add_parser(
        "convert", help="write a projector log as a JSON observation document",
        description="Write the observations of a projector log (or a JSON document, normalised) as a gtsam-mig "
        "JSON observation document, the format `locate` reads and observation_document() writes; edit it to "
        "add or drop images. Only linearized sensors have a JSON form (a .npz testbed's pushbroom models do not).",
    )
    convert.add_argument("file", type=Path, help="projector log (.txt, .txt.xz) or JSON observation document")
    convert.add_argument("output", type=Path, help="the JSON document to write")
    add_force_argument(convert)
    convert.add_argument("--evaluation", type=int, default=0, help="projector log: which pass's partials (default 0)")
    convert.set_defaults(run=run_convert)


@command
def run_convert(args: argparse.Namespace) -> None:
    """The ``convert`` command."""
    convert_file(args.file, output_file(args.output, "OUTPUT", args.force), args.evaluation)
    print(f"wrote {args.output}", file=sys.stderr)
