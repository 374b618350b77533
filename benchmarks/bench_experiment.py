"""Wall time of the paper's experiment (27,600 subset MIGs + Hourglass, 300 self-projected runs).

Prints a table: the quick configuration and the full one, with 1 and 2 worker processes, and
the time per MIG + Hourglass pair; the ratio column is against the single-worker full run.

    python benchmarks/bench_experiment.py [--skip-full]
"""

from __future__ import annotations

import argparse
import time

from gtsam_mig.experiments.settergren2017 import ExperimentConfig, run


def timed(config: ExperimentConfig) -> tuple[float, int]:
    start = time.perf_counter()
    results = run(config)
    pairs = len(results.subsets) + sum(1 + config.subsamples for _ in results.self_projected)
    return time.perf_counter() - start, pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skip-full", action="store_true", help="only the quick configuration")
    args = parser.parse_args()
    cases = [("quick", ExperimentConfig.quick(1)), ("quick", ExperimentConfig.quick(2))]
    if not args.skip_full:
        cases += [("full", ExperimentConfig(workers=1)), ("full", ExperimentConfig(workers=2))]
    rows = [(name, config.workers, *timed(config)) for name, config in cases]
    baseline = next((r[2] for r in rows if r[0] == "full" and r[1] == 1), rows[0][2])
    print(f"{'config':>7} {'workers':>7} {'seconds':>9} {'MIG+HG runs':>12} {'ms/run':>8} {'vs full 1 worker':>17}")
    for name, workers, seconds, pairs in rows:
        print(f"{name:>7} {workers:>7} {seconds:9.1f} {pairs:>12} {1e3 * seconds / pairs:8.2f} {seconds / baseline:17.2f}")


if __name__ == "__main__":
    main()
