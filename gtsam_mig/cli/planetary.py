"""``gtsam-mig bundle-network``: bundle adjustment of the CSM images of an ISIS control network
(:mod:`gtsam_mig.io.network_bundle`), e.g. Mars CTX images from their usgscsm ISDs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gtsam_mig.cli.common import LOSS_NAMES, add_force_argument, command, output_folder, positive_float, probability
from gtsam_mig.plumbing.progress import ProgressBar


#: The defaults of :mod:`gtsam_mig.io.network_bundle`, named here so that building the parser (``--help``)
#: imports no sensor model or estimator (tests/test_mars_ctx.py holds the two equal).
PIXEL_SIGMA, HEIGHT_SIGMA, HORIZONTAL_SIGMA = 0.5, 75.0, 1000.0
PARAMETER_SET_NAMES = ("all", "position-attitude", "attitude")


def add_bundle_network_parser(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "bundle-network",
        help="bundle-adjust the CSM images of an ISIS control network (Mars CTX, ...)",
        description="An ISIS control network (.net, version 5) + the usgscsm linescan ISDs of its images -> robust "
        "bundle adjustment of the CSM parameters with usgscsm's priors, the a-priori surface points as a height "
        "prior -> the adjusted network (.net), points.csv and points.geojson in the body's coordinates with "
        "CE90/LE90, summary.json (residual RMS per image before and after, adjusted parameters).",
    )
    parser.add_argument("network", type=Path, help="ISIS control network (.net)")
    parser.add_argument("--isd", type=Path, nargs="+", required=True, help="usgscsm ISDs (JSON) of the images")
    parser.add_argument(
        "--pixel-sigma",
        type=positive_float,
        default=PIXEL_SIGMA,
        help=f"measurement sigma, px, where the network gives none (default {PIXEL_SIGMA})",
    )
    parser.add_argument(
        "--height-sigma",
        type=positive_float,
        default=HEIGHT_SIGMA,
        help=f"sigma of the a-priori points' heights, m (they lie on a DEM; default {HEIGHT_SIGMA:g})",
    )
    parser.add_argument(
        "--horizontal-sigma",
        type=positive_float,
        default=HORIZONTAL_SIGMA,
        help=f"sigma of the a-priori points' horizontal position, m per axis (default {HORIZONTAL_SIGMA:g})",
    )
    parser.add_argument(
        "--parameters",
        default="all",
        help=f"CSM parameters to adjust: {', '.join(PARAMETER_SET_NAMES)} or indices 0..15 like 0,1,2,6,7,8 "
        "(default all, with usgscsm's a-priori covariance)",
    )
    parser.add_argument("--loss", type=str.lower, choices=(*LOSS_NAMES, "none"), default="cauchy",
                        help="robust loss of the snooping passes ('none': plain snooping)")
    parser.add_argument("--alpha", type=probability, default=0.001, help="level of the residual tests (default 0.001)")
    parser.add_argument(
        "--mig",
        action="store_true",
        help="also geoposition every point from its measures alone (MIG, C_p folded in): mig_points.csv",
    )
    parser.add_argument("--out", type=Path, default=Path("output/bundle-network"), help="output folder")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_force_argument(parser)
    parser.set_defaults(run=run_bundle_network)


#: The files `bundle-network` writes into --out (the adjusted network is named after the network's id).
OUTPUT_NAMES = ("points.csv", "points.geojson", "summary.json", "mig_points.csv")


@command
def run_bundle_network(args: argparse.Namespace) -> dict:
    """The ``bundle-network`` command: outputs written to ``--out``; returns the summary."""
    from gtsam_mig.io.control_network_observations import read_network_images
    from gtsam_mig.io.network_bundle import (
        adjust_network,
        format_summary,
        locate_network_points,
        parse_parameter_set,
        write_network_outputs,
    )

    active = parse_parameter_set(args.parameters)
    output_folder(args.out, "--out", args.force, OUTPUT_NAMES)
    images = read_network_images(args.network, args.isd)
    loss = None if args.loss.lower() == "none" else args.loss
    adjustment = adjust_network(
        images,
        pixel_sigma=args.pixel_sigma,
        height_sigma=args.height_sigma,
        horizontal_sigma=args.horizontal_sigma,
        active=active,
        loss=loss,
        alpha=args.alpha,
        progress=ProgressBar(),
    )
    mig = locate_network_points(images, args.pixel_sigma) if args.mig else None
    paths = write_network_outputs(adjustment, args.out, mig)
    summary = json.loads(paths["summary"].read_text(encoding="utf-8"))
    summary["files"] = {kind: str(path) for kind, path in paths.items()}
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return summary
