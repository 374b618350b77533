"""What a Dask round trip costs: the numbers behind docs/distributed_bundle.md.

On an embedded LocalCluster of 2 worker processes, one run measures
  latency     an empty task submitted and its (tiny) result gathered, median of --repeats
  gather      fetching a computed array of --megabytes MB from a worker (a reduced-camera-
              system contribution coming back to the client)
  broadcast   scattering an array of --megabytes MB to both workers (the camera update)
Run:

    python benchmarks/bench_dask_overhead.py [--megabytes 12] [--repeats 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import distributed
import numpy as np

from gtsam_mig.plumbing.distributed import dask_client


def _empty() -> int:
    return 0


def _block(megabytes: float, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random(int(megabytes * 1e6 / 8))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--megabytes", type=float, default=12.0)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    with dask_client(workers=2) as client:
        client.submit(_empty, pure=False).result()  # warm up
        latency = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            client.submit(_empty, pure=False).result()
            latency.append(time.perf_counter() - started)
        transfer = []
        for k in range(max(3, args.repeats // 4)):
            future = client.submit(_block, args.megabytes, k, pure=False)
            distributed.wait(future)  # computed and held on its worker: time the gather alone
            started = time.perf_counter()
            future.result()
            transfer.append(time.perf_counter() - started)
        array = _block(args.megabytes, 99)
        broadcast = []
        for _ in range(max(3, args.repeats // 4)):
            started = time.perf_counter()
            client.scatter(array, broadcast=True)
            broadcast.append(time.perf_counter() - started)
    print(f"{'':<40}{'median s':>10}{'MB/s':>10}")
    print(f"{'empty task round trip':<40}{statistics.median(latency):>10.4f}{'':>10}")
    net = statistics.median(transfer)
    print(f"{f'gather a {args.megabytes:g} MB result':<40}{net:>10.4f}{args.megabytes / net:>10.0f}")
    print(f"{f'scatter {args.megabytes:g} MB to 2 workers':<40}{statistics.median(broadcast):>10.4f}"
          f"{2 * args.megabytes / statistics.median(broadcast):>10.0f}")


if __name__ == "__main__":
    main()
