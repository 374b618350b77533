"""Bundle adjustment at scale: the Schur-complement route against today's per-observation route.

Dense blocks: 10, 100 and 1000 RPC images with 1000 tie points (each image sees each point with
probability 0.5: ~5,000 / 50,000 / 500,000 observations). `solve_bundle` (point-block Schur
complement, then *every* point and image covariance) is timed beside the reference route
(``method="factors"``: one GTSAM JacobianFactor per observation, gtsam.Marginals), which gets
every covariance up to `--all-covariances-max` images and one point's beyond, as it was
benchmarked before; both must give the same points and covariances. The Schur route's time is
the best of 3 runs up to 100 images (one run beyond), the reference's one run.

Sparse strips (`sparse_bundle_testbed`): images along a strip, each point in 3-8 consecutive
images, growing to 2000 images x 200,000 points (~1.1M observations); each size runs in its own
process so that its peak memory (VmHWM) is its own. Problem generation is not timed.

    python benchmarks/bench_bundle.py [--reference-max 100] [--sparse-max 2000]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, sparse_bundle_testbed
from gtsam_mig.plumbing.progress import ProgressBar

SPARSE_SIZES = ((250, 25_000), (500, 50_000), (1000, 100_000), (2000, 200_000))


def _schur(problem):
    start = time.perf_counter()
    solution = solve_bundle(problem)
    solved = time.perf_counter() - start
    points, parameters = solution.point_covariances(), solution.parameter_covariances()
    return solution, points, parameters, solved, time.perf_counter() - start


def _best_schur(problem, repeats: int):
    """The run with the shortest total of `repeats` (the machine is shared: the fastest is the least disturbed)."""
    return min((_schur(problem) for _ in range(repeats)), key=lambda run: run[4])


def dense(args: argparse.Namespace) -> None:
    print("Dense blocks (1000 points, visibility 0.5): Schur route with all covariances vs the per-observation route")
    print(f"{'images':>6} {'obs':>8} {'iters':>5} {'schur solve':>11} {'schur+all cov':>13} {'reference':>10} "
          f"{'ref covs':>8} {'ratio':>6} {'max |dX| m':>10} {'cov rel':>8} {'refvar':>7}")
    solve_bundle(rpc_bundle_testbed(4, 20)[0])  # warm-up: imports, BLAS thread pools
    for n_images in (10, 100, 1000):
        problem, _ = rpc_bundle_testbed(n_images, args.points, visibility=0.5, n_control=10)
        solution, points, parameters, solved, total = _best_schur(problem, 3 if n_images <= 100 else 1)
        reference, covs, agree, cov_rel = float("nan"), "-", float("nan"), float("nan")
        if n_images <= args.reference_max:
            start = time.perf_counter()
            ref = solve_bundle(problem, method="factors")
            which = range(problem.n_points) if n_images <= args.all_covariances_max else [0]
            ref_points = [ref.point_covariance(j) for j in which]
            ref_parameters = ref.parameter_covariances() if n_images <= args.all_covariances_max else []
            reference = time.perf_counter() - start
            covs = "all" if n_images <= args.all_covariances_max else "1"
            agree = float(np.abs(ref.points - solution.points).max())
            cov_rel = max(float(np.abs(points[j] - c).max() / np.abs(c).max()) for j, c in zip(which, ref_points))
            if ref_parameters:
                cov_rel = max(cov_rel, max(float(np.abs(a - b).max() / np.abs(b).max()) for a, b in zip(parameters, ref_parameters)))
        print(f"{n_images:>6} {problem.n_observations:>8} {solution.iterations:>5} {solved:11.2f} {total:13.2f} "
              f"{reference:10.2f} {covs:>8} {reference / total:6.1f} {agree:10.1e} {cov_rel:8.1e} {solution.reference_variance:7.3f}",
              flush=True)


def peak_memory_gb() -> float:
    """This process's peak resident memory (VmHWM: unlike ru_maxrss, not inherited across exec)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024**2
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def sparse_child(n_images: int, n_points: int) -> None:
    """One sparse size, in its own process; prints one JSON line."""
    problem, _ = sparse_bundle_testbed(n_images, n_points)
    bar = ProgressBar() if n_images >= 2000 else None
    start = time.perf_counter()
    solution = solve_bundle(problem, progress=bar)
    solved = time.perf_counter() - start
    points, parameters = solution.point_covariances(), solution.parameter_covariances()
    total = time.perf_counter() - start
    reduced = solution._covariances.reduced
    print(json.dumps({
        "images": n_images, "points": n_points, "observations": problem.n_observations, "iterations": solution.iterations,
        "solve": solved, "total": total, "peak_gb": peak_memory_gb(),
        "refvar": solution.reference_variance, "gtsam": not reduced.dense_s,
        "finite": bool(np.all(np.isfinite(points)) and all(np.all(np.isfinite(p)) for p in parameters)),
    }))


def sparse(args: argparse.Namespace) -> None:
    print("\nSparse strips (each point in 3-8 consecutive images): Schur route, reduced system by GTSAM, all covariances")
    print(f"{'images':>6} {'points':>7} {'obs':>8} {'iters':>5} {'solve s':>8} {'+all cov s':>10} {'us/obs':>7} "
          f"{'peak GB':>8} {'refvar':>7} {'solver':>6}")
    for n_images, n_points in SPARSE_SIZES:
        if n_images > args.sparse_max:
            break
        out = subprocess.run([sys.executable, __file__, "--child", str(n_images), str(n_points)],
                             capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        assert r["finite"]
        print(f"{r['images']:>6} {r['points']:>7} {r['observations']:>8} {r['iterations']:>5} {r['solve']:8.2f} "
              f"{r['total']:10.2f} {1e6 * r['total'] / r['observations']:7.1f} {r['peak_gb']:8.2f} {r['refvar']:7.3f} "
              f"{'gtsam' if r['gtsam'] else 'dense':>6}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--reference-max", type=int, default=100, help="largest image count for the reference route")
    parser.add_argument("--all-covariances-max", type=int, default=100,
                        help="largest image count for which the reference route computes every covariance")
    parser.add_argument("--sparse-max", type=int, default=2000, help="largest sparse image count (0: none)")
    parser.add_argument("--no-dense", action="store_true", help="only the sparse strips")
    parser.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        sparse_child(*args.child)
        return
    if not args.no_dense:
        dense(args)
    sparse(args)


if __name__ == "__main__":
    main()
