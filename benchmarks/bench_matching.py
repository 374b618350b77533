"""RPC-guided candidate search: the resampled epipolar band against one disc per keypoint.

For every keypoint of image A the candidates in image B are the keypoints within the threshold of
its epipolar curve. `gtsam_mig.imagery.matching` resamples each curve every `threshold` pixels and
searches small balls along it (`_band_candidates`); the obvious alternative searches one disc
around the curve's middle, as large as the curve is long, and filters the pairs afterwards. Both
give the same candidates; the disc's work grows with the curve's length (the height range times
the stereo baseline), the band's only with the keypoints actually near the curve.

    python benchmarks/bench_matching.py [DIR]   # DIR with img_01.tif, img_02.tif; default the pair crops of tests/data

Prints, for three height ranges, both times (search and distance test, best of 3), their ratio
and whether the candidate sets agree.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from timing import best_time

from gtsam_mig.imagery.matching import _band_candidates, _distance_to_polyline, detect_features, epipolar_curves
from gtsam_mig.io.geotiff import open_geotiff

PAIR = Path(__file__).resolve().parent.parent / "tests" / "data" / "pleiades" / "pair"
THRESHOLD = 3.0


def disc_candidates(curves: np.ndarray, keypoints: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    centre = 0.5 * (curves[:, 0] + curves[:, -1])
    radius = np.max(np.linalg.norm(curves - centre[:, None, :], axis=2), axis=1) + threshold
    near = cKDTree(keypoints).query_ball_point(centre, radius)
    ia = np.repeat(np.arange(len(near)), [len(v) for v in near])
    ib = np.fromiter((j for v in near for j in v), dtype=np.intp, count=len(ia))
    return ia, ib


def within(curves, keypoints, ia, ib, threshold) -> set[tuple[int, int]]:
    keep = _distance_to_polyline(keypoints[ib], curves[ia]) < threshold
    return set(zip(ia[keep].tolist(), ib[keep].tolist()))


def main() -> None:
    import sys
    import warnings

    warnings.simplefilter("ignore")  # RPC validity: the widest range leaves the RPC's height box
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else PAIR
    a, b = (open_geotiff(folder / f"img_0{k}.tif") for k in (1, 2))
    fa, fb = detect_features(a), detect_features(b)
    print(f"{len(fa)} x {len(fb)} keypoints, threshold {THRESHOLD} px")
    print(f"{'heights (m)':>14} {'curve (px)':>10} {'band (s)':>9} {'disc (s)':>9} {'ratio':>6} {'same':>5}")
    for heights in ((2200.0, 2450.0), (1800.0, 2800.0), (0.0, 3000.0)):
        curves = epipolar_curves(a.rpc, b.rpc, fa.keypoints, heights)
        length = float(np.median(np.linalg.norm(curves[:, -1] - curves[:, 0], axis=1)))
        band_time, band = best_time(lambda: within(curves, fb.keypoints, *_band_candidates(curves, fb.keypoints, THRESHOLD), THRESHOLD))
        disc_time, disc = best_time(lambda: within(curves, fb.keypoints, *disc_candidates(curves, fb.keypoints, THRESHOLD), THRESHOLD))
        same = band == disc
        print(f"{heights[0]:6.0f}-{heights[1]:<6.0f} {length:10.0f} {band_time:9.3f} {disc_time:9.3f} "
              f"{disc_time / band_time:6.1f} {str(same):>5}")


if __name__ == "__main__":
    main()
