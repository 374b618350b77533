"""Convergence angles: the angle between two images' rays at a point they both see.

The ray of image i through point X is the direction along which its image coordinates do not
change: the null space of the ground partials B_i = dg_i/dX (2 x 3), d_i = b_i1 x b_i2 (the cross
product of B's rows; any sensor model has it, no image-to-ground needed). The convergence
angle of images i and k at X is the angle between the lines, arccos |d_i . d_k| / (|d_i| |d_k|),
in 0..90 degrees: small angles make poor heights (the height error grows as 1 / tan of it), which
is why a triplet of nearly parallel views has a large LE90. Per image pair the median over the
points both see; per point the median over the pairs of images that see it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing.validation import finite_array


@dataclass(frozen=True)
class ConvergenceAngles:
    """Convergence angles of a block (module docstring).

    Attributes
    ----------
    pairs : (Q, 2) int
        Image pairs (i < k) that share at least one point.
    pair_points : (Q,) int
        Points each pair shares.
    pair_median_deg : (Q,)
        Median convergence angle of each pair over its shared points.
    point_median_deg : (P,)
        Median over the pairs of images that see the point (NaN with fewer than two views).
    """

    pairs: NDArray[np.intp]
    pair_points: NDArray[np.intp]
    pair_median_deg: NDArray[np.float64]
    point_median_deg: NDArray[np.float64]

    def image_median_deg(self, n_images: int) -> NDArray[np.float64]:
        """Per image, the median of its pairs' medians (NaN for an image in no pair)."""
        out = np.full(n_images, np.nan)
        for i in range(n_images):
            mine = np.any(self.pairs == i, axis=1)
            if mine.any():
                out[i] = float(np.median(self.pair_median_deg[mine]))
        return out


def ray_directions(ground_partials: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit ray directions (m, 3) of (m, 2, 3) ground partials: the rows' cross product."""
    b = finite_array(ground_partials, (None, 2, 3), "ground partials")
    d = np.cross(b[:, 0], b[:, 1])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def convergence_angles(
    ground_partials: NDArray[np.float64], point_index: NDArray[np.intp], image_index: NDArray[np.intp], n_points: int
) -> ConvergenceAngles:
    """Convergence angles of observations (B of each, in one common ground frame) of `n_points` points.

    Every point's observations are paired two by two (an image seen twice at one point is not
    a case: a bundle refuses repeated observations).
    """
    directions = ray_directions(ground_partials)
    order = np.lexsort((image_index, point_index))
    point_sorted = point_index[order]
    starts = np.searchsorted(point_sorted, np.arange(n_points + 1))
    pair_angles: dict[tuple[int, int], list[float]] = {}
    point_median = np.full(n_points, np.nan)
    for j in range(n_points):
        rows = order[starts[j] : starts[j + 1]]
        if len(rows) < 2:
            continue
        first, second = np.triu_indices(len(rows), 1)
        cosine = np.abs(np.sum(directions[rows[first]] * directions[rows[second]], axis=1))
        angles = np.degrees(np.arccos(np.clip(cosine, 0.0, 1.0)))
        point_median[j] = float(np.median(angles))
        for a, b, angle in zip(image_index[rows[first]], image_index[rows[second]], angles):
            pair_angles.setdefault((int(min(a, b)), int(max(a, b))), []).append(float(angle))
    keys = sorted(pair_angles)
    return ConvergenceAngles(
        np.array(keys, dtype=np.intp).reshape(-1, 2),
        np.array([len(pair_angles[k]) for k in keys], dtype=np.intp),
        np.array([float(np.median(pair_angles[k])) for k in keys]),
        point_median,
    )
