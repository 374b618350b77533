"""The ``gtsam-mig`` command line.

``gtsam-mig testbed``
    MIG on the shipped 1000-image WorldView-1 testbed for n = 10, 100, 1000 (the README's main
    command): point, error vs truth, CE90/LE90, reference variance.
``gtsam-mig locate FILE [--json]``
    MIG of one ground point from a projector log (``HOURMIG`` lines, ``.txt`` or ``.txt.xz``) or
    a gtsam-mig JSON observation document (:mod:`gtsam_mig.io.observation_file`).
``gtsam-mig locate --robust [--loss cauchy] [--threshold K] [--alpha A] FILE``
    Robust MIG with data snooping (:mod:`gtsam_mig.estimation.robust`): the rejected images with their
    statistics, the global test before and after, and the inliers' MIG.
``gtsam-mig locate-many TIE_FILE --images RPC... --out results.csv``
    Batch MIG of every tie point (:mod:`gtsam_mig.estimation.batch`); image ids are the RPC files' names
    without their last extension; CSV, ``.npz`` or Parquet by the suffix of ``--out``.
``gtsam-mig experiment [--quick] [--out DIR] [--workers N] [--scheduler ADDRESS] [--rotate]``
    The paper's subset and self-projected covariance experiments (Figures 1-6) with CSVs and a
    markdown summary (:mod:`gtsam_mig.experiments.settergren2017`).
``gtsam-mig synthetic [--seed N] [--save FILE] [--json]``
    The synthetic 1000-image testbed on physical pushbroom models (:mod:`gtsam_mig.experiments.synthetic`):
    the same table as ``testbed``; ``locate FILE.npz`` runs MIG on a saved one.
``gtsam-mig landsat [--quick] [--json] [--sets N]``
    Levine (1981), Tables 1 and 3-6, next to the paper's numbers (:mod:`gtsam_mig.experiments.levine1981`).
``gtsam-mig landsat-filter CP_FILE [--dem DEM] [--json] [--residuals CSV] [--map PNG]``
    The MSS control-point filter on one scene's control points (:mod:`gtsam_mig.io.control_points`):
    automatic selection, outliers, global test, predicted 90% errors per pixel and worst pixel;
    heights of control points without one from a DEM GeoTIFF (:meth:`gtsam_mig.geometry.dem.DEM.valid_height_at`).
``gtsam-mig convert FILE OUT.json``
    A projector log as a JSON observation document (what
    :func:`~gtsam_mig.io.observation_file.observation_document` writes).
``gtsam-mig match IMAGE... --out TIES.csv [--dem DEM] [--height-range LOW HIGH]``
    Tie points from GeoTIFFs with RPC tags (:mod:`gtsam_mig.imagery.matching`).
``gtsam-mig bundle IMAGE... --ties TIES.csv [--gcp FILE.gcp] [--dem DEM] --out DIR``
    Robust bundle adjustment of RPC images into adjusted RPC files and reports
    (:mod:`gtsam_mig.imagery.rpc_bundle`).

Geodetic coordinates are printed and returned as longitude, latitude (degrees), ellipsoidal
height (m), the order of pyproj's ``always_xy`` and of the sensors.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pyproj import CRS

from gtsam_mig.estimation.mig import GeopositionResult, geoposition
from gtsam_mig.estimation.robust import RobustGeopositionResult, geoposition_robust
from gtsam_mig.geodesy.frames import crs_label
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io import datasets
from gtsam_mig.io.observation_file import FORMAT_NAME, observation_document, read_observation_file
from gtsam_mig.io.projector_log import read_projector_log
from gtsam_mig.plumbing.errors import CovarianceError, FileFormatError, InputError, MigError
from gtsam_mig.plumbing.progress import Progress, ProgressBar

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
            return handle.read(64).lstrip().startswith(b"{")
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


def locate_file(
    path: str | Path, evaluation: int = 0, factor: str = "batched", progress: Progress | None = None
) -> GeopositionResult:
    """MIG from a projector log, a saved synthetic testbed (``.npz``) or a JSON observation document."""
    observations, initial, crs = read_observations(path, evaluation)
    if factor == "explicit":
        _check_explicit_form(observations, Path(path))
    return geoposition(observations, initial, crs=crs, factor=factor, progress=progress)  # type: ignore[arg-type]


def crs_name(crs: CRS) -> str:
    """A label for printed coordinates: ECEF says so (pyproj names EPSG:4978 just "WGS 84")."""
    if crs.is_geocentric:
        return "ECEF, EPSG:4978" if crs_label(crs) == "EPSG:4978" else f"ECEF, {crs.name}"
    label = crs_label(crs)
    return crs.name if label.startswith(("PROJCRS", "GEOGCRS", "COMPOUNDCRS", "BOUNDCRS")) else f"{crs.name}, {label}"


def convert_file(path: str | Path, output: str | Path, evaluation: int = 0) -> dict:
    """Write the observations of `path` as a JSON observation document at `output`; returns it."""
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
    evaluation: int = 0, factor: str = "batched",
) -> RobustGeopositionResult:
    """Robust MIG with data snooping from any file `locate` reads; `loss` 'none': snooping only."""
    from gtsam_mig.factors.losses import RobustLoss

    observations, initial, crs = read_observations(path, evaluation)
    kernel = None if loss == "none" else RobustLoss(loss, threshold)  # type: ignore[arg-type]
    return geoposition_robust(observations, initial, loss=kernel, alpha=alpha, crs=crs, factor=factor)  # type: ignore[arg-type]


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
        f"rejected images         {len(report.rejected)} of {len(robust.image_ids)}"
        + ("" if report.identifiable else "   (redundancy too low to single out an image: global test only)"),
    ]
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
    lines = [
        f"images                  {result.n_images}",
        f"point ({crs_name(result.crs)})  " + "  ".join(f"{v:.4f}" for v in result.point),
        f"lon, lat, h (WGS 84)    {lon:.9f}  {lat:.9f} deg  {h:.4f} m",
        f"sigma E, N, U (m)       {e:.4f}  {n:.4f}  {u:.4f}",
        f"CE90 (m)                {result.ce90:.4f}   (circular-equivalent {result.ce90_circular:.4f})",
        f"LE90 (m)                {result.le90:.4f}",
        f"reference variance      {result.reference_variance.value:.4f}   "
        f"(dof {result.reference_variance.dof}, p = {result.reference_variance.p_value:.3f})",
        f"iterations              {result.iterations}   converged: {result.converged} ({result.convergence_reason})",
        f"Theorem 1               delta {result.theorem1.delta:.4g}, lambda_1 {result.theorem1.lambda_1:.4g} "
        f">= bound {result.theorem1.bound:.4g}: {result.theorem1.holds}",
    ]
    if truth is not None:
        lines.insert(2, "error vs truth          " + "  ".join(f"{v:+.4f}" for v in result.point - truth))
    return "\n".join(lines)


def synthetic_table(
    seed: int = 2017, sizes: Sequence[int] = (10, 100, 1000), progress: Progress | None = None
) -> tuple[list[GeopositionResult], str]:
    """MIG on balanced subsets of the synthetic testbed, and the table printed by ``synthetic``.

    `progress` is called after the testbed is built and after each MIG (the 1000-image one
    dominates: each physical model iterates its own ground-to-image).
    """
    from gtsam_mig.experiments.synthetic import SyntheticTestbed, balanced_indices
    from gtsam_mig.geodesy.frames import LocalFrame

    steps = 1 + len(sizes)
    if progress:
        progress(0, steps, "building the testbed")
    testbed = SyntheticTestbed.generate(seed)
    bundle = testbed.observation_set()
    truth = LocalFrame(testbed.truth_ecef)
    results = []
    for k, n in enumerate(sizes):
        if progress:
            progress(1 + k, steps, f"MIG n={n}")
        results.append(geoposition(bundle.subset(balanced_indices(n))))
    if progress:
        progress(steps, steps, "done")
    header = f"{'n':>5} {'dE':>8} {'dN':>8} {'dU':>8} {'CE90':>7} {'LE90':>7} {'refvar':>7} {'p':>6} {'iter':>5}"
    rows = [f"MIG on the synthetic WorldView-1 testbed (physical pushbroom models, seed {seed}); "
            "errors vs truth 36N 117.5W 1700 m, ENU metres", header, "-" * len(header)]
    for n, r in zip(sizes, results):
        e, nn, u = truth.from_ecef(r.point_ecef)
        rows.append(f"{n:>5} {e:+8.4f} {nn:+8.4f} {u:+8.4f} {r.ce90:7.3f} {r.le90:7.3f} "
                    f"{r.reference_variance.value:7.3f} {r.reference_variance.p_value:6.3f} {r.iterations:>5}")
    return results, "\n".join(rows)


def testbed_table(sizes: Sequence[int] = (10, 100, 1000)) -> tuple[list[GeopositionResult], str]:
    """MIG on balanced subsets of the shipped testbed, and the table printed by ``testbed``."""
    log = datasets.reference_testbed()
    results = [
        geoposition(log.observations(datasets.balanced_subset(n)), crs=log.crs) for n in sizes
    ]
    header = (
        f"{'n':>5} {'easting':>13} {'northing':>14} {'height':>10} "
        f"{'dE':>8} {'dN':>8} {'dH':>8} {'CE90':>7} {'LE90':>7} {'refvar':>7} {'p':>6}"
    )
    rows = [
        "MIG on the reference WorldView-1 testbed (UTM 11N, m; truth 455000 3984000 1700)",
        header,
        "-" * len(header),
    ]
    for n, r in zip(sizes, results):
        d = r.point - datasets.REFERENCE_TRUTH
        rows.append(
            f"{n:>5} {r.point[0]:13.4f} {r.point[1]:14.4f} {r.point[2]:10.4f} "
            f"{d[0]:+8.4f} {d[1]:+8.4f} {d[2]:+8.4f} {r.ce90:7.3f} {r.le90:7.3f} "
            f"{r.reference_variance.value:7.3f} {r.reference_variance.p_value:6.3f}"
        )
    rows.append(
        f"paper, n = 1000: error ({', '.join(f'{v:+.4f}' for v in datasets.PAPER_ERROR_N1000)}), "
        f"CE90 {datasets.PAPER_CE90_N1000} m, LE90 {datasets.PAPER_LE90_N1000} m"
    )
    return results, "\n".join(rows)


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _output_file(path: Path, option: str) -> Path:
    """Refuse an output path whose folder does not exist before the work starts."""
    folder = path.parent
    if not folder.is_dir():
        raise InputError(f"{option} {path}: the folder {folder} does not exist")
    if path.is_dir():
        raise InputError(f"{option} {path}: that is a folder")
    return path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gtsam-mig",
        description="Multi-Image Geopositioning with honest error estimates (Settergren & Merickel 2017), "
        "Hourglassing, and the Landsat-D MSS control-point filter (Levine 1981), on GTSAM. "
        "`gtsam-mig COMMAND -h` describes each command.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    testbed = commands.add_parser(
        "testbed", help="MIG on the shipped 1000-image testbed, n = 10, 100, 1000",
        description="MIG on the authors' real 1000-image WorldView-1 testbed (shipped): the ten real images, "
        "100 and all 1000; point, error vs truth, CE90/LE90, reference variance, next to the paper's result.",
    )
    testbed.add_argument("--json", action="store_true", help="print JSON instead of the table")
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
    experiment = commands.add_parser(
        "experiment", help="the paper's experiments: Figures 1-6, CSV, summary",
        description="Settergren & Merickel (2017) on the 1000-image testbed: MIG and Hourglass on 100 random "
        "subsets for each n in 4..100, 105..995 (27,600 of each) and the self-projected covariance study; "
        "writes subsets.csv, self_projected.csv, summary.md and figure1-6.png (figures need the 'plots' extra: "
        "pip install 'gtsam-mig[plots]').",
    )
    _add_robust_arguments(locate)
    experiment.add_argument("--quick", action="store_true", help="a small run (seconds) instead of the paper's")
    experiment.add_argument("--out", type=Path, default=Path("output/experiment"), help="output folder")
    experiment.add_argument(
        "--workers", type=_positive_int, default=None, help="processes (default: 1 with --quick, where starting a worker "
        "costs more than the run, else 2)"
    )
    experiment.add_argument("--scheduler", help="run on the Dask cluster at this address instead of local processes")
    experiment.add_argument("--seed", type=int, default=2017, help="random subsets' seed (default 2017)")
    experiment.add_argument("--no-figures", action="store_true", help="skip the PNG figures (no matplotlib needed)")
    experiment.add_argument(
        "--rotate", action="store_true", help="Hourglass on planes perpendicular to the mean ray instead of the "
        "paper's horizontal planes"
    )
    _locate_many_parser(commands)
    synthetic = commands.add_parser(
        "synthetic", help="MIG on the synthetic 1000-image pushbroom testbed",
        description="The paper's synthetic testbed rebuilt on physical pushbroom models (ten WorldView-1-like "
        "images x 100 perturbations, seeded): MIG on 10, 100 and 1000 of them, errors vs truth in ENU metres.",
    )
    synthetic.add_argument("--seed", type=int, default=2017, help="seed of the perturbations (default 2017)")
    synthetic.add_argument("--save", type=Path, help="also write the testbed (.npz) for `locate`")
    synthetic.add_argument("--json", action="store_true", help="print the three results as JSON")
    landsat = commands.add_parser(
        "landsat", help="Levine (1981): Tables 1, 3-6 of the MSS control-point filter",
        description="Levine (1981), the Landsat-D MSS control-point filter: Tables 1 and 3-6 reproduced next "
        "to the paper's numbers.",
    )
    landsat.add_argument("--quick", action="store_true", help="fewer samples and Table 6 cells (seconds)")
    landsat.add_argument("--json", action="store_true", help="print the tables as one JSON object")
    landsat.add_argument("--sets", type=_positive_int, default=400, help="random CP sets per Table 6 cell (paper: 300-500)")
    landsat.add_argument("--samples", type=_positive_int, default=500, help="Monte Carlo samples per Table 4 example")
    landsat.add_argument("--seed", type=int, default=1981, help="random control-point seed (default 1981)")
    _landsat_filter_parser(commands)
    convert = commands.add_parser(
        "convert", help="write a projector log as a JSON observation document",
        description="Write the observations of a projector log (or a JSON document, normalised) as a gtsam-mig "
        "JSON observation document, the format `locate` reads and observation_document() writes; edit it to "
        "add or drop images. Only linearized sensors have a JSON form (a .npz testbed's pushbroom models do not).",
    )
    convert.add_argument("file", type=Path, help="projector log (.txt, .txt.xz) or JSON observation document")
    convert.add_argument("output", type=Path, help="the JSON document to write")
    convert.add_argument("--evaluation", type=int, default=0, help="projector log: which pass's partials (default 0)")
    _add_match_parser(commands)
    _add_bundle_parser(commands)
    return parser


def _landsat_filter_parser(commands: argparse._SubParsersAction) -> None:
    sub = commands.add_parser(
        "landsat-filter", help="the MSS control-point filter on one scene's CP file",
        description="Levine (1981) on one scene: read a control-point CSV, choose the estimates (sec V), reject "
        "outliers by data snooping, run the global chi-square test, and report the deviations with the "
        "predicted 90% errors per pixel and at the worst pixel of the scene.",
    )
    sub.add_argument("cp_file", type=Path, help="control-point CSV (gtsam_mig.io.control_points)")
    sub.add_argument("--dem", type=Path, help="DEM GeoTIFF of ellipsoidal (WGS84) heights for the control points whose "
                     "height is empty (default: 0 m); a point off the DEM or in a hole is an error")
    sub.add_argument("--json", action="store_true", help="print one JSON object")
    sub.add_argument("--sigma", type=float, nargs=2, default=(10.0, 12.0), metavar=("S1", "S2"),
                     help="cross-/along-track sigmas (m) of points without their own (default 10 12)")
    sub.add_argument("--estimate", default="auto", help="'auto' (sec V, default) or names, e.g. P,R,Y,RAD")
    sub.add_argument("--rule", choices=("exact", "eq36"), default="exact", help="90%% rule of the selection")
    sub.add_argument("--alpha", type=float, default=0.01, help="outlier test level per point (0.01 = chi-square 9.21)")
    sub.add_argument("--scale-covariance", action="store_true", help="scale the covariance by sigma0^2")
    sub.add_argument("--body-frame", choices=("earth_fixed", "inertial"), default="earth_fixed",
                     help="attitude axes follow the Earth-fixed (default) or the inertial velocity")
    sub.add_argument("--scene", type=int, nargs=3, metavar=("LSAT", "PATH", "ROW"), help="if the file has no '# scene:' line")
    sub.add_argument("--residuals", type=Path, help="also write the per-point residual CSV")
    sub.add_argument("--out", type=Path, help="also write the JSON document to this file")
    sub.add_argument("--map", type=Path, help="also write the predicted 90%% error map (PNG, needs matplotlib)")


def run_landsat_filter(args: argparse.Namespace) -> dict:
    """The ``landsat-filter`` command: read, filter, report; returns the JSON document."""
    from gtsam_mig.io.control_points import filter_document, read_control_points, write_document, write_residuals
    from gtsam_mig.landsat.filter import ControlPointFilter
    from gtsam_mig.landsat.mss import MSSGeometry
    from gtsam_mig.landsat.report import plot_error_map, scene_report
    from gtsam_mig.landsat.som import SceneFrame

    table = read_control_points(args.cp_file)
    if args.scene:
        lsat, path, row = args.scene
    elif table.scene:
        lsat, path, row = (table.scene[k] for k in ("lsat", "path", "row"))
    else:
        raise FileFormatError("no '# scene: lsat= path= row=' line; give --scene LSAT PATH ROW", args.cp_file)
    geometry = MSSGeometry(SceneFrame(lsat, path, row), body_frame=args.body_frame)
    estimate = "auto" if args.estimate == "auto" else tuple(n.strip() for n in args.estimate.split(","))
    height_at, from_dem = None, []
    if args.dem:
        from gtsam_mig.geometry.dem import DEM

        missing = np.isnan(table.heights)
        box = table.lonlat[missing] if missing.any() else table.lonlat  # read the file even if no CP needs it
        bounds = (*box.min(axis=0), *box.max(axis=0))
        height_at = DEM.open(args.dem, sigma=1.0, bounds=bounds).valid_height_at  # sigma unused: heights taken as exact
        from_dem = [name for name, m in zip(table.ids, missing) if m]
    filt = ControlPointFilter(geometry, *args.sigma, estimate, selection_rule=args.rule, scale_covariance=args.scale_covariance,
                              height_at=height_at)
    points = table.control_points(geometry.scene)
    result = filt.fit_rejecting_outliers(points, alpha=args.alpha)
    report = scene_report(result.solution)
    document = {"file": str(args.cp_file), "scene": {"lsat": lsat, "path": path, "row": row, "body_frame": args.body_frame}}
    if args.dem:
        document["dem"] = {"path": str(args.dem), "heights_of": from_dem}
    document |= filter_document(result, report)
    if args.residuals:
        write_residuals(args.residuals, result)
    if args.out:
        write_document(args.out, document)
    if args.map:
        plot_error_map(report, args.map)
    return document


def format_landsat_filter(document: dict) -> str:
    """The text report of ``landsat-filter``."""
    sol, out, rep = document["solution"], document["outliers"], document["scene_report"]
    sc = document["scene"]
    lines = [f"Landsat-{sc['lsat']} WRS-2 {sc['path']}/{sc['row']} ({sc['body_frame']} body frame), "
             f"{len(out['inlier'])} control points from {document['file']}"]
    if "dem" in document:
        lines.append(f"heights of {len(document['dem']['heights_of'])} control points from the DEM {document['dem']['path']}")
    if sol["selection"]:
        lines += ["selection (sec V): " + ", ".join(sol["names"])] + [f"  {r}" for r in sol["selection"]["reasons"]]
    lines.append(f"outliers (alpha {out['alpha']:g}, chi-square(2) {out['threshold']:.2f}): "
                 f"{', '.join(out['rejected_ids']) or 'none'} -- {out['stopped']}")
    for name, value, sd in zip(sol["names"], sol["alpha"], sol["standard_deviations"]):
        lines.append(f"  {name:>3} = {value:10.2f} +/- {sd:8.2f}")
    if "global_test" in sol:
        g = sol["global_test"]
        lines.append(f"global test: sigma0^2 = {g['variance_factor']:.3f} (dof {sol['dof']}, p = {g['p_value']:.3f}), "
                     f"{'passed' if g['passed'] else 'REJECTED'} at {g['alpha']:g}; by chance in "
                     f"[{g['interval'][0]:.2f}, {g['interval'][1]:.2f}]"
                     + ("; covariance scaled" if sol["variance_factor_applied"] else ""))
    s, w = rep["scene"], rep["worst_pixel"]
    lines.append(f"predicted 90% errors (m), rates {'in' if rep['include_rates'] else 'out'}: "
                 f"CT/AT/DIST over 90% of pixels {s['ct']:.1f} / {s['at']:.1f} / {s['dist']:.1f}; "
                 f"worst pixel {w['ct']:.1f} / {w['at']:.1f} / {w['dist']:.1f}")
    return "\n".join(lines)


def _add_robust_arguments(locate: argparse.ArgumentParser) -> None:
    from gtsam_mig.factors.losses import DEFAULT_THRESHOLDS

    locate.add_argument("--robust", action="store_true", help="robust loss + data snooping: reject blundered images")
    locate.add_argument("--loss", choices=(*sorted(DEFAULT_THRESHOLDS), "none"), help="robust kernel (default cauchy)")
    locate.add_argument("--threshold", type=float, help="kernel threshold in sigmas (default: the kernel's own)")
    locate.add_argument("--alpha", type=float, help="per-image test level (default 0.001)")


def run_locate_robust(args: argparse.Namespace) -> None:
    """The ``locate --robust`` command."""
    robust = locate_file_robust(args.file, args.loss or "cauchy", args.threshold,
                                0.001 if args.alpha is None else args.alpha, args.evaluation, args.factor)
    print(json.dumps(robust.to_dict(), indent=2) if args.json else format_robust(robust))


def _locate_many_parser(commands: argparse._SubParsersAction) -> None:
    many = commands.add_parser(
        "locate-many", help="batch MIG of every point of a tie-point file",
        description="Geoposition every point of a tie-point CSV seen in RPC images, all points solved together "
        "(gtsam_mig.estimation.batch): one row per point with its position, covariance, CE90/LE90, reference variance, "
        "convergence and worst image by data snooping; points that cannot be solved get a status, not an abort.",
    )
    many.add_argument("tie_file", type=Path, help="tie-point CSV (point_id,image_id,col,row[,sigma_col,sigma_row])")
    many.add_argument("--images", type=Path, nargs="+", required=True,
                      help="RPC files; image id = file name without its last extension (rpc_01.xml -> rpc_01)")
    many.add_argument("--out", type=Path, required=True, help="results: .csv, .npz or .parquet")
    many.add_argument("--pixel-sigma", type=float, default=0.5, help="pixels, where the file gives none (default 0.5)")
    many.add_argument("--error-model", choices=("rpc", "matching"), default="rpc",
                      help="rpc: the files' ERR_BIAS/ERR_RAND as sensor-parameter and measurement covariance "
                           "(default); matching: only the tie points' pixel sigmas (relative accuracy)")
    many.add_argument("--assumed-bias", type=float, help="ERR_BIAS (m) to assume where a file has none")
    many.add_argument("--assumed-rand", type=float, help="ERR_RAND (m) to assume where a file has none")
    many.add_argument("--crs", help="result frame, e.g. EPSG:32631 (default EPSG:4979, the RPCs' own)")
    many.add_argument("--chunk-size", type=int, default=20_000, help="points solved together (default 20000)")
    many.add_argument("--workers", type=_positive_int, default=1,
                      help="Dask worker processes on an embedded local cluster (default 1 = no Dask: on one "
                           "machine the process alone is faster, shipping results back costs more than computing them)")
    many.add_argument("--scheduler", help="run on the Dask cluster at this address")


def run_locate_many(args: argparse.Namespace) -> None:
    """The ``locate-many`` command: tie points + RPC files -> one result row per point."""
    from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
    from gtsam_mig.io.batch_results import write_batch_results
    from gtsam_mig.io.tiepoints import read_tiepoints
    from gtsam_mig.plumbing.errors import InputError
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel
    from gtsam_mig.sensors.rpc_readers import read_rpc

    sensors, extra = {}, {}
    for path in args.images:
        image_id = path.stem
        if image_id in sensors:
            raise InputError(f"two RPC files have the image id {image_id!r} (the file name without its extension)")
        rpc = read_rpc(path).model
        if args.error_model == "rpc":
            model = BiasedRPCModel(rpc, assumed_bias_m=args.assumed_bias, assumed_rand_m=args.assumed_rand)
            extra[image_id] = model.random_covariance
            sensors[image_id] = model
        else:
            sensors[image_id] = rpc
    ties = read_tiepoints(args.tie_file)
    observations = BatchObservations.from_tiepoints(ties, sensors, args.pixel_sigma, extra)
    result = geoposition_many(observations, crs=args.crs, chunk_size=args.chunk_size, progress=ProgressBar(),
                              workers=args.workers, scheduler=args.scheduler)
    write_batch_results(args.out, result)
    summary = result.summary()
    print(f"{summary['points']} points from {summary['observations']} measurements in {len(sensors)} images: "
          + ", ".join(f"{k} {v}" for k, v in summary["status"].items())
          + f"; converged {summary['converged']}, suspect {summary['suspect']}; median CE90 "
          f"{summary['median_ce90']:.3f} m, LE90 {summary['median_le90']:.3f} m ({summary['crs']})")
    for k, message in list(result.errors.items())[:10]:
        print(f"  point {result.point_ids[k]}: {result.points['status'][k]}: {message}")
    if len(result.errors) > 10:
        print(f"  ... and {len(result.errors) - 10} more (see the message column)")
    print(f"wrote {args.out}")


def _add_match_parser(commands: argparse._SubParsersAction) -> None:
    match = commands.add_parser(
        "match", help="tie points from GeoTIFFs with RPC tags (SIFT, RPC-guided)",
        description="SIFT keypoints read tile by tile from each image, matched pairwise only near the epipolar "
        "curve the RPCs predict over the height range, chained into multi-view tracks whose rays must meet "
        "within the threshold; written as a gtsam-mig tie-point CSV (needs the 'match' extra).",
    )
    match.add_argument("images", nargs="+", type=Path, help="GeoTIFFs (or GDAL rasters) with RPCs")
    match.add_argument("--out", type=Path, required=True, help="tie-point CSV to write")
    match.add_argument("--dem", type=Path, help="DEM/DSM GeoTIFF: its height range bounds the search")
    match.add_argument("--height-range", type=float, nargs=2, metavar=("LOW", "HIGH"), help="ellipsoidal heights (m) to search")
    match.add_argument("--threshold", type=float, default=3.0, help="epipolar / reprojection threshold, px (default 3)")
    match.add_argument("--ratio", type=float, default=0.8, help="Lowe's ratio (default 0.8)")
    match.add_argument("--max-features", type=int, default=5000, help="keypoints per image (default 5000)")
    match.add_argument("--json", action="store_true", help="print the match report as JSON")


def _add_bundle_parser(commands: argparse._SubParsersAction) -> None:
    bundle = commands.add_parser(
        "bundle", help="robust bundle adjustment of RPC images -> adjusted RPCs and reports",
        description="Images with RPCs + tie points (+ ASP GCP files, + a DEM) -> robust bundle adjustment of "
        "image-space biases with data snooping -> adjusted RPC files (GDAL _rpc.txt and VRT) and reports: "
        "images.csv, points.csv, points.geojson with 90% ellipses, gcp_report.csv, summary.json.",
    )
    bundle.add_argument("images", nargs="+", type=Path, help="GeoTIFFs with RPC tags, or RPC/ISD/DIMAP files")
    bundle.add_argument("--ties", type=Path, required=True, help="tie-point CSV (gtsam-mig format)")
    bundle.add_argument("--gcp", type=Path, action="append", default=[], help="ASP .gcp file (repeatable)")
    bundle.add_argument("--gcp-sigmas", choices=("ecef", "lat_lon_height"), default="ecef",
                        help="frame of the GCP sigmas (ASP default ecef; lat_lon_height as --use-lon-lat-height-gcp-error)")
    bundle.add_argument("--dem", type=Path, help="DEM/DSM GeoTIFF (ellipsoidal heights) measuring the tie points' heights")
    bundle.add_argument("--dem-sigma", type=float, default=None, help="the DEM's random vertical sigma, m (required with --dem)")
    bundle.add_argument("--dem-horizontal-sigma", type=float, default=0.0,
                        help="the DEM's horizontal registration sigma, m per axis (adjusted as a shift; default 0: exact)")
    bundle.add_argument("--dem-offset-sigma", type=float, default=0.0,
                        help="sigma of a vertical offset common to the DEM, m (adjusted; default 0: none)")
    bundle.add_argument("--compare-dem", type=Path, help="DEM/DSM to compare the adjusted heights with (not a prior)")
    bundle.add_argument("--pixel-sigma", type=float, default=0.3, help="matching sigma, px, where the file gives none")
    bundle.add_argument("--assumed-bias-m", type=float, help="ERR_BIAS (m) for RPCs that do not state it")
    bundle.add_argument("--assumed-rand-m", type=float, help="ERR_RAND (m) for RPCs that do not state it")
    bundle.add_argument("--affine", action="store_true", help="adjust an affine term too (not exact in RPC00B)")
    bundle.add_argument("--loss", default="cauchy", help="robust loss (huber, cauchy, tukey, ...; 'none' for least squares)")
    bundle.add_argument("--out", type=Path, default=Path("output/bundle"), help="output folder")
    bundle.add_argument("--json", action="store_true", help="print the summary as JSON")


def run_match(args: argparse.Namespace) -> dict:
    """The ``match`` command: tie points written to ``--out``; returns the report."""
    from gtsam_mig.imagery.matching import match_images
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.tiepoints import write_tiepoints

    images = [open_geotiff(p) for p in args.images]
    height_range = tuple(args.height_range) if args.height_range else None
    if args.dem and height_range is None:
        from gtsam_mig.geometry.dem import DEM
        from gtsam_mig.imagery.stack import footprint

        low, high = DEM.open(args.dem, sigma=1.0, bounds=footprint(images)).height_range()
        height_range = (low - 10.0, high + 10.0)
    ties, report = match_images(images, height_range, args.threshold, args.ratio, args.max_features, progress=ProgressBar())
    comment = (f"gtsam-mig match: {' '.join(str(p) for p in args.images)}; heights {report.height_range[0]:.1f}.."
               f"{report.height_range[1]:.1f} m, threshold {args.threshold} px, ratio {args.ratio}")
    write_tiepoints(args.out, ties, comment)
    summary = report.to_dict() | {"file": str(args.out), "tie_points": len(ties.point_ids), "measurements": ties.n_measurements}
    print(json.dumps(summary, indent=2) if args.json else report.summary() + f"\nwrote {len(ties.point_ids)} tie points to {args.out}")
    return summary


def run_bundle(args: argparse.Namespace) -> dict:
    """The ``bundle`` command: adjusted RPCs and reports in ``--out``; returns the summary."""
    from gtsam_mig.geometry.dem import DEM
    from gtsam_mig.imagery.rpc_bundle import adjust, build_problem
    from gtsam_mig.imagery.stack import footprint
    from gtsam_mig.io.bundle_outputs import write_outputs
    from gtsam_mig.io.gcp import read_gcp_file
    from gtsam_mig.io.images import load_images
    from gtsam_mig.io.tiepoints import read_tiepoints
    from gtsam_mig.plumbing.errors import InputError
    from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning

    bar = ProgressBar()
    images = load_images(args.images)
    ties = read_tiepoints(args.ties)
    gcps = [g for path in args.gcp for g in read_gcp_file(path)]
    dem = None
    if args.dem:
        if args.dem_sigma is None:
            raise InputError("--dem needs --dem-sigma: the DEM's vertical standard deviation in metres")
        dem = DEM.open(args.dem, sigma=args.dem_sigma, bounds=footprint(images),  # only the window under the images
                       horizontal_sigma=args.dem_horizontal_sigma, offset_sigma=args.dem_offset_sigma)
    compare = DEM.open(args.compare_dem, sigma=1.0, bounds=footprint(images)) if args.compare_dem else None
    bar(1, 4, "inputs read")
    with warnings.catch_warnings(record=True) as assumed:
        warnings.simplefilter("always", AssumedAccuracyWarning)
        setup = build_problem(images, ties, gcps, dem, pixel_sigma=args.pixel_sigma, assumed_bias_m=args.assumed_bias_m,
                              assumed_rand_m=args.assumed_rand_m, affine=args.affine, gcp_sigma_frame=args.gcp_sigmas)
    if assumed:
        print(f"gtsam-mig: {len(assumed)} accuracy assumption(s): {setup.models[0].error_source}", file=sys.stderr)
    bar(2, 4, "problem built")
    result = adjust(setup, loss=None if args.loss.lower() == "none" else args.loss, compare_dem=compare, progress=ProgressBar())
    bar(3, 4, "adjusted")
    summary = write_outputs(result, args.out)
    bar(4, 4, "written")
    print(json.dumps(summary, indent=2, default=float) if args.json else format_bundle(summary))
    return summary


def format_bundle(summary: dict) -> str:
    """A readable report of a ``bundle`` summary."""
    dem = (f"; DEM heights {summary['dem_measurements']}, rejected {summary['rejected_dem_measurements']}"
           if summary["dem_measurements"] else "")
    lines = [f"estimator: {summary['estimator']}; image observations {summary['observations']}, rejected "
             f"{summary['rejected_observations']}{dem}; reference variance {summary['reference_variance']:.3f} (dof {summary['dof']})",
             f"{'image':<12} {'n':>6} {'mean before (px)':>18} {'rms before':>14} {'mean after':>16} {'rms after':>14} "
             f"{'bias (px)':>16} {'sigma':>12}"]
    for s in summary["images"]:
        mb, rb, ma, ra = (s[k] for k in ("mean_residual_before_px", "rms_residual_before_px", "mean_residual_after_px", "rms_residual_after_px"))
        lines.append(f"{s['image']:<12} {s['inliers']:>6} {mb[0]:+8.3f} {mb[1]:+8.3f} {rb[0]:6.3f} {rb[1]:6.3f} "
                     f"{ma[0]:+7.3f} {ma[1]:+7.3f} {ra[0]:6.3f} {ra[1]:6.3f} {s['bias_px'][0]:+7.3f} {s['bias_px'][1]:+7.3f} "
                     f"{s['bias_sigma_px'][0]:5.2f} {s['bias_sigma_px'][1]:5.2f}")
    lines.append(f"tie points {summary['inlier_tie_points']} of {summary['tie_points']} inliers; median CE90 "
                 f"{summary['median_ce90_m']:.2f} m, LE90 {summary['median_le90_m']:.2f} m ({summary['accuracy'][0]})")
    if "dem_shift_enu_m" in summary:
        shift, sd = summary["dem_shift_enu_m"], summary["dem_shift_sigma_m"]
        lines.append("DEM shift E N U " + " ".join(f"{v:+.3f}" for v in shift) + " m (sigma " + " ".join(f"{v:.3f}" for v in sd) + ")")
    if "dem_height_difference" in summary:
        d = summary["dem_height_difference"]
        lines.append(f"height - DEM: median {d['median_m']:+.3f} m, NMAD {d['nmad_m']:.3f} m over {d['n']} points")
    for g in summary["gcp_report"]:
        lines.append(f"GCP {g['gcp']}: offset E N U {g['offset_enu_m'][0]:+.3f} {g['offset_enu_m'][1]:+.3f} "
                     f"{g['offset_enu_m'][2]:+.3f} m")
    lines += [f"note: {n}" for n in summary["notes"]]
    lines.append("RPCs re-read, max difference (px): " + ", ".join(f"{k} {v:.1e}" for k, v in summary["rpc_check_max_px"].items()))
    lines.append("wrote " + ", ".join(summary["files"]))
    return "\n".join(lines)


def run_experiment(args: argparse.Namespace) -> None:
    """The ``experiment`` command."""
    from dataclasses import replace

    from gtsam_mig.experiments import settergren2017 as paper

    config = paper.ExperimentConfig.quick() if args.quick else paper.ExperimentConfig()
    config = replace(config, seed=args.seed, rotate=args.rotate, workers=args.workers or config.workers)
    results = paper.run(config, ProgressBar(), scheduler=args.scheduler)
    print(paper.summary_markdown(results))
    written = paper.write_outputs(results, args.out, with_figures=not args.no_figures)
    print("wrote " + ", ".join(str(p) for p in written))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gtsam-mig`` console script."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "testbed":
            results, table = testbed_table()
            if args.json:
                print(json.dumps([r.to_dict() for r in results], indent=2))
            else:
                print(table)
        elif args.command == "locate" and args.robust:
            run_locate_robust(args)
        elif args.command == "locate":
            if (args.loss, args.threshold, args.alpha) != (None, None, None):
                raise InputError("--loss, --threshold and --alpha need --robust")
            result = locate_file(args.file, args.evaluation, args.factor, ProgressBar(delay=2.0))
            print(json.dumps(result.to_dict(), indent=2) if args.json else format_result(result))
        elif args.command == "experiment":
            run_experiment(args)
        elif args.command == "locate-many":
            run_locate_many(args)
        elif args.command == "synthetic":
            if args.save:
                from gtsam_mig.experiments.synthetic import SyntheticTestbed

                _output_file(args.save, "--save")
                SyntheticTestbed.generate(args.seed).save(args.save)
                print(f"wrote the synthetic testbed (seed {args.seed}) to {args.save}; `gtsam-mig locate {args.save}` "
                      "runs MIG on it", file=sys.stderr)
            results, table = synthetic_table(args.seed, progress=ProgressBar())
            print(json.dumps([r.to_dict() for r in results], indent=2) if args.json else table)
        elif args.command == "landsat":
            from gtsam_mig.experiments.levine1981 import format_report, reproduce

            report = reproduce(args.sets, args.samples, args.quick, args.seed, progress=ProgressBar(delay=2.0))
            print(json.dumps(report, indent=2, default=float) if args.json else format_report(report))
        elif args.command == "landsat-filter":
            document = run_landsat_filter(args)
            print(json.dumps(document, indent=2, default=float) if args.json else format_landsat_filter(document))
        elif args.command == "convert":
            convert_file(args.file, _output_file(args.output, "output"), args.evaluation)
            print(f"wrote {args.output}", file=sys.stderr)
        elif args.command == "match":
            run_match(args)
        elif args.command == "bundle":
            run_bundle(args)
    except MigError as exc:
        print(f"gtsam-mig: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"gtsam-mig: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
