"""Hourglass-seeded MIG against a start 1 km off: iterations and wall time.

For n = 10, 100, 1000 testbed images: the default (Hourglass seed) and a start 800 m east and
600 m south of it, with the normal iteration budget and with a budget of one iteration.

    python benchmarks/bench_seed.py
"""

from __future__ import annotations

import numpy as np
from timing import best_time

from gtsam_mig.estimation.hourglass import hourglass_observations
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets

OFFSET = np.array([800.0, -600.0, 0.0])  # 1 km


def main() -> None:
    testbed = datasets.reference_testbed()
    print(f"{'n':>5} {'start':>10} {'iterations':>10} {'solve ms':>9} {'ratio':>6} {'seeding ms':>11}  converged in 1 iteration")
    for n in (10, 100, 1000):
        bundle = ObservationSet(testbed.observations(datasets.balanced_subset(n)))
        t_glass, glass = best_time(lambda: hourglass_observations(bundle))
        seed = glass.point
        t_seed, seeded = best_time(lambda: geoposition(bundle, seed))
        t_far, far = best_time(lambda: geoposition(bundle, seed + OFFSET))
        one_seed = geoposition(bundle, seed, max_iterations=1).converged
        one_far = geoposition(bundle, seed + OFFSET, max_iterations=1).converged
        print(f"{n:>5} {'hourglass':>10} {seeded.iterations:>10} {1e3 * t_seed:9.2f} {1.0:6.2f} {1e3 * t_glass:11.2f}  {one_seed}")
        print(f"{n:>5} {'1 km off':>10} {far.iterations:>10} {1e3 * t_far:9.2f} {t_far / t_seed:6.2f} {'-':>11}  {one_far}")


if __name__ == "__main__":
    main()
