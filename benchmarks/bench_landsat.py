"""Levine (1981) Table 6 wall time, and the cost of one filter solve through GTSAM vs numpy.

Prints (1) the full Table 6 (36 cells x 400 random CP sets, automatic selection, 15 x 15 grid),
(2) per-solve times for N = 4 and 15 control points: the GaussianFactorGraph elimination with
Marginals against the direct numpy solve of eq (9)-(14), with the ratio, (3) the scene report of
layout E (N = 4, sigma 20 / 24 m, automatic selection): 90% errors over 90% of the pixels and at
the worst pixel, without and with the rate term, and its time.

    python benchmarks/bench_landsat.py [--sets 400] [--skip-table6]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from timing import best_time

from gtsam_mig.experiments.levine1981 import LAYOUTS_KM, TABLE6_N, TABLE6_SIGMA1, random_layout, table6_cell
from gtsam_mig.landsat.filter import FOUR_ESTIMATES, ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import MSSGeometry
from gtsam_mig.landsat.report import scene_report


def numpy_solve(mu: np.ndarray, dx: np.ndarray, sigmas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq (11)-(14) directly."""
    a = mu.reshape(-1, mu.shape[2])
    w = np.tile(sigmas**-2, len(mu))
    normal = a.T @ (a * w[:, None])
    return np.linalg.solve(normal, a.T @ (w * dx.ravel())), np.linalg.inv(normal)


def per_call(function, repeats: int = 300) -> float:
    """Mean seconds per call over `repeats` calls (best of three such batches)."""
    return best_time(lambda: [function() for _ in range(repeats)])[0] / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", type=int, default=400)
    parser.add_argument("--skip-table6", action="store_true")
    args = parser.parse_args()
    geometry = MSSGeometry()
    if not args.skip_table6:
        start = time.perf_counter()
        for n in TABLE6_N:
            for sigma1 in TABLE6_SIGMA1:
                table6_cell(geometry, n, sigma1, args.sets)
        total = time.perf_counter() - start
        print(f"Table 6: {len(TABLE6_N) * len(TABLE6_SIGMA1)} cells x {args.sets} CP sets in {total:.1f} s (one process)\n")
    print(f"{'N':>3} {'numpy eq 9-14 (us)':>19} {'GTSAM graph (us)':>17} {'ratio':>6}")
    rng = np.random.default_rng(0)
    sigmas = np.array([10.0, 12.0])
    for n in (4, 15):
        locations = random_layout(geometry, n, rng, 25e3)
        filt = ControlPointFilter(geometry, *sigmas, FOUR_ESTIMATES)
        mu, times = filt.design(locations)
        dx = rng.normal(0, 20, (n, 2))
        points = [ControlPoint(p, d) for p, d in zip(locations, dx)]
        t_numpy = per_call(lambda: numpy_solve(mu, dx, sigmas))
        t_gtsam = per_call(lambda: filt.solve(points, mu, times))
        print(f"{n:>3} {1e6 * t_numpy:19.1f} {1e6 * t_gtsam:17.1f} {t_gtsam / t_numpy:6.1f}")

    layout = np.array(LAYOUTS_KM["E"]) * 1e3
    solution = ControlPointFilter(geometry, 20.0, 24.0, "auto").fit([ControlPoint(p, [0.0, 0.0]) for p in layout])
    print(f"\nscene report, layout E, sigma 20 / 24 m, estimated {', '.join(solution.names)} (90% errors, m)")
    print(f"{'rates':>6} {'pixels CT':>10} {'AT':>6} {'DIST':>6} {'worst CT':>9} {'AT':>6} {'DIST':>6} {'sec III DIST':>13} {'time (s)':>9}")
    for rates in (False, True):
        seconds, report = best_time(lambda: scene_report(solution, include_rates=rates), repeats=1)
        p, w = report.scene90, report.worst90
        print(f"{'in' if rates else 'out':>6} {p['ct']:10.1f} {p['at']:6.1f} {p['dist']:6.1f} {w['ct']:9.1f} {w['at']:6.1f} "
              f"{w['dist']:6.1f} {report.levine90['dist']:13.1f} {seconds:9.2f}")


if __name__ == "__main__":
    main()
