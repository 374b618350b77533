"""``gtsam-mig match`` and ``gtsam-mig bundle``: tie points from GeoTIFFs with RPCs, and their
robust bundle adjustment into adjusted RPCs and reports (:mod:`gtsam_mig.imagery`)."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from gtsam_mig.cli.common import (
    LOSS_NAMES,
    add_force_argument,
    command,
    height_range,
    nonnegative_float,
    output_file,
    output_folder,
    positive_float,
    positive_int,
    probability,
    unit_interval,
)
from gtsam_mig.plumbing.progress import ProgressBar, end_line


def add_match_parser(commands: argparse._SubParsersAction) -> None:
    match = commands.add_parser(
        "match", help="tie points from GeoTIFFs with RPC tags (SIFT, RPC-guided)",
        description="SIFT keypoints read tile by tile from each image, matched pairwise only near the epipolar "
        "curve the RPCs predict over the height range, chained into multi-view tracks whose rays must meet "
        "within the threshold; written as a gtsam-mig tie-point CSV (needs the 'match' extra).",
    )
    match.add_argument("images", nargs="+", type=Path, help="GeoTIFFs (or GDAL rasters) with RPCs")
    match.add_argument("--out", type=Path, required=True, help="tie-point CSV to write")
    add_force_argument(match)
    match.add_argument("--dem", type=Path, help="DEM/DSM GeoTIFF or SRTM .hgt(.zip): its height range bounds the search")
    match.add_argument("--geoid", type=Path, metavar="GRID",
                       help="undulation grid (GTX/GeoTIFF) for a DEM whose heights are above a geoid "
                       "(SRTM: EGM96; default: PROJ's data directory)")
    match.add_argument("--height-range", type=float, nargs=2, metavar=("LOW", "HIGH"), help="ellipsoidal heights (m) to search")
    match.add_argument("--dem-sigma", type=positive_float,
                       help="with --dem: each keypoint searches only the DEM height +- k sigma (a coarse DEM such as SRTM)")
    match.add_argument("--dem-k", type=positive_float, default=3.0, help="k of --dem-sigma (default 3)")
    match.add_argument("--threshold", type=positive_float, default=3.0, help="epipolar / reprojection threshold, px (default 3)")
    match.add_argument("--ratio", type=unit_interval, default=0.8, help="Lowe's ratio (default 0.8)")
    match.add_argument("--max-features", type=positive_int, default=5000, help="keypoints per image (default 5000)")
    match.add_argument("--json", action="store_true", help="print the match report as JSON")
    match.set_defaults(run=run_match)


def add_bundle_parser(commands: argparse._SubParsersAction) -> None:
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
    bundle.add_argument("--dem", type=Path, help="DEM/DSM GeoTIFF or SRTM .hgt(.zip) measuring the tie points' heights "
                        "(heights above a geoid are made ellipsoidal)")
    bundle.add_argument("--geoid", type=Path, metavar="GRID",
                        help="undulation grid (GTX/GeoTIFF) for --dem, --compare-dem and --coarse-dem files whose heights "
                        "are above a geoid (SRTM: EGM96; default: PROJ's data directory)")
    bundle.add_argument("--dem-sigma", type=positive_float, default=None,
                        help="the DEM's random vertical sigma, m (required with --dem)")
    bundle.add_argument("--dem-horizontal-sigma", type=nonnegative_float, default=0.0,
                        help="the DEM's horizontal registration sigma, m per axis (adjusted as a shift; default 0: exact)")
    bundle.add_argument("--dem-offset-sigma", type=nonnegative_float, default=0.0,
                        help="sigma of a vertical offset common to the DEM, m (adjusted; default 0: none)")
    bundle.add_argument("--compare-dem", type=Path, help="DEM/DSM to compare the adjusted heights with (not a prior)")
    bundle.add_argument("--coarse-dem", type=Path,
                        help="an independent DEM (SRTM, GLO-30) to test every tie point's height against; points that fail are outliers")
    bundle.add_argument("--coarse-dem-sigma", type=positive_float,
                        help="the coarse DEM's vertical sigma for this terrain, m (required with --coarse-dem)")
    bundle.add_argument("--coarse-dem-horizontal-sigma", type=nonnegative_float, default=0.0,
                        help="its horizontal registration sigma, m (default 0)")
    bundle.add_argument("--coarse-alpha", type=probability, default=0.001, help="level of the coarse-DEM test (default 0.001)")
    bundle.add_argument("--coarse-dem-offset", choices=("estimate", "none"), default="estimate",
                        help="the coarse DEM's common vertical offset: estimated from the points (default) or taken as 0")
    bundle.add_argument("--pixel-sigma", type=positive_float, default=0.3, help="matching sigma, px, where the file gives none")
    bundle.add_argument("--assumed-bias-m", type=nonnegative_float, help="ERR_BIAS (m) for RPCs that do not state it")
    bundle.add_argument("--assumed-rand-m", type=nonnegative_float, help="ERR_RAND (m) for RPCs that do not state it")
    bundle.add_argument("--affine", action="store_true", help="adjust an affine term too (not exact in RPC00B)")
    bundle.add_argument("--adjust", metavar="GROUPS",
                        help="DigitalGlobe ISD images: adjust their physical pushbroom model's parameter groups, joined by + "
                        "(position, attitude, position+attitude), priors from the ISD's EPH/ATT covariances; "
                        "RPC images keep their image-space bias (default: every image as an RPC)")
    bundle.add_argument("--fixed-image", metavar="NAME", action="append", default=[],
                        help="hold this image's parameters as given (repeatable; RPC and ISD images alike)")
    bundle.add_argument("--loss", type=str.lower, choices=(*LOSS_NAMES, "none"), default="cauchy",
                        help="robust loss (default cauchy; 'none' for least squares)")
    bundle.add_argument("--global-alpha", type=probability, default=0.05,
                        help="level of the global (chi-square) test of the adjustment (default 0.05)")
    bundle.add_argument("--correlation", type=Path, metavar="SPEC.json",
                        help="a gtsam-mig-correlation document over the images (same pass, CSM temporal or explicit "
                        "cross blocks): one joint prior over each correlated group instead of independent image priors")
    bundle.add_argument("--pairs", type=Path, metavar="PAIRS.csv",
                        help="CSV of point-id pairs: writes pairs.csv with each pair's distance and height difference, "
                        "their sigmas and 90%% intervals from the points' joint covariance")
    bundle.add_argument("--out", type=Path, default=Path("output/bundle"), help="output folder")
    add_force_argument(bundle)
    bundle.add_argument("--json", action="store_true", help="print the summary as JSON")
    bundle.add_argument("--report", action="store_true",
                        help="also write report.html in --out: one self-contained page of figures and tests (no extra needed)")
    bundle.set_defaults(run=run_bundle)


@command
def run_match(args: argparse.Namespace) -> dict:
    """The ``match`` command: tie points written to ``--out``; returns the report."""
    from gtsam_mig.imagery.matching import match_images
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.tiepoints import write_tiepoints

    heights = height_range(args.height_range)
    if args.dem_sigma is not None and not args.dem:
        from gtsam_mig.plumbing.errors import InputError

        raise InputError("--dem-sigma needs --dem")
    output_file(args.out, "--out", args.force, kind="text")
    images = [open_geotiff(p) for p in args.images]
    if args.dem and heights is None:
        from gtsam_mig.geometry.dem import DEM
        from gtsam_mig.imagery.stack import footprint

        low, high = DEM.open(args.dem, sigma=1.0, bounds=footprint(images), geoid=args.geoid).height_range()
        heights = (low - 10.0, high + 10.0)
    search = None
    if args.dem_sigma is not None:
        from gtsam_mig.geometry.dem import DEM
        from gtsam_mig.imagery.stack import footprint

        search = DEM.open(args.dem, sigma=args.dem_sigma, bounds=footprint(images), geoid=args.geoid)
    bar = ProgressBar(eta=False)  # keypoints of an image and matches of a pair: steps of unlike cost, no eta
    ties, report = match_images(images, heights, args.threshold, args.ratio, args.max_features, progress=bar,
                                search_dem=search, search_k=args.dem_k)
    comment = (f"gtsam-mig match: {' '.join(str(p) for p in args.images)}; heights {report.height_range[0]:.1f}.."
               f"{report.height_range[1]:.1f} m, threshold {args.threshold} px, ratio {args.ratio}")
    write_tiepoints(args.out, ties, comment)
    summary = report.to_dict() | {"file": str(args.out), "tie_points": len(ties.point_ids), "measurements": ties.n_measurements}
    print(json.dumps(summary, indent=2) if args.json else report.summary() + f"\nwrote {len(ties.point_ids)} tie points to {args.out}")
    return summary


@command
def run_bundle(args: argparse.Namespace) -> dict:
    """The ``bundle`` command: adjusted RPCs and reports in ``--out``; returns the summary."""
    from gtsam_mig.geometry.dem import DEM
    from gtsam_mig.imagery.rpc_bundle import adjust, build_problem, with_parameter_correlation
    from gtsam_mig.imagery.stack import footprint
    from gtsam_mig.io.bundle_outputs import check_point_pairs, output_names, read_point_pairs, write_outputs
    from gtsam_mig.io.correlation_spec import image_acquisition, read_image_correlation_spec
    from gtsam_mig.io.gcp import read_gcp_files
    from gtsam_mig.io.images import load_images
    from gtsam_mig.io.tiepoints import read_tiepoints
    from gtsam_mig.plumbing.errors import InputError
    from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning

    if args.dem and args.dem_sigma is None:
        raise InputError("--dem needs --dem-sigma: the DEM's vertical standard deviation in metres")
    if args.coarse_dem and args.coarse_dem_sigma is None:
        raise InputError("--coarse-dem needs --coarse-dem-sigma: its vertical standard deviation in metres for this terrain")
    if args.report and (args.out / "report.html").is_dir():
        raise InputError(f"--report: {args.out / 'report.html'} is a folder")
    if args.correlation is not None and not args.correlation.is_file():
        raise InputError(f"--correlation {args.correlation}: no such file")
    pairs = read_point_pairs(args.pairs) if args.pairs is not None else None  # before any work
    bar = ProgressBar(eta=False)
    images = load_images(args.images, physical=args.adjust is not None)
    output_folder(args.out, "--out", args.force, output_names([im.image_id for im in images]))
    ties = read_tiepoints(args.ties)
    gcps = read_gcp_files(args.gcp)
    dem = None
    if args.dem:
        dem = DEM.open(args.dem, sigma=args.dem_sigma, bounds=footprint(images),  # only the window under the images
                       horizontal_sigma=args.dem_horizontal_sigma, offset_sigma=args.dem_offset_sigma, geoid=args.geoid)
    compare = DEM.open(args.compare_dem, sigma=1.0, bounds=footprint(images), geoid=args.geoid) if args.compare_dem else None
    coarse = None
    if args.coarse_dem:
        coarse = DEM.open(args.coarse_dem, sigma=args.coarse_dem_sigma, bounds=footprint(images),
                          horizontal_sigma=args.coarse_dem_horizontal_sigma, geoid=args.geoid)
    bar(1, 4, "inputs read")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AssumedAccuracyWarning)
        setup = build_problem(images, ties, gcps, dem, pixel_sigma=args.pixel_sigma, assumed_bias_m=args.assumed_bias_m,
                              assumed_rand_m=args.assumed_rand_m, affine=args.affine, gcp_sigma_frame=args.gcp_sigmas,
                              physical=args.adjust, fixed=args.fixed_image)
    assumed = [w for w in caught if issubclass(w.category, AssumedAccuracyWarning)]
    for other in caught:  # anything else goes on to the command's worded warnings
        if other not in assumed:
            warnings.warn_explicit(other.message, other.category, other.filename, other.lineno)
    if assumed:
        end_line()
        print(f"gtsam-mig: {len(assumed)} accuracy assumption(s): {setup.models[0].error_source}", file=sys.stderr)
    if pairs is not None:
        check_point_pairs(pairs, setup.point_ids, args.pairs)
    if args.correlation is not None:
        joint = read_image_correlation_spec(args.correlation, [im.image_id for im in images],
                                            [m.parameter_covariance for m in setup.models],
                                            [image_acquisition(im) for im in images])
        setup = with_parameter_correlation(setup, joint)
    bar(2, 4, "problem built")
    solving = ProgressBar(eta=False)  # robust passes differ in cost: the first is the longest
    solving(0, 1, "first robust pass" if args.loss != "none" else "least squares")
    result = adjust(setup, loss=None if args.loss == "none" else args.loss, compare_dem=compare, progress=solving,
                    coarse_dem=coarse, coarse_alpha=args.coarse_alpha, coarse_offset=args.coarse_dem_offset == "estimate")
    bar(3, 4, "adjusted")
    summary = write_outputs(result, args.out, args.global_alpha, pairs)
    if args.report:
        from gtsam_mig.io.report_html import bundle_report, write_report

        report = write_report(args.out / "report.html", bundle_report(result, summary))  # summary.json is as written
    bar(4, 4, "written")
    print(json.dumps(summary, indent=2, default=float) if args.json else format_bundle(summary))
    warning = global_test_warning(summary["global_test"])
    if warning:
        print(warning, file=sys.stderr)
    if args.report:
        print(f"wrote {report}", file=sys.stderr)
    return summary


def format_global_test(test: dict) -> str:
    """The global test line of the ``bundle`` report."""
    if test["p_value"] is None:
        return f"global test: no redundancy (dof {test['dof']}), nothing to test"
    verdict = "passed" if test["passed"] else "FAILED"
    return (f"global test: chi-square {test['statistic']:.1f} on {test['dof']} dof (reference variance "
            f"{test['reference_variance']:.3f}), p = {test['p_value']:.3g}: {verdict} at {test['alpha']:g}")


def format_gcp(g: dict) -> str:
    """One GCP's outcome: used with its ground offset, or rejected with each image's statistic and residual."""
    images = "; ".join(f"{k} {v['residual_px'][0]:+.2f} {v['residual_px'][1]:+.2f} px, statistic {v['statistic']:.4g}"
                       + ("" if v["used"] else " (rejected)") for k, v in g["images"].items())
    if g["status"] == "used":
        e, n, u = g["offset_enu_m"]
        return f"GCP {g['gcp']}: used, offset E N U {e:+.3f} {n:+.3f} {u:+.3f} m (adjusted - surveyed); {images}"
    return f"GCP {g['gcp']}: REJECTED, every observation of it failed its test (no offset estimated); {images}"


def global_test_warning(test: dict) -> str | None:
    """The warning a failed global test prints on stderr, or None."""
    if test["passed"] is not False:
        return None
    return (f"gtsam-mig: warning: the global test fails at {test['alpha']:g}: reference variance "
            f"{test['reference_variance']:.3g} on {test['dof']} dof, p = {test['p_value']:.3g}; the residuals are larger "
            "than the stated sigmas allow (tie points from other images? --pixel-sigma, ERR_RAND or the GCP sigmas too "
            "small?): the covariances written are too optimistic")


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
    lines.append(format_global_test(summary["global_test"]))
    lines += [format_gcp(g) for g in summary["gcp_report"]]
    for s in summary["images"]:
        if s.get("parameters"):
            lines.append(f"{s['image']} ({s['model']}): " + ", ".join(f"{p['name']} {p['value']:+.4g} +- {p['sigma']:.2g}" for p in s["parameters"]))
    if summary.get("convergence"):
        pairs = summary["convergence"]["pairs"]
        lines.append("convergence (median deg): " + ", ".join(f"{a}/{b} {p['median_deg']:.1f}" for p in pairs for a, b in [p["images"]]))
    lines += [f"note: {n}" for n in summary["notes"]]
    lines.append("RPCs re-read, max difference (px): " + ", ".join(f"{k} {v:.1e}" for k, v in summary["rpc_check_max_px"].items()))
    lines.append("wrote " + ", ".join(summary["files"]))
    return "\n".join(lines)
