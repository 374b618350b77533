"""``gtsam-mig experiment``: Settergren & Merickel (2017)'s experiments, Figures 1-6, CSVs and a
summary (:mod:`gtsam_mig.experiments.settergren2017`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gtsam_mig.cli.common import add_force_argument, command, output_folder, positive_int
from gtsam_mig.plumbing.progress import ProgressBar

#: What the command writes into --out (gtsam_mig.experiments.settergren2017.write_outputs).
OUTPUT_NAMES = ("subsets.csv", "summary.md", "self_projected.csv", *(f"figure{k}.png" for k in range(1, 7)))


def add_experiment_parser(commands: argparse._SubParsersAction) -> None:
    experiment = commands.add_parser(
        "experiment", help="the paper's experiments: Figures 1-6, CSV, summary",
        description="Settergren & Merickel (2017) on the 1000-image testbed: MIG and Hourglass on 100 random "
        "subsets for each n in 4..100, 105..995 (27,600 of each) and the self-projected covariance study; "
        "writes subsets.csv, self_projected.csv, summary.md and figure1-6.png (figures need the 'plots' extra: "
        "pip install 'gtsam-mig[plots]').",
    )
    experiment.add_argument("--quick", action="store_true", help="a small run (seconds) instead of the paper's")
    experiment.add_argument("--out", type=Path, default=Path("output/experiment"), help="output folder")
    add_force_argument(experiment)
    experiment.add_argument(
        "--workers", type=positive_int, default=None, help="processes (default: 1 with --quick, where starting a worker "
        "costs more than the run, else 2)"
    )
    experiment.add_argument("--scheduler", help="run on the Dask cluster at this address instead of local processes")
    experiment.add_argument("--seed", type=int, default=2017, help="random subsets' seed (default 2017)")
    experiment.add_argument("--no-figures", action="store_true", help="skip the PNG figures (no matplotlib needed)")
    experiment.add_argument(
        "--rotate", action="store_true", help="Hourglass on planes perpendicular to the mean ray instead of the "
        "paper's horizontal planes"
    )
    experiment.set_defaults(run=run_experiment)


@command
def run_experiment(args: argparse.Namespace) -> None:
    """The ``experiment`` command."""
    from dataclasses import replace

    from gtsam_mig.experiments import settergren2017 as paper

    output_folder(args.out, "--out", args.force, OUTPUT_NAMES)

    config = paper.ExperimentConfig.quick() if args.quick else paper.ExperimentConfig()
    config = replace(config, seed=args.seed, rotate=args.rotate, workers=args.workers or config.workers)
    results = paper.run(config, ProgressBar(), scheduler=args.scheduler)
    print(paper.summary_markdown(results))
    written = paper.write_outputs(results, args.out, with_figures=not args.no_figures)
    print("wrote " + ", ".join(str(p) for p in written))
