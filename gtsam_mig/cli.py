"""The ``gtsam-mig`` command line.

``gtsam-mig testbed``
    MIG on the shipped 1000-image WorldView-1 testbed for n = 10, 100, 1000 (the README's main
    command): point, error vs truth, CE90/LE90, reference variance.
``gtsam-mig locate FILE [--json]``
    MIG of one ground point from a projector log (``HOURMIG`` lines, ``.txt`` or ``.txt.xz``) or
    a gtsam-mig JSON observation document (:mod:`gtsam_mig.observation_file`).
``gtsam-mig experiment [--quick] [--out DIR] [--workers N]``
    The paper's subset and self-projected covariance experiments (Figures 1-6) with CSVs and a
    markdown summary (:mod:`gtsam_mig.experiments.settergren2017`).
``gtsam-mig synthetic [--seed N] [--save FILE] [--json]``
    The synthetic 1000-image testbed on physical pushbroom models (:mod:`gtsam_mig.synthetic`):
    the same table as ``testbed``; ``locate FILE.npz`` runs MIG on a saved one.
``gtsam-mig landsat [--quick] [--json] [--sets N]``
    Levine (1981), Tables 1 and 3-6, next to the paper's numbers (:mod:`gtsam_mig.landsat.tables`).
``gtsam-mig match IMAGE... --out TIES.csv [--dem DEM] [--height-range LOW HIGH]``
    Tie points from GeoTIFFs with RPC tags (:mod:`gtsam_mig.matching`).
``gtsam-mig bundle IMAGE... --ties TIES.csv [--gcp FILE.gcp] [--dem DEM] --out DIR``
    Robust bundle adjustment of RPC images into adjusted RPC files and reports
    (:mod:`gtsam_mig.rpc_bundle`).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gtsam_mig import datasets
from gtsam_mig.errors import FileFormatError, MigError
from gtsam_mig.mig import GeopositionResult, geoposition
from gtsam_mig.observation_file import read_observation_file
from gtsam_mig.progress import ProgressBar
from gtsam_mig.sensors.projector_log import read_projector_log


def _is_json(path: Path) -> bool:
    if path.suffix.lower() == ".json":
        return True
    try:
        with path.open("rb") as handle:
            return handle.read(64).lstrip().startswith(b"{")
    except OSError as exc:
        raise FileFormatError(f"cannot read the file: {exc}", path) from exc


def locate_file(path: str | Path, evaluation: int = 0, factor: str = "batched") -> GeopositionResult:
    """MIG from a projector log or a JSON observation document."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError("no such file", path)
    if path.suffix == ".npz":
        from gtsam_mig.synthetic import SyntheticTestbed

        return geoposition(SyntheticTestbed.load(path).observations(), factor=factor)  # type: ignore[arg-type]
    if _is_json(path):
        document = read_observation_file(path)
        return geoposition(document.observations, document.initial_point, crs=document.crs, factor=factor)  # type: ignore[arg-type]
    log = read_projector_log(path)
    return geoposition(log.observations(evaluation=evaluation), log.start_point, crs=log.crs, factor=factor)  # type: ignore[arg-type]


def format_result(result: GeopositionResult, truth: np.ndarray | None = None) -> str:
    """A readable report of one MIG result."""
    e, n, u = result.sigmas_enu
    lat, lon, h = result.point_geodetic
    lines = [
        f"images                  {result.n_images}",
        f"point ({result.crs.name})  " + "  ".join(f"{v:.4f}" for v in result.point),
        f"geodetic                {lat:.9f} N  {lon:.9f} E  {h:.4f} m",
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


def synthetic_table(seed: int = 2017, sizes: Sequence[int] = (10, 100, 1000)) -> tuple[list[GeopositionResult], str]:
    """MIG on balanced subsets of the synthetic testbed, and the table printed by ``synthetic``."""
    from gtsam_mig.frames import LocalFrame
    from gtsam_mig.synthetic import SyntheticTestbed, balanced_indices

    testbed = SyntheticTestbed.generate(seed)
    bundle = testbed.observation_set()
    truth = LocalFrame(testbed.truth_ecef)
    results = [geoposition(bundle.subset(balanced_indices(n))) for n in sizes]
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


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gtsam-mig", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    testbed = commands.add_parser("testbed", help="MIG on the shipped 1000-image testbed, n = 10, 100, 1000")
    testbed.add_argument("--json", action="store_true", help="print JSON instead of the table")
    locate = commands.add_parser("locate", help="MIG of one ground point from an observation file")
    locate.add_argument("file", type=Path, help="projector log (.txt, .txt.xz) or JSON observation document")
    locate.add_argument("--json", action="store_true", help="print one JSON object")
    locate.add_argument("--evaluation", type=int, default=0, help="projector log: which pass's partials (default 0)")
    locate.add_argument(
        "--factor", choices=("batched", "per_image", "explicit"), default="batched", help="graph form (default batched)"
    )
    experiment = commands.add_parser("experiment", help="the paper's experiments: Figures 1-6, CSV, summary")
    experiment.add_argument("--quick", action="store_true", help="a small run (seconds) instead of the paper's")
    experiment.add_argument("--out", type=Path, default=Path("output/experiment"), help="output folder")
    experiment.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    experiment.add_argument("--seed", type=int, default=2017)
    experiment.add_argument("--no-figures", action="store_true", help="skip the PNG figures (no matplotlib needed)")
    synthetic = commands.add_parser("synthetic", help="MIG on the synthetic 1000-image pushbroom testbed")
    synthetic.add_argument("--seed", type=int, default=2017)
    synthetic.add_argument("--save", type=Path, help="also write the testbed (.npz) for `locate`")
    synthetic.add_argument("--json", action="store_true")
    landsat = commands.add_parser("landsat", help="Levine (1981): Tables 1, 3-6 of the MSS control-point filter")
    landsat.add_argument("--quick", action="store_true", help="fewer samples and Table 6 cells (seconds)")
    landsat.add_argument("--json", action="store_true", help="print the tables as one JSON object")
    landsat.add_argument("--sets", type=int, default=400, help="random CP sets per Table 6 cell (paper: 300-500)")
    landsat.add_argument("--samples", type=int, default=500, help="Monte Carlo samples per Table 4 example")
    landsat.add_argument("--seed", type=int, default=1981)
    _add_match_parser(commands)
    _add_bundle_parser(commands)
    return parser


def _add_match_parser(commands) -> None:
    match = commands.add_parser("match", help="tie points from GeoTIFFs with RPC tags (SIFT, RPC-guided)")
    match.add_argument("images", nargs="+", type=Path, help="GeoTIFFs (or GDAL rasters) with RPCs")
    match.add_argument("--out", type=Path, required=True, help="tie-point CSV to write")
    match.add_argument("--dem", type=Path, help="DEM/DSM GeoTIFF: its height range bounds the search")
    match.add_argument("--height-range", type=float, nargs=2, metavar=("LOW", "HIGH"), help="ellipsoidal heights (m) to search")
    match.add_argument("--threshold", type=float, default=3.0, help="epipolar / reprojection threshold, px (default 3)")
    match.add_argument("--ratio", type=float, default=0.8, help="Lowe's ratio (default 0.8)")
    match.add_argument("--max-features", type=int, default=5000, help="keypoints per image (default 5000)")
    match.add_argument("--json", action="store_true", help="print the match report as JSON")


def _add_bundle_parser(commands) -> None:
    bundle = commands.add_parser("bundle", help="robust bundle adjustment of RPC images -> adjusted RPCs and reports")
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
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.tiepoints import write_tiepoints
    from gtsam_mig.matching import match_images

    images = [open_geotiff(p) for p in args.images]
    height_range = tuple(args.height_range) if args.height_range else None
    if args.dem and height_range is None:
        from gtsam_mig.dem import DEM

        from gtsam_mig.rpc_bundle import StackImage, footprint

        stack = [StackImage(im.image_id, str(im.path), im.rpc, im.size, True) for im in images]
        low, high = DEM.open(args.dem, sigma=1.0, bounds=footprint(stack)).height_range()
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
    from gtsam_mig.dem import DEM
    from gtsam_mig.errors import InputError
    from gtsam_mig.io.gcp import read_gcp_file
    from gtsam_mig.io.tiepoints import read_tiepoints
    from gtsam_mig.rpc_bundle import adjust, build_problem, footprint, load_images, write_outputs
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

    config = paper.ExperimentConfig.quick(args.workers) if args.quick else paper.ExperimentConfig(workers=args.workers)
    config = replace(config, seed=args.seed)
    results = paper.run(config, ProgressBar())
    written = paper.write_outputs(results, args.out, with_figures=not args.no_figures)
    print(paper.summary_markdown(results))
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
        elif args.command == "locate":
            result = locate_file(args.file, args.evaluation, args.factor)
            print(json.dumps(result.to_dict(), indent=2) if args.json else format_result(result))
        elif args.command == "experiment":
            run_experiment(args)
        elif args.command == "synthetic":
            if args.save:
                from gtsam_mig.synthetic import SyntheticTestbed

                SyntheticTestbed.generate(args.seed).save(args.save)
            results, table = synthetic_table(args.seed)
            print(json.dumps([r.to_dict() for r in results], indent=2) if args.json else table)
        elif args.command == "landsat":
            from gtsam_mig.landsat.tables import format_report, reproduce

            report = reproduce(args.sets, args.samples, args.quick, args.seed)
            print(json.dumps(report, indent=2, default=float) if args.json else format_report(report))
        elif args.command == "match":
            run_match(args)
        elif args.command == "bundle":
            run_bundle(args)
    except MigError as exc:
        print(f"gtsam-mig: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
