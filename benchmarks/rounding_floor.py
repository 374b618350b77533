"""How far the batch's points move when every measurement changes by one unit in the last place.

The issue that asks for a faster batch also asks for "the same results as today to 1e-8 m". This
script measures how much room that leaves: it geopositions a simulated block
(:func:`gtsam_mig.experiments.synthetic.rpc_block`, bench_batch's block) once as given and once with
every measured image coordinate moved by one unit in the last place (``np.nextafter``, up or down
at random: ~2e-12 px, a ground shift of ~1e-12 m), for the compiled loops (numba, the ``fast``
extra) and the numpy forms in turn, and prints per route how far the points moved (ECEF, m): the
largest move, the 99.9th percentile, the share of points that moved at all, and how far the two
routes' unperturbed points are apart. A move of a few 1e-9 m is rounding: the ECEF coordinates
themselves are spaced ~9e-10 m apart, and the rays' narrow intersection angles stretch the height's
rounding several times. Any change to the arithmetic (another order of sums, another formula for
a sine) moves the points by as much. Run:

    python benchmarks/rounding_floor.py [--points 20000] [--images 5] [--seed 1]
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.plumbing import compiled


def last_place_moved(batch: BatchObservations, seed: int) -> BatchObservations:
    """`batch` with every measured coordinate moved to its neighbouring double, up or down at random."""
    up = np.random.default_rng(seed).random(batch.measurements.shape) < 0.5
    moved = np.nextafter(batch.measurements, np.where(up, np.inf, -np.inf))
    return BatchObservations(batch.sensors, batch.point_index, batch.image_index, moved,
                             batch.measurement_covariances, n_points=batch.n_points)


def moves(batch: BatchObservations, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The points' ECEF positions as given, and how far each moved with the last-place change (m)."""
    given = geoposition_many(batch).points["point_ecef"]
    moved = geoposition_many(last_place_moved(batch, seed)).points["point_ecef"]
    return given, np.linalg.norm(moved - given, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    batch, _ = rpc_block(args.points, args.images, seed=args.seed)
    routes = (["compiled"] if compiled.available() else []) + ["numpy"]
    given = {}
    print(f"{args.points} points x {args.images} images; every measurement moved by one unit in the last place:")
    print(f"{'route':<10}{'largest move m':>16}{'99.9% m':>12}{'moved':>9}")
    with compiled.setting_kept():
        for route in routes:
            os.environ["GTSAM_MIG_NUMBA"] = "1" if route == "compiled" else "0"
            given[route], moved = moves(batch, args.seed)
            print(f"{route:<10}{moved.max():>16.2e}{np.quantile(moved, 0.999):>12.2e}{np.mean(moved > 0):>9.1%}")
    if len(given) == 2:
        apart = np.linalg.norm(given["compiled"] - given["numpy"], axis=1)
        print(f"the two routes' points as given: {apart.max():.2e} m apart at most")


if __name__ == "__main__":
    main()
