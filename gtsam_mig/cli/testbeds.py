"""``gtsam-mig testbed`` and ``gtsam-mig synthetic``: MIG on the shipped and the synthetic 1000-image testbeds."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from gtsam_mig.cli.common import add_force_argument, command, output_file
from gtsam_mig.plumbing.progress import Progress, ProgressBar

if TYPE_CHECKING:  # the estimator loads when a command runs, not to print --help
    from gtsam_mig.estimation.mig import GeopositionResult


def synthetic_table(
    seed: int = 2017, sizes: Sequence[int] = (10, 100, 1000), progress: Progress | None = None
) -> tuple[list[GeopositionResult], str]:
    """MIG on balanced subsets of the synthetic testbed, and the table printed by ``synthetic``.

    `progress` is called after the testbed is built and after each MIG (the 1000-image one
    dominates: each physical model iterates its own ground-to-image), and with each MIG's own
    phase (Gauss-Newton step, marginals) in the label.
    """
    from gtsam_mig.estimation.mig import geoposition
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
        step = None
        if progress:
            progress(1 + k, steps, f"MIG n={n}")

            def step(done: int, total: int, label: str, k: int = k, n: int = n) -> None:
                progress(1 + k, steps, f"MIG n={n}, {label}")  # the solver's own phase, in the same step

        results.append(geoposition(bundle.subset(balanced_indices(n)), progress=step))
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
    from gtsam_mig.estimation.mig import geoposition
    from gtsam_mig.io import datasets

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


def add_testbed_parser(commands: argparse._SubParsersAction) -> None:
    testbed = commands.add_parser(
        "testbed", help="MIG on the shipped 1000-image testbed, n = 10, 100, 1000",
        description="MIG on the authors' real 1000-image WorldView-1 testbed (shipped): the ten real images, "
        "100 and all 1000; point, error vs truth, CE90/LE90, reference variance, next to the paper's result.",
    )
    testbed.add_argument("--json", action="store_true", help="print JSON instead of the table")
    testbed.set_defaults(run=run_testbed)


@command
def run_testbed(args: argparse.Namespace) -> None:
    """The ``testbed`` command."""
    results, table = testbed_table()
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        print(table)


def add_synthetic_parser(commands: argparse._SubParsersAction) -> None:
    synthetic = commands.add_parser(
        "synthetic", help="MIG on the synthetic 1000-image pushbroom testbed",
        description="The paper's synthetic testbed rebuilt on physical pushbroom models (ten WorldView-1-like "
        "images x 100 perturbations, seeded): MIG on 10, 100 and 1000 of them, errors vs truth in ENU metres.",
    )
    synthetic.add_argument("--seed", type=int, default=2017, help="seed of the perturbations (default 2017)")
    synthetic.add_argument("--save", type=Path, help="also write the testbed (.npz) for `locate`")
    add_force_argument(synthetic)
    synthetic.add_argument("--json", action="store_true", help="print the three results as JSON")
    synthetic.set_defaults(run=run_synthetic)


@command
def run_synthetic(args: argparse.Namespace) -> None:
    """The ``synthetic`` command."""
    if args.save:
        from gtsam_mig.experiments.synthetic import SyntheticTestbed

        if args.save.suffix != ".npz":  # numpy's savez adds the suffix
            args.save = args.save.with_name(args.save.name + ".npz")
        output_file(args.save, "--save", args.force)
        SyntheticTestbed.generate(args.seed).save(args.save)
        print(f"wrote the synthetic testbed (seed {args.seed}) to {args.save}; `gtsam-mig locate {args.save}` "
              "runs MIG on it", file=sys.stderr)
    results, table = synthetic_table(args.seed, progress=ProgressBar(eta=False))  # its steps differ 100-fold in cost
    print(json.dumps([r.to_dict() for r in results], indent=2) if args.json else table)
