"""Bundle adjustment at scale: the Schur-complement route against today's per-observation route.

Dense blocks: 10, 100 and 1000 RPC images with 1000 tie points (each image sees each point with
probability 0.5: ~5,000 / 50,000 / 500,000 observations). `solve_bundle` (point-block Schur
complement, then *every* point and image covariance) is timed beside the reference route
(``method="factors"``: one GTSAM JacobianFactor per observation, gtsam.Marginals), which gets
every covariance up to `--all-covariances-max` images and one point's beyond, as it was
benchmarked before; both must give the same points and covariances. The Schur route's time is
the best of 3 runs up to 100 images (one run beyond), the reference's one run.

Sparse strips (`sparse_bundle_testbed`): images along a strip, each point in 3-8 consecutive
images, from 20 images x 2,000 points (~11k observations) to 2000 x 200,000 (~1.1M) by default
and 20,000 x 2,000,000 (~11M) on request (`--sizes`); each size runs in its own process so that
its peak memory (VmHWM) is its own. Problem generation is not timed. Each size is also solved by
the floor (:func:`floor_solve`: a minimal numpy Levenberg-Marquardt with the same schedule, same
sensor calls, scipy's sparse LU on the reduced camera system, no covariances) in the same
process, after a warm-up of both on a tiny block; their runs alternate and each keeps its fastest
(3 runs below 200k observations, else 2; each size's first run is printed as well, and the
scaling is fitted to the first runs too: only they pay in full for first touching memory); the
table prints the project's solve time over
the floor's (wall and this process's CPU time) and the least-squares slope of log(time with every
covariance) against log(observations): 1 is linear.

    python benchmarks/bench_bundle.py [--reference-max 100] [--sizes 20x2000,...] [--floor-max 2000]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.estimation.bundle.schur import blas_threads
from gtsam_mig.estimation.bundle.solve import INITIAL_DAMPING
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, sparse_bundle_testbed
from gtsam_mig.plumbing.progress import ProgressBar

SPARSE_SIZES = "20x2000,200x20000,500x50000,1000x100000,2000x200000"


def floor_solve(problem, max_iterations: int = 50, relative_tolerance: float = 1e-10, damping: float = INITIAL_DAMPING):
    """:func:`_floor_solve` on one BLAS thread, as solve_bundle runs: with the default two, its
    threads go on spinning after it returns and their CPU time lands on the project's next run
    (14.4 us/obs of CPU against 8.1 of wall at 20 x 2000 in an earlier README run)."""
    with blas_threads(0):
        return _floor_solve(problem, max_iterations, relative_tolerance, damping)


def _floor_solve(problem, max_iterations: int = 50, relative_tolerance: float = 1e-10, damping: float = INITIAL_DAMPING):
    """The floor: a minimal numpy Levenberg-Marquardt with solve_bundle's schedule (Marquardt's
    lambda diag(J'J) from solve_bundle's INITIAL_DAMPING, x10 on a rejected step, /10 on an accepted
    one, stop at a relative cost decrease below `relative_tolerance`, a last step whose cost rises by
    less than that taken), for one CRS and images of equal k with proper priors;
    points eliminated in closed form, the reduced camera system solved by scipy's sparse LU.
    Returns (points, parameters (N, k), iterations)."""
    images, frame, n, p = problem.images, problem.frame, len(problem.images), problem.n_points
    k, crs = images[0].n_parameters, images[0].crs
    order = np.argsort(problem.image_index, kind="stable")  # everything in image order
    pts, img = problem.point_index[order], problem.image_index[order]
    bounds = np.searchsorted(img, np.arange(n + 1))
    meas = problem.measurements[order]
    whiten = np.linalg.inv(np.linalg.cholesky(problem.measurement_covariances[order]))
    prior = np.array([np.linalg.cholesky(np.linalg.inv(im.parameter_covariance)).T for im in images])  # R'R = C^-1
    control = np.array(list(problem.control))
    control_root = np.array([np.linalg.cholesky(np.linalg.inv(c)).T for _, c in problem.control.values()])
    control_mean = np.array([m for m, _ in problem.control.values()])
    rows = (3 * pts[:, None, None] + np.arange(3)[None, :, None] + np.zeros((1, 1, k), dtype=int)).ravel()
    cols = (k * img[:, None, None] + np.arange(k)[None, None, :] + np.zeros((1, 3, 1), dtype=int)).ravel()

    def evaluate(x, c):
        ground = frame.to_crs(x, crs)[pts]
        jac = frame.jacobian_to_crs(x, crs)[pts]
        e, a, b = np.empty((len(pts), 2)), np.empty((len(pts), 2, k)), np.empty((len(pts), 2, 3))
        for i in range(n):
            lo, hi = bounds[i], bounds[i + 1]
            proj = images[i].project(ground[lo:hi], c[i])
            e[lo:hi], a[lo:hi], b[lo:hi] = proj.image - meas[lo:hi], proj.sensor_partials, proj.ground_partials
        e = np.einsum("mij,mj->mi", whiten, e)
        cost = np.sum(e**2) + np.sum(np.einsum("nij,nj->ni", prior, c) ** 2)
        cost += np.sum(np.einsum("cij,cj->ci", control_root, x[control] - control_mean) ** 2)
        return cost, e, whiten @ (b @ jac), whiten @ a

    def by(index, values, size):
        flat = values.reshape(len(values), -1)
        return np.stack([np.bincount(index, flat[:, t], size) for t in range(flat.shape[1])], 1).reshape((size,) + values.shape[1:])

    x, c = problem.initial_points.copy(), np.zeros((n, k))
    cost, e, wb, wa = evaluate(x, c)
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        bt = np.swapaxes(wb, 1, 2)
        h_pp = by(pts, bt @ wb, p)
        h_pp[control] += np.swapaxes(control_root, 1, 2) @ control_root
        h_cc = by(img, np.swapaxes(wa, 1, 2) @ wa, n) + np.swapaxes(prior, 1, 2) @ prior
        h_pc = bt @ wa
        g_p = by(pts, np.einsum("mji,mj->mi", wb, e), p)
        g_p[control] += np.einsum("cji,cj->ci", control_root, np.einsum("cij,cj->ci", control_root, x[control] - control_mean))
        g_c = by(img, np.einsum("mji,mj->mi", wa, e), n) + np.einsum("nji,nj->ni", prior, np.einsum("nij,nj->ni", prior, c))
        while True:
            hp = h_pp + damping * np.einsum("pi,ij->pij", np.diagonal(h_pp, axis1=1, axis2=2), np.eye(3))
            hc = h_cc + damping * np.einsum("ni,ij->nij", np.diagonal(h_cc, axis1=1, axis2=2), np.eye(k))
            l_inv = np.linalg.inv(np.linalg.cholesky(hp))
            t = l_inv[pts] @ h_pc
            z = scipy.sparse.csr_matrix((t.ravel(), (rows, cols)), shape=(3 * p, n * k))
            u = np.einsum("pij,pj->pi", l_inv, g_p)
            s = scipy.sparse.block_diag(list(hc), format="csc") - (z.T @ z).tocsc()
            dc = scipy.sparse.linalg.spsolve(s, -g_c.ravel() + z.T @ u.ravel())
            dx = -np.einsum("pji,pj->pi", l_inv, u + (z @ dc).reshape(-1, 3))
            new = evaluate(x + dx, c + dc.reshape(n, k))
            if new[0] <= cost * (1 + 1e-12) or new[0] - cost <= relative_tolerance * cost or damping > 1e12:
                break
            damping *= 10.0
        if new[0] > cost * (1 + 1e-12) and new[0] - cost > relative_tolerance * cost:
            break
        decrease = (cost - new[0]) / cost
        x, c = x + dx, c + dc.reshape(n, k)
        cost, e, wb, wa = new
        damping = max(damping / 10.0, 1e-12)
        if decrease < relative_tolerance:  # (a rise within the cost's rounding noise too: taken, as solve_bundle does)
            break
    return x, c, iterations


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


def sparse_child(n_images: int, n_points: int, floor: bool) -> None:
    """One sparse size, in its own process; prints one JSON line. Peak memory is read after the
    project's first run, before the floor's (so that it is the project's own)."""
    warm, _ = sparse_bundle_testbed(12, 200, n_control=3)  # imports, PROJ transformers, thread pools: not timed
    solve_bundle(warm).point_covariances()
    floor_solve(warm)
    problem, _ = sparse_bundle_testbed(n_images, n_points)
    bar = ProgressBar() if n_images >= 2000 else None
    # the machine is shared: the project's and the floor's runs alternate, and each keeps its fastest
    # (3 runs each below 200k observations, then 2). The first run is kept too: on this VM, memory
    # the process first touches costs ~1-2 s per GB of system time, pages it freed and takes back
    # far less (2 GB allocated three times in one process: 1.9, 1.1 and 0.13 s), so a later run is
    # warmer; every size is compared both ways
    repeats = 3 if problem.n_observations < 200_000 else 2
    best = first = floor_best = peak = None
    for _ in range(repeats):
        solution = points = parameters = None  # the last run's memory is free before the next (11M: ~9 GB)
        start, cpu = time.perf_counter(), time.process_time()
        solution = solve_bundle(problem, progress=bar)
        solved, solved_cpu = time.perf_counter() - start, time.process_time() - cpu
        points, parameters = solution.point_covariances(), solution.parameter_covariances()
        total, total_cpu = time.perf_counter() - start, time.process_time() - cpu
        first = (total, total_cpu) if first is None else first
        if best is None or total < best[2]:
            best = (solved, solved_cpu, total, total_cpu)
        peak = peak_memory_gb() if peak is None else peak  # the project's own (the floor below may need more)
        if floor:
            start, cpu = time.perf_counter(), time.process_time()
            floor_points, _, floor_iterations = floor_solve(problem)
            run = (time.perf_counter() - start, time.process_time() - cpu)
            if floor_best is None or run[0] < floor_best[0]:
                floor_best = run
    solved, solved_cpu, total, total_cpu = best
    reduced = solution._covariances.reduced
    finite = bool(np.all(np.isfinite(points)) and all(np.all(np.isfinite(p)) for p in parameters))
    floor_time, floor_cpu, floor_dx = float("nan"), float("nan"), float("nan")
    if floor:
        floor_time, floor_cpu = floor_best
        floor_dx = float(np.abs(floor_points - solution.points).max())
    else:
        floor_iterations = 0
    route = "dense" if reduced.dense_s else "banded" if reduced.banded is not None else "gtsam"
    print(json.dumps({
        "images": n_images, "points": n_points, "observations": problem.n_observations, "iterations": solution.iterations,
        "solve": solved, "total": total, "solve_cpu": solved_cpu, "total_cpu": total_cpu, "first": first[0],
        "first_cpu": first[1], "floor_cpu": floor_cpu, "peak_gb": peak, "refvar": solution.reference_variance, "route": route,
        "finite": finite, "floor": floor_time, "floor_dx": floor_dx, "floor_iterations": floor_iterations,
    }))


def sparse(args: argparse.Namespace) -> None:
    print("\nSparse strips (each point in 3-8 consecutive images): Schur route with every covariance, and the floor;")
    print("wall seconds, and in brackets this process's CPU seconds (the machine is shared: CPU time is what load distorts least)")
    print("(best of 3 runs below 200k observations, else of 2; 'first run' is each size's first, cold run)")
    print(f"{'images':>6} {'points':>8} {'obs':>9} {'iters':>5} {'solve s':>16} {'+all cov s':>16} {'us/obs':>11} "
          f"{'first run s':>16} {'peak GB':>7} {'floor s':>16} {'/floor':>11} {'|dX| m':>7} {'refvar':>6} {'route':>6}")
    sizes = [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",") if size]
    results = []
    for n_images, n_points in sizes:
        floor = n_images <= args.floor_max
        out = subprocess.run([sys.executable, __file__, "--child", str(n_images), str(n_points), str(int(floor))],
                             capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        assert r["finite"] and (not floor or r["floor_iterations"] == r["iterations"])
        results.append(r)
        print(f"{r['images']:>6} {r['points']:>8} {r['observations']:>9} {r['iterations']:>5} "
              f"{r['solve']:7.2f} ({r['solve_cpu']:6.2f}) {r['total']:7.2f} ({r['total_cpu']:6.2f}) "
              f"{1e6 * r['total'] / r['observations']:5.1f} ({1e6 * r['total_cpu'] / r['observations']:4.1f}) "
              f"{r['first']:7.2f} ({r['first_cpu']:6.2f}) "
              f"{r['peak_gb']:7.2f} {r['floor']:7.2f} ({r['floor_cpu']:6.2f}) "
              f"{r['solve'] / r['floor']:4.2f} ({r['solve_cpu'] / r['floor_cpu']:4.2f}) {r['floor_dx']:7.1e} "
              f"{r['refvar']:6.3f} {r['route']:>6}", flush=True)
    if len(sizes) > 1:
        observations = np.array([r["observations"] for r in results])
        for name, key in (("wall", "total"), ("CPU", "total_cpu"), ("first-run wall", "first"), ("first-run CPU", "first_cpu")):
            times = np.array([r[key] for r in results])
            per = times / observations
            slope = np.polyfit(np.log(observations), np.log(times), 1)[0]
            print(f"{name} time with every covariance ~ observations^{slope:.3f} (least squares over {len(sizes)} sizes); "
                  f"per observation {per.min() * 1e6:.1f}-{per.max() * 1e6:.1f} us, max/min {per.max() / per.min():.2f}, "
                  f"each within {100 * np.abs(per / np.median(per) - 1).max():.0f}% of the median")
        # the sizes may need different numbers of LM iterations (the stopping test's); per iteration:
        iteration_solves = np.array([r["solve"] / r["iterations"] for r in results])
        per = iteration_solves / observations
        slope = np.polyfit(np.log(observations), np.log(iteration_solves), 1)[0]
        print(f"wall solve time per LM iteration ~ observations^{slope:.3f}; per observation per iteration "
              f"{per.min() * 1e6:.2f}-{per.max() * 1e6:.2f} us, each within "
              f"{100 * np.abs(per / np.median(per) - 1).max():.0f}% of the median")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--reference-max", type=int, default=100, help="largest image count for the reference route")
    parser.add_argument("--all-covariances-max", type=int, default=100,
                        help="largest image count for which the reference route computes every covariance")
    parser.add_argument("--sizes", default=SPARSE_SIZES, help="sparse strips, IMAGESxPOINTS,... ('' for none)")
    parser.add_argument("--floor-max", type=int, default=2000, help="largest sparse image count solved by the floor too")
    parser.add_argument("--no-dense", action="store_true", help="only the sparse strips")
    parser.add_argument("--child", nargs=3, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        sparse_child(args.child[0], args.child[1], bool(args.child[2]))
        return
    if not args.no_dense:
        dense(args)
    if args.sizes:
        sparse(args)


if __name__ == "__main__":
    main()
