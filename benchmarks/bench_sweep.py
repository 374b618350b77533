"""The Hourglass start of batch geopositioning: hourglass.sweep_many, numpy against compiled.

N simulated bundles of 5 rays each (satellites 600 km up, off-nadir up to 30 deg, any azimuth;
each ray misses its ground point by ~0.3 m; the rays given at +/- 500 m around the ground, as
batch geopositioning gives them). One run measures

  numpy      sweep_many's numpy body (GTSAM_MIG_NUMBA=0)
  compiled   hourglass_compiled.sweep_many_compiled (numba), after its compilation
  scalar     hourglass.sweep on the bundles each route leaves (done False), as batch.py does

and the compilation itself, in a fresh process with an empty numba cache and again from the
cache. Times are the best of --repeats. Run:

    python benchmarks/bench_sweep.py [--bundles 100000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from timing import best_time

from gtsam_mig.estimation.hourglass import sweep, sweep_many
from gtsam_mig.estimation.hourglass_compiled import sweep_many_compiled
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import GeometryError

_FIRST_CALL = """
import time
import numpy as np
start = time.perf_counter()
from gtsam_mig.estimation.hourglass_compiled import sweep_many_compiled
rays = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
sweep_many_compiled(rays + [0, 0, 500] + 0.1 * rays, rays - [0, 0, 500], np.array([0, 4]))
print(time.perf_counter() - start)
"""


def satellite_bundles(rng: np.random.Generator, n_bundles: int, n_rays: int, pointing_m: float = 0.3):
    """(upper, lower, starts) of `n_bundles` bundles of `n_rays` simulated satellite rays."""
    shape = (n_bundles, n_rays)
    ground = rng.normal(0.0, [100.0, 100.0, 30.0], (n_bundles, 1, 3))
    off_nadir, azimuth = np.radians(rng.uniform(0.0, 30.0, shape)), rng.uniform(0.0, 2 * np.pi, shape)
    direction = np.stack(
        [np.sin(off_nadir) * np.cos(azimuth), np.sin(off_nadir) * np.sin(azimuth), np.cos(off_nadir)], axis=-1
    )
    through = ground + rng.normal(0.0, pointing_m, shape + (3,))
    direction = ground + 600e3 * direction - through
    upper = through + (500.0 - through[..., 2:]) / direction[..., 2:] * direction
    lower = through + (-500.0 - through[..., 2:]) / direction[..., 2:] * direction
    return upper.reshape(-1, 3), lower.reshape(-1, 3), np.arange(n_bundles + 1) * n_rays


def scalar_fallback(upper, lower, starts, done) -> int:
    """hourglass.sweep on each bundle not done, as batch.py does; the number it settles."""
    settled = 0
    for k in np.nonzero(~done)[0]:
        try:
            sweep(upper[starts[k]:starts[k + 1]], lower[starts[k]:starts[k + 1]])
            settled += 1
        except GeometryError:
            pass
    return settled


def first_call_seconds(cache_dir: str) -> float:
    """Import and first call of the compiled sweep in a fresh process using `cache_dir`."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundles", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if not compiled.available():
        sys.exit("numba is not installed: pip install gtsam-mig[fast]")

    upper, lower, starts = satellite_bundles(np.random.default_rng(0), args.bundles, 5)
    with tempfile.TemporaryDirectory() as cache:
        compile_s, cached_s = first_call_seconds(cache), first_call_seconds(cache)
    sweep_many_compiled(upper[:10], lower[:10], starts[:3])  # compile (or load) in this process

    os.environ["GTSAM_MIG_NUMBA"] = "0"
    numpy_s, (numpy_points, numpy_done) = best_time(lambda: sweep_many(upper, lower, starts), args.repeats)
    del os.environ["GTSAM_MIG_NUMBA"]
    compiled_s, (points, done) = best_time(lambda: sweep_many_compiled(upper, lower, starts), args.repeats)
    both = done & numpy_done
    difference = np.abs(points[both] - numpy_points[both]).max()

    start = time.perf_counter()
    numpy_settled = scalar_fallback(upper, lower, starts, numpy_done)
    numpy_fallback_s = time.perf_counter() - start
    start = time.perf_counter()
    compiled_settled = scalar_fallback(upper, lower, starts, done)
    compiled_fallback_s = time.perf_counter() - start

    print(f"{args.bundles} bundles x 5 rays (simulated satellite geometry); best of {args.repeats}\n")
    print(f"{'':<30}{'seconds':>9}{'ratio':>8}{'done':>9}{'left':>7}{'scalar s':>10}")
    print(f"{'sweep_many, numpy':<30}{numpy_s:>9.3f}{1.0:>8.2f}{numpy_done.sum():>9}{(~numpy_done).sum():>7}"
          f"{numpy_fallback_s:>10.3f}")
    print(f"{'sweep_many_compiled':<30}{compiled_s:>9.3f}{compiled_s / numpy_s:>8.3f}{done.sum():>9}{(~done).sum():>7}"
          f"{compiled_fallback_s:>10.3f}")
    print(f"\nnumpy / compiled: {numpy_s / compiled_s:.1f}x; largest point difference where both are done "
          f"{difference:.1e} m; done by numpy only {np.sum(numpy_done & ~done)}, by compiled only "
          f"{np.sum(done & ~numpy_done)}")
    print(f"scalar sweep settles {numpy_settled} / {compiled_settled} of the bundles each route leaves")
    print(f"compilation: first call {compile_s:.2f} s with an empty numba cache, {cached_s:.2f} s from the cache "
          f"(fresh processes, import included)")


if __name__ == "__main__":
    main()
