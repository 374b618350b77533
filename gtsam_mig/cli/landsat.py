"""``gtsam-mig landsat`` and ``gtsam-mig landsat-filter``: Levine (1981)'s tables, and the filter on one scene."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gtsam_mig.cli.common import add_force_argument, command, output_file, positive_float, positive_int, probability
from gtsam_mig.plumbing.errors import FileFormatError
from gtsam_mig.plumbing.progress import ProgressBar


def add_landsat_parser(commands: argparse._SubParsersAction) -> None:
    landsat = commands.add_parser(
        "landsat", help="Levine (1981): Tables 1, 3-6 of the MSS control-point filter",
        description="Levine (1981), the Landsat-D MSS control-point filter: Tables 1 and 3-6 reproduced next "
        "to the paper's numbers.",
    )
    landsat.add_argument("--quick", action="store_true", help="fewer samples and Table 6 cells (seconds)")
    landsat.add_argument("--json", action="store_true", help="print the tables as one JSON object")
    landsat.add_argument("--sets", type=positive_int, default=400, help="random CP sets per Table 6 cell (paper: 300-500)")
    landsat.add_argument("--samples", type=positive_int, default=500, help="Monte Carlo samples per Table 4 example")
    landsat.add_argument("--seed", type=int, default=1981, help="random control-point seed (default 1981)")
    landsat.set_defaults(run=run_landsat)


@command
def run_landsat(args: argparse.Namespace) -> None:
    """The ``landsat`` command."""
    from gtsam_mig.experiments.levine1981 import format_report, reproduce

    bar = ProgressBar(delay=2.0, eta=False)  # examples and table cells of unlike cost: no eta
    report = reproduce(args.sets, args.samples, args.quick, args.seed, progress=bar)
    print(json.dumps(report, indent=2, default=float) if args.json else format_report(report))


def add_landsat_filter_parser(commands: argparse._SubParsersAction) -> None:
    sub = commands.add_parser(
        "landsat-filter", help="the MSS control-point filter on one scene's CP file",
        description="Levine (1981) on one scene: read a control-point CSV, choose the estimates (sec V), reject "
        "outliers by data snooping, run the global chi-square test, and report the deviations with the "
        "predicted 90% errors per pixel and at the worst pixel of the scene.",
    )
    sub.add_argument("cp_file", type=Path, help="control-point CSV (gtsam_mig.io.control_points)")
    sub.add_argument("--dem", type=Path, help="DEM GeoTIFF or SRTM .hgt(.zip) for the control points whose height is empty "
                     "(default: 0 m; heights above a geoid are made ellipsoidal); a point off the DEM or in a hole is an error")
    sub.add_argument("--geoid", type=Path, metavar="GRID",
                     help="undulation grid (GTX/GeoTIFF) for a DEM whose heights are above a geoid "
                     "(SRTM: EGM96; default: PROJ's data directory)")
    sub.add_argument("--json", action="store_true", help="print one JSON object")
    sub.add_argument("--sigma", type=positive_float, nargs=2, default=(10.0, 12.0), metavar=("S1", "S2"),
                     help="cross-/along-track sigmas (m) of points without their own (default 10 12)")
    sub.add_argument("--estimate", default="auto", help="'auto' (sec V, default) or names, e.g. P,R,Y,RAD")
    sub.add_argument("--rule", choices=("exact", "eq36"), default="exact", help="90%% rule of the selection")
    sub.add_argument("--alpha", type=probability, default=0.01, help="outlier test level per point (0.01 = chi-square 9.21)")
    sub.add_argument("--scale-covariance", action="store_true", help="scale the covariance by sigma0^2")
    sub.add_argument("--body-frame", choices=("earth_fixed", "inertial"), default="earth_fixed",
                     help="attitude axes follow the Earth-fixed (default) or the inertial velocity")
    sub.add_argument("--scene", type=int, nargs=3, metavar=("LSAT", "PATH", "ROW"), help="if the file has no '# scene:' line")
    sub.add_argument("--residuals", type=Path, help="also write the per-point residual CSV")
    sub.add_argument("--out", type=Path, help="also write the JSON document to this file")
    sub.add_argument("--map", type=Path, help="also write the predicted 90%% error map (PNG, needs matplotlib)")
    add_force_argument(sub)
    sub.set_defaults(run=print_landsat_filter)


@command
def print_landsat_filter(args: argparse.Namespace) -> None:
    """The ``landsat-filter`` command: the text report or the JSON document on stdout."""
    document = run_landsat_filter(args)
    print(json.dumps(document, indent=2, default=float) if args.json else format_landsat_filter(document))


def run_landsat_filter(args: argparse.Namespace) -> dict:
    """The ``landsat-filter`` command: read, filter, report; returns the JSON document."""
    from gtsam_mig.io.control_points import filter_document, read_control_points, write_document, write_residuals
    from gtsam_mig.landsat.filter import ControlPointFilter
    from gtsam_mig.landsat.mss import MSSGeometry
    from gtsam_mig.landsat.report import plot_error_map, scene_report
    from gtsam_mig.landsat.som import SceneFrame

    for option, kind in (("residuals", None), ("out", None), ("map", "a PNG image")):
        if getattr(args, option):
            output_file(getattr(args, option), f"--{option}", args.force, kind)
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
        # sigma unused: the heights are taken as exact
        height_at = DEM.open(args.dem, sigma=1.0, bounds=bounds, geoid=args.geoid).valid_height_at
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
        lines.append(f"global test: sigma0^2 = {g['variance_factor']:.3f} (dof {sol['dof']}, p this large {g['p_value']:.3f}, "
                     f"this small {g['p_value_low']:.3f}), {g['verdict']} at {g['alpha']:g} two-sided; by chance in "
                     f"[{g['interval'][0]:.2f}, {g['interval'][1]:.2f}]"
                     + ("; covariance scaled" if sol["variance_factor_applied"] else ""))
    s, w = rep["scene"], rep["worst_pixel"]
    lines.append(f"predicted 90% errors (m), rates {'in' if rep['include_rates'] else 'out'}: "
                 f"CT/AT/DIST over 90% of pixels {s['ct']:.1f} / {s['at']:.1f} / {s['dist']:.1f}; "
                 f"worst pixel {w['ct']:.1f} / {w['at']:.1f} / {w['dist']:.1f}")
    return "\n".join(lines)
