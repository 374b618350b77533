"""The ``gtsam-mig`` parser, assembled from the command groups' own, and its error handling."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from gtsam_mig.cli import batch, correlation, experiment, imagery, landsat, locate, planetary, testbeds
from gtsam_mig.plumbing.errors import MigError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gtsam-mig",
        description="Multi-Image Geopositioning with honest error estimates (Settergren & Merickel 2017), "
        "Hourglassing, and the Landsat-D MSS control-point filter (Levine 1981), on GTSAM. "
        "`gtsam-mig COMMAND -h` describes each command.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    # the order of `gtsam-mig -h`
    testbeds.add_testbed_parser(commands)
    locate.add_locate_parser(commands)
    experiment.add_experiment_parser(commands)
    correlation.add_correlation_experiment_parser(commands)
    batch.add_locate_many_parser(commands)
    testbeds.add_synthetic_parser(commands)
    landsat.add_landsat_parser(commands)
    landsat.add_landsat_filter_parser(commands)
    locate.add_convert_parser(commands)
    imagery.add_match_parser(commands)
    imagery.add_bundle_parser(commands)
    planetary.add_bundle_network_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gtsam-mig`` console script: 0 on success, 2 on a refused input."""
    args = _parser().parse_args(argv)
    try:
        args.run(args)
    except MigError as exc:
        print(f"gtsam-mig: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"gtsam-mig: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
