"""``gtsam-mig correlation-experiment``: the Monte-Carlo proof that MIG's error estimate is honest
for correlated images (:mod:`gtsam_mig.experiments.correlated_images`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gtsam_mig.cli.common import add_force_argument, command, output_folder, positive_int
from gtsam_mig.plumbing.progress import ProgressBar


def add_correlation_experiment_parser(commands: argparse._SubParsersAction) -> None:
    experiment = commands.add_parser(
        "correlation-experiment", help="Monte Carlo: CE90/LE90 coverage with correlated images, declared or not",
        description="On the physical synthetic testbed, draw the images' parameter errors jointly (the perturbations "
        "of one real image sharing a fraction rho of each parameter's error, or CSM's four-parameter temporal model "
        "over a simulated pass) and compare MIG with the correlation declared against MIG with independence assumed: "
        "CE90/LE90 coverage, mean Mahalanobis d^2, reported and true CE90, the covariance floor and the effective "
        "number of images. Writes correlation.csv, correlation.md and correlation_ce90.png (the figure needs the "
        "'plots' extra).",
    )
    experiment.add_argument("--quick", action="store_true", help="a small run (n = 10, 50; 1000 trials)")
    experiment.add_argument("--trials", type=positive_int, help="trials per cell (default 10000)")
    experiment.add_argument("--seed", type=int, default=18, help="random seed (default 18)")
    experiment.add_argument("--out", type=Path, default=Path("output/correlation"), help="output folder")
    experiment.add_argument("--no-figures", action="store_true", help="skip the PNG figure (no matplotlib needed)")
    add_force_argument(experiment)
    experiment.set_defaults(run=run_correlation_experiment)


#: The files `correlation-experiment` writes into --out.
OUTPUT_NAMES = ("correlation.csv", "correlation.md", "correlation_ce90.png")


@command
def run_correlation_experiment(args: argparse.Namespace) -> None:
    """The ``correlation-experiment`` command."""
    from dataclasses import replace

    from gtsam_mig.experiments import correlated_images as experiment

    output_folder(args.out, "--out", args.force, OUTPUT_NAMES)
    config = experiment.CorrelationExperimentConfig.quick() if args.quick else experiment.CorrelationExperimentConfig()
    config = replace(config, seed=args.seed, trials=args.trials or config.trials)
    rows = experiment.run(config, ProgressBar())
    print(experiment.table_markdown(rows))
    written = experiment.write_outputs(rows, args.out, with_figure=not args.no_figures)
    print("wrote " + ", ".join(str(p) for p in written))
