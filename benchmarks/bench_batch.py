"""Batch geopositioning: N ground points x 5 RPC images, against its own RPC evaluations replayed alone.

The block is simulated (:func:`gtsam_mig.experiments.synthetic.rpc_block`: RPC00B fits of five
WorldView-1-like pushbroom images, ERR_BIAS 1 m as sensor parameters, ERR_RAND 0.3 m plus
0.3 px matching noise). For the compiled loops (numba, the ``fast`` extra) and the numpy forms
(``GTSAM_MIG_NUMBA=0``) in turn, one run measures

  batch        geoposition_many(): start, iteration, covariances, CE90/LE90, snooping statistics
               (a run with nothing wrapped, the fastest of --repeats);
  RPC evals    the RPC evaluations with partials (``RPCModel.project``: ground-to-image and its
               2x3 ground partials) that the batch makes, recorded in one more run of the same
               batch and replayed alone, call by call with the same arrays, after each timed
               batch run (the fastest of --repeats replays): the Newton steps of the start's
               image-to-ground and the iteration's linearisations, without the bookkeeping
               around them;
  evals/obs    how many RPC evaluations each observation (point x image) needed: in the start
               (image-to-ground) and in the iteration;
  paired       each timed batch run divided by the replay timed right after it, and their median
               (both see the same load: the spread says how far one ratio is to be trusted);

then

  records      allocating the batch's returned records (points and observations) and writing one
               number into every page of them, as the batch does (normal pages): what any design
               that returns these records spends at least (the fastest of --repeats);
  per point    geoposition() (GTSAM) on the first --baseline points (rows grouped by point once,
               so only the calls are timed), extrapolated to N;
  phases       (--phases) the CPU time of the batch's steps, in the recording run;
  dask         (--dask) the batch on an embedded LocalCluster of 1 and of 2 worker processes.

Each time is taken as wall seconds and as CPU seconds of this process (everything here runs on
one thread; on a shared machine other processes' load inflates wall time, unevenly, and CPU time
much less). Every ratio printed says what it divides by: "batch / RPC evals" is the batch's time
divided by the replayed evaluations' time (in CPU seconds, and in wall seconds), "per point /
fastest batch" the extrapolated per-point CPU time divided by the faster batch's. The one-time
compilation (or loading from numba's cache) of the compiled loops is timed separately. Run:

    python benchmarks/bench_batch.py [--points 100000] [--repeats 3] [--chunk-size 20000] [--phases] [--dask]

(the default, 10^5 points, runs in well under a minute on a quiet machine; ``--points 1000000``
is the million-point block of the README).
"""

from __future__ import annotations

import argparse
import os
import resource
import time
import warnings
from contextlib import contextmanager, nullcontext
from functools import partial

import numpy as np

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.estimation.batch import chunk as chunk_module
from gtsam_mig.estimation.batch import solve as solve_module
from gtsam_mig.estimation.batch.results import OBSERVATION_DTYPE, POINT_DTYPE
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.experiments.synthetic import rpc_block
from gtsam_mig.geodesy import frames as frames_module
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.progress import ProgressBar
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.rpc import RPCModel


class TimedSensor(SensorModel):
    """A sensor model that adds the CPU time of its calls to a shared clock (seconds by kind:
    "ground-to-image", "image-to-ground"); used only in the recording run (--phases)."""

    def __init__(self, model: SensorModel, clock: dict[str, float]):
        self.model, self.clock, self.crs = model, clock, model.crs

    n_parameters = property(lambda self: self.model.n_parameters)
    parameter_covariance = property(lambda self: self.model.parameter_covariance)
    reference_height = property(lambda self: self.model.reference_height)

    def _timed(self, kind, function, *args):
        start = time.process_time()
        try:
            return function(*args)
        finally:
            self.clock[kind] = self.clock.get(kind, 0.0) + time.process_time() - start

    def project(self, ground, parameters=None):
        return self._timed("ground-to-image", self.model.project, ground, parameters)

    def image_to_ground(self, image, height, parameters=None):
        return self._timed("image-to-ground", self.model.image_to_ground, image, height, parameters)

    def image_to_ground_many(self, images, height):
        return self._timed("image-to-ground", self.model.image_to_ground_many, images, height)

    def image_to_ground_many_with_partials(self, images, height):
        return self._timed("image-to-ground", self.model.image_to_ground_many_with_partials, images, height)


@contextmanager
def recorded_evaluations(rpcs: list[RPCModel], calls: list[tuple[RPCModel, np.ndarray, str]]):
    """Record every ``RPCModel.project`` call of `rpcs` (the model, a copy of its ground points,
    and whether it came from image-to-ground, "start", or else, "iteration") into `calls`.

    The wrappers are instance attributes, so they catch the calls image-to-ground makes through
    ``self.project`` as well as those of the biased models around the RPCs.
    """
    phase = ["iteration"]
    starts = ("image_to_ground_many", "image_to_ground_many_with_partials")
    for rpc in rpcs:
        project = rpc.project

        def recording(ground, parameters=None, _rpc=rpc, _project=project):
            calls.append((_rpc, np.array(ground, dtype=float), phase[0]))
            return _project(ground, parameters)

        def in_start(function):
            def wrapper(*args, **kwargs):
                before, phase[0] = phase[0], "start"
                try:
                    return function(*args, **kwargs)
                finally:
                    phase[0] = before
            return wrapper

        rpc.project = recording
        for name in starts:
            if hasattr(rpc, name):  # (either may be absent: the script also runs on earlier versions)
                setattr(rpc, name, in_start(getattr(rpc, name)))
    try:
        yield
    finally:
        for rpc in rpcs:
            for name in ("project", *starts):
                if name in vars(rpc):
                    delattr(rpc, name)


def seconds_of(function) -> tuple[float, float, object]:
    """(wall seconds, CPU seconds of this process, result) of `function`()."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def replay(calls: list[tuple[RPCModel, np.ndarray, str]]) -> None:
    """The recorded RPC evaluations, replayed alone, call by call."""
    for rpc, ground, _ in calls:
        rpc.project(ground)


#: What --phases times, by wrapping these functions of gtsam_mig.estimation.batch's modules: (label, owner, name);
#: indented rows are part of the row above them.
PHASES = [
    ("input checks", chunk_module._ChunkSolver, "check_inputs"),
    ("start: rays and their intersections", chunk_module._ChunkSolver, "initial_points"),
    ("  rays' least-squares intersections", chunk_module.kernels, "ray_starts"),  # compiled: with the start's frames
    ("  rays' least-squares intersections", chunk_module, "_ray_intersections"),
    ("Gauss-Newton iteration", chunk_module._ChunkSolver, "iterate"),
    ("covariances and statistics", chunk_module._ChunkSolver, "finish"),
    ("chunking and results", solve_module, "chunks"),
    ("chunking and results", solve_module, "assemble"),
    ("pyproj conversions (within the rows above)", frames_module, "_apply"),
]


@contextmanager
def timed_phases(seconds: dict[str, float]):
    """Wrap the :data:`PHASES` functions so that their CPU times add up in `seconds`."""
    originals = []
    for label, owner, name in PHASES:
        function = getattr(owner, name)
        originals.append((owner, name, function))

        def wrapper(*args, _function=function, _label=label, **kwargs):
            started = time.process_time()
            try:
                return _function(*args, **kwargs)
            finally:
                seconds[_label] = seconds.get(_label, 0.0) + time.process_time() - started

        setattr(owner, name, wrapper)
    try:
        yield
    finally:
        for owner, name, function in originals:
            setattr(owner, name, function)


def per_point_seconds(batch: BatchObservations, count: int) -> tuple[float, float]:
    """Mean wall and CPU time of geoposition() over the first `count` points of the block (their
    rows found once, by one stable argsort, outside the timed loop)."""
    order = np.argsort(batch.point_index, kind="stable")
    bounds = np.searchsorted(batch.point_index[order], np.arange(count + 1))
    bundles = [[ImageObservation(batch.sensors[batch.image_index[r]], batch.measurements[r],
                                 batch.measurement_covariances[r]) for r in order[bounds[k]:bounds[k + 1]]]
               for k in range(count)]
    wall, cpu, _ = seconds_of(lambda: [geoposition(bundle) for bundle in bundles])
    return wall / count, cpu / count


def records_seconds(n_points: int, n_rows: int) -> tuple[float, float]:
    """Wall and CPU seconds of allocating `n_points` point records and `n_rows` observation records
    and writing one field of each (every page of them: on this VM the first touch of fresh memory
    costs ~0.3-0.4 s per GB), with the normal pages the batch asks for."""
    def allocate() -> None:
        with solve_module._normal_pages():
            points, rows = np.zeros(n_points, POINT_DTYPE), np.zeros(n_rows, OBSERVATION_DTYPE)
            points["n_images"], rows["image"] = 1, 1

    return seconds_of(allocate)[:2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=100_000, help="ground points (default 100000; the README's "
                        "million-point block is --points 1000000)")
    parser.add_argument("--images", type=int, default=5)
    parser.add_argument("--chunk-size", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each batch and of each replay; the fastest "
                        "counts (default 3)")
    parser.add_argument("--baseline", type=int, default=200, help="points run through geoposition() (default 200)")
    parser.add_argument("--dask", action="store_true", help="also run on 1 and 2 Dask worker processes")
    parser.add_argument("--dask-points", type=int, default=200_000)
    parser.add_argument("--numpy-only", action="store_true", help="skip the compiled loops even where numba is installed")
    parser.add_argument("--phases", action="store_true", help="also time the batch's phases (start, iteration, ...)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")

    started = time.perf_counter()
    batch, _ = rpc_block(args.points, args.images, seed=1)
    observations = len(batch)
    print(f"block: {args.points} points x {args.images} images ({observations} observations), "
          f"simulated in {time.perf_counter() - started:.1f} s; load average {os.getloadavg()[0]:.2f} at the start")
    clock: dict[str, float] = {}
    timed = BatchObservations([TimedSensor(s, clock) for s in batch.sensors], batch.point_index, batch.image_index,
                              batch.measurements, batch.measurement_covariances)
    rpcs = [s.rpc for s in batch.sensors]
    routes = ["compiled", "numpy"] if compiled.available() and not args.numpy_only else ["numpy"]
    if "compiled" in routes:
        started = time.perf_counter()
        geoposition_many(rpc_block(50, args.images, seed=3)[0])  # compiles the loops, or loads them from the cache
        print(f"compiled loops (numba {compiled.numba.__version__}) ready in {time.perf_counter() - started:.1f} s")
    rows, first, phases = [], None, {}
    paired: dict[str, np.ndarray] = {}
    with compiled.setting_kept():  # the Dask workers below inherit the caller's choice
        for route in routes:
            os.environ["GTSAM_MIG_NUMBA"] = "1" if route == "compiled" else "0"
            # The batch once recording its RPC evaluations (and, with --phases, timing its phases); then
            # the batch and the replay of its evaluations in turn, so that both see the same load.
            calls: list = []
            clock.clear()
            with recorded_evaluations(rpcs, calls), (timed_phases(phases) if args.phases and route == routes[0]
                                                     else nullcontext()):
                recording_cpu = seconds_of(lambda: geoposition_many(timed, chunk_size=args.chunk_size))[1]
            batch_times, replay_times = [], []
            for _ in range(args.repeats):
                *times, result = seconds_of(lambda: geoposition_many(batch, chunk_size=args.chunk_size,
                                                                     progress=ProgressBar()))
                batch_times.append(times)
                replay_times.append(seconds_of(partial(replay, calls))[:2])
            # (wall, CPU), each the fastest
            seconds, replayed = np.min(batch_times, axis=0), np.min(replay_times, axis=0)
            paired[route] = np.array(batch_times)[:, 1] / np.array(replay_times)[:, 1]  # each run / the replay after it
            counts = {phase: sum(len(g) for _, g, p in calls if p == phase) / observations
                      for phase in ("start", "iteration")}
            del calls
            rows.append((route, seconds, replayed, counts, result.summary()))
            if phases and route == routes[0]:
                sensor_clock, total = dict(clock), recording_cpu
            if first is None:
                first = result.points
            else:  # the routes' results, compared
                moved = np.abs(result.points["point_ecef"] - first["point_ecef"]).max()
                scale = np.abs(first["covariance_enu"]).max(axis=(1, 2), keepdims=True)
                relative = (np.abs(result.points["covariance_enu"] - first["covariance_enu"]) / scale).max()
                print(f"\n{route} vs {routes[0]}: points within {moved:.1e} m, "
                      f"covariances within {relative:.1e} relative")
            del result
    per_point = per_point_seconds(batch, args.baseline)
    records = np.min([records_seconds(args.points, observations) for _ in range(args.repeats)], axis=0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    fastest = min(seconds[1] for _, seconds, _, _, _ in rows)  # CPU s
    print(f"\n{args.points} points x {args.images} images. 'RPC evals': the batch's RPC evaluations with partials "
          f"replayed alone; 'batch / RPC evals': the batch's time divided by theirs, in CPU seconds of this process "
          f"(what the ratio is taken in: a shared machine's load inflates wall time) and in wall seconds; "
          f"'evals/obs': evaluations per observation (point x image) in the start's image-to-ground and in the "
          f"iteration. Each time is the fastest of {args.repeats}.")
    print(f"{'':<26}{'batch':>16}{'RPC evals':>16}{'batch / RPC evals':>20}{'evals/obs':>18}")
    print(f"{'':<26}{'wall s':>8}{'CPU s':>8}{'wall s':>8}{'CPU s':>8}{'CPU':>10}{'wall':>10}{'start':>9}{'iteration':>10}")
    for route, seconds, replayed, counts, _ in rows:
        print(f"{'batch, ' + route + ' loops':<26}{seconds[0]:>8.2f}{seconds[1]:>8.2f}{replayed[0]:>8.2f}{replayed[1]:>8.2f}"
              f"{seconds[1] / replayed[1]:>10.2f}{seconds[0] / replayed[0]:>10.2f}{counts['start']:>9.2f}"
              f"{counts['iteration']:>10.2f}")
    for route, ratios in paired.items():
        print(f"batch, {route} loops, each run / the replay right after it (CPU): "
              f"{' '.join(f'{r:.2f}' for r in ratios)}; median {np.median(ratios):.2f}")
    evals = min(replayed[1] for _, _, replayed, _, _ in rows)
    print(f"result records alone (allocated, every page written once): {records[0]:.3f} s wall, "
          f"{records[1]:.3f} CPU s, {records[1] / evals:.2f}x the faster route's RPC evals (CPU)")
    print(f"per point, geoposition() x N: {per_point[0] * args.points:.1f} s wall, {per_point[1] * args.points:.1f} "
          f"CPU s (the first {args.baseline} points extrapolated); per point / fastest batch, CPU s: "
          f"{per_point[1] * args.points / fastest:.1f}x")
    if phases:
        print(f"\nwhere the {routes[0]} batch's time went (--phases: CPU s of the recording run, {total:.2f} s in all "
              f"with the wrappers' own time, and percentages of that; indented rows are part of the row above):")
        within = {"start: rays and their intersections": "image-to-ground", "Gauss-Newton iteration": "ground-to-image"}
        for label in dict.fromkeys(label for label, _, _ in PHASES):
            print(f"  {label:<46}{phases.get(label, 0.0):>8.2f} s{100 * phases.get(label, 0.0) / total:>7.1f}%")
            if label in within:
                value = sensor_clock.get(within[label], 0.0)
                print(f"  {'  in sensor calls, ' + within[label]:<46}{value:>8.2f} s{100 * value / total:>7.1f}%")
    summary = rows[0][4]
    print(f"points per CPU s: batch {args.points / fastest:,.0f}, per point {1 / per_point[1]:,.0f}; peak RSS {peak:.2f} GB; "
          f"status {summary['status']}, converged {summary['converged']}, median CE90 {summary['median_ce90']:.3f} m; "
          f"load average {os.getloadavg()[0]:.2f} at the end")

    if args.dask:
        from gtsam_mig.plumbing.distributed import dask_client

        part, _ = rpc_block(args.dask_points, args.images, seed=2)
        reference = geoposition_many(part, chunk_size=args.chunk_size)
        print(f"\nDask, {args.dask_points} points (cluster start-up excluded):")
        print(f"{'workers':>8}{'seconds':>10}{'points/s':>12}{'identical':>11}")
        for workers in (1, 2):
            with dask_client(workers=workers) as client:
                geoposition_many(rpc_block(2 * workers, args.images)[0], client=client)  # warm the workers up
                started = time.perf_counter()
                out = geoposition_many(part, chunk_size=args.chunk_size, client=client)
                seconds = time.perf_counter() - started
            same = all(np.array_equal(out.points[n], reference.points[n]) for n in out.points.dtype.names)
            print(f"{workers:>8}{seconds:>10.2f}{args.dask_points / seconds:>12,.0f}{same!s:>11}")


if __name__ == "__main__":
    main()
