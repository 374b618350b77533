"""The ``gtsam-mig`` command line.

``gtsam-mig testbed``
    MIG on the shipped 1000-image WorldView-1 testbed for n = 10, 100, 1000 (the README's main
    command): point, error vs truth, CE90/LE90, reference variance.
``gtsam-mig locate FILE [--json]``
    MIG of one ground point from a projector log (``HOURMIG`` lines, ``.txt`` or ``.txt.xz``) or
    a gtsam-mig JSON observation document (:mod:`gtsam_mig.observation_file`).
``gtsam-mig locate-many TIE_FILE --images RPC... --out results.csv``
    Batch MIG of every tie point (:mod:`gtsam_mig.batch`); image ids are the RPC files' names
    without their last extension; CSV, ``.npz`` or Parquet by the suffix of ``--out``.
``gtsam-mig experiment [--quick] [--out DIR] [--workers N] [--scheduler ADDRESS]``
    The paper's subset and self-projected covariance experiments (Figures 1-6) with CSVs and a
    markdown summary (:mod:`gtsam_mig.experiments.settergren2017`).
``gtsam-mig synthetic [--seed N] [--save FILE] [--json]``
    The synthetic 1000-image testbed on physical pushbroom models (:mod:`gtsam_mig.synthetic`):
    the same table as ``testbed``; ``locate FILE.npz`` runs MIG on a saved one.
``gtsam-mig landsat [--quick] [--json] [--sets N]``
    Levine (1981), Tables 1 and 3-6, next to the paper's numbers (:mod:`gtsam_mig.landsat.tables`).
"""

from __future__ import annotations

import argparse
import json
import sys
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
    experiment.add_argument("--workers", type=int, default=2, help="Dask worker processes (default 2)")
    experiment.add_argument("--scheduler", help="run on the Dask cluster at this address instead")
    experiment.add_argument("--seed", type=int, default=2017)
    experiment.add_argument("--no-figures", action="store_true", help="skip the PNG figures (no matplotlib needed)")
    _locate_many_parser(commands)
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
    return parser


def _locate_many_parser(commands: argparse._SubParsersAction) -> None:
    many = commands.add_parser("locate-many", help="batch MIG of every point of a tie-point file")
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
    many.add_argument("--workers", type=int, default=None,
                      help="Dask worker processes on an embedded local cluster (default: 2 when dask is installed "
                           "and there is more than one chunk, else 1 = no Dask)")
    many.add_argument("--scheduler", help="run on the Dask cluster at this address")


def run_locate_many(args: argparse.Namespace) -> None:
    """The ``locate-many`` command: tie points + RPC files -> one result row per point."""
    from gtsam_mig.batch import BatchObservations, geoposition_many
    from gtsam_mig.errors import InputError
    from gtsam_mig.io.batch_results import write_batch_results
    from gtsam_mig.io.tiepoints import read_tiepoints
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
    workers = args.workers
    if workers is None:
        from gtsam_mig.distributed import dask_available

        workers = 2 if dask_available() and observations.n_points > args.chunk_size else 1
    result = geoposition_many(observations, crs=args.crs, chunk_size=args.chunk_size, progress=ProgressBar(),
                              workers=workers, scheduler=args.scheduler)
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


def run_experiment(args: argparse.Namespace) -> None:
    """The ``experiment`` command."""
    from dataclasses import replace

    from gtsam_mig.experiments import settergren2017 as paper

    config = paper.ExperimentConfig.quick(args.workers) if args.quick else paper.ExperimentConfig(workers=args.workers)
    config = replace(config, seed=args.seed)
    results = paper.run(config, ProgressBar(), scheduler=args.scheduler)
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
        elif args.command == "locate-many":
            run_locate_many(args)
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
    except MigError as exc:
        print(f"gtsam-mig: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
