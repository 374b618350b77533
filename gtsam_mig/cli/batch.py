"""``gtsam-mig locate-many``: batch MIG of every point of a tie-point file (:mod:`gtsam_mig.estimation.batch`)."""

from __future__ import annotations

import argparse
from importlib.util import find_spec
from pathlib import Path

from gtsam_mig.cli.common import (
    add_force_argument,
    command,
    nonnegative_float,
    output_file,
    positive_float,
    positive_int,
)
from gtsam_mig.plumbing.progress import ProgressBar


def add_locate_many_parser(commands: argparse._SubParsersAction) -> None:
    many = commands.add_parser(
        "locate-many", help="batch MIG of every point of a tie-point file",
        description="Geoposition every point of a tie-point CSV seen in RPC images, all points solved together "
        "(gtsam_mig.estimation.batch): one row per point with its position, covariance, CE90/LE90, reference variance, "
        "convergence and worst image by data snooping; points that cannot be solved get a status, not an abort.",
    )
    many.add_argument("tie_file", type=Path, help="tie-point CSV (point_id,image_id,col,row[,sigma_col,sigma_row])")
    many.add_argument("--images", type=Path, nargs="+", required=True,
                      help="the images as `match` and `bundle` read them: GeoTIFFs with RPC tags, VRTs, or RPC files "
                           "(ISD, RPC text, DIMAP, JSON); image id = file name up to its first dot (rpc_01.xml -> rpc_01)")
    many.add_argument("--out", type=Path, required=True, help="results: .csv, .npz or .parquet")
    add_force_argument(many)
    many.add_argument("--pixel-sigma", type=positive_float, default=0.5, help="pixels, where the file gives none (default 0.5)")
    many.add_argument("--error-model", choices=("rpc", "matching"), default="rpc",
                      help="rpc: the files' ERR_BIAS/ERR_RAND as sensor-parameter and measurement covariance "
                           "(default); matching: only the tie points' pixel sigmas (relative accuracy)")
    many.add_argument("--assumed-bias", type=nonnegative_float, help="ERR_BIAS (m) to assume where a file has none")
    many.add_argument("--assumed-rand", type=nonnegative_float, help="ERR_RAND (m) to assume where a file has none")
    many.add_argument("--crs", help="result frame, e.g. EPSG:32631 (default EPSG:4979, the RPCs' own)")
    many.add_argument("--correlation", type=Path, metavar="SPEC.json",
                      help="known correlations between the images (a gtsam-mig-correlation JSON document): every "
                           "point is then solved with its full 2n x 2n weight C_m + A C_p A' (needs --error-model rpc)")
    many.add_argument("--same-pass-rho", type=float, metavar="R",
                      help="images of one pass (from the images' files) share a fraction R of each parameter's error")
    many.add_argument("--chunk-size", type=positive_int, default=20_000, help="points solved together (default 20000)")
    many.add_argument("--workers", type=positive_int, default=1,
                      help="Dask worker processes on an embedded local cluster (default 1 = no Dask: on one "
                           "machine the process alone is faster, shipping results back costs more than computing them)")
    many.add_argument("--scheduler", help="run on the Dask cluster at this address")
    many.set_defaults(run=run_locate_many)


@command
def run_locate_many(args: argparse.Namespace) -> None:
    """The ``locate-many`` command: tie points + images (as `match` and `bundle` read them) -> one result row per point."""
    from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
    from gtsam_mig.io.batch_results import SUFFIXES, write_batch_results
    from gtsam_mig.io.images import load_images
    from gtsam_mig.io.tiepoints import read_tiepoints
    from gtsam_mig.plumbing.errors import FileFormatError, InputError, MigError
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel

    if args.out.suffix.lower() not in SUFFIXES:
        raise FileFormatError(f"unknown result format {args.out.suffix!r}: use one of {', '.join(SUFFIXES)}", args.out)
    if args.out.suffix.lower() == ".parquet" and find_spec("pyarrow") is None:
        raise MigError("writing Parquet needs pyarrow: pip install pyarrow (or write .csv / .npz)")
    output_file(args.out, "--out", args.force)
    if args.crs is not None:
        from gtsam_mig.geodesy.frames import as_3d_crs

        try:
            as_3d_crs(args.crs)
        except InputError as exc:
            raise InputError(f"--crs {args.crs}: {exc}") from None
    correlated = args.correlation is not None or args.same_pass_rho is not None
    if args.correlation is not None and args.same_pass_rho is not None:
        raise InputError("give --correlation or --same-pass-rho, not both")
    if correlated and args.error_model != "rpc":
        raise InputError("--correlation and --same-pass-rho correlate the images' sensor-parameter errors: they need "
                         "--error-model rpc (with --error-model matching the images have none)")
    if args.correlation is not None and not args.correlation.is_file():
        raise InputError(f"--correlation {args.correlation}: no such file")
    sensors, extra = {}, {}
    images = load_images(args.images)
    for image in images:
        if args.error_model == "rpc":
            model = BiasedRPCModel(image.rpc, assumed_bias_m=args.assumed_bias, assumed_rand_m=args.assumed_rand)
            extra[image.image_id] = model.random_covariance
            sensors[image.image_id] = model
        else:
            sensors[image.image_id] = image.rpc
    if args.correlation is not None:  # a bundle's posterior replaces the files' ERR_BIAS
        from gtsam_mig.io.correlation_spec import with_replaced_covariances

        sensors = with_replaced_covariances(sensors, args.correlation)
    ties = read_tiepoints(args.tie_file)
    observations = BatchObservations.from_tiepoints(ties, sensors, args.pixel_sigma, extra)
    joint = _joint_covariance(args, observations, images) if correlated else None
    result = geoposition_many(observations, crs=args.crs, chunk_size=args.chunk_size, progress=ProgressBar(),
                              workers=args.workers, scheduler=args.scheduler, correlation=joint)
    from gtsam_mig.estimation.reliability import batch_reliability

    # Baarda's reliability figures assume independent images (as `locate` says for one point).
    reliability = None if joint is not None else batch_reliability(observations, result)
    write_batch_results(args.out, result, reliability)
    summary = result.summary()
    print(f"{summary['points']} points from {summary['observations']} measurements in {len(sensors)} images: "
          + ", ".join(f"{k} {v}" for k, v in summary["status"].items())
          + f"; converged {summary['converged']}, suspect {summary['suspect']}; median CE90 "
          f"{summary['median_ce90']:.3f} m, LE90 {summary['median_le90']:.3f} m ({summary['crs']}); "
          + (f"{int((~reliability.testable & result.ok).sum())} points not testable by residuals in some direction"
             if reliability is not None else
             f"images correlated ({len(joint.groups)} group(s)): reliability not computed, it assumes independent images"))
    for k, message in list(result.errors.items())[:10]:
        print(f"  point {result.point_ids[k]}: {result.points['status'][k]}: {message}")
    if len(result.errors) > 10:
        print(f"  ... and {len(result.errors) - 10} more (see the message column)")
    print(f"wrote {args.out}")


def _joint_covariance(args: argparse.Namespace, observations, images):
    """The images' joint C_p from --correlation or --same-pass-rho, in the batch's image order,
    with sensor ids and times from the images' files (:func:`gtsam_mig.io.correlation_spec.image_acquisition`)."""
    from gtsam_mig.io.correlation_spec import declared_correlation, image_acquisition

    by_id = {image.image_id: image for image in images}
    ids = list(observations.image_ids)
    return declared_correlation(ids, [sensor.parameter_covariance for sensor in observations.sensors],
                                [image_acquisition(by_id[i]) for i in ids], args.correlation, args.same_pass_rho,
                                "--same-pass-rho")
