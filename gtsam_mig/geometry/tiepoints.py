"""Tie points: image measurements of ground points across a stack of images.

:class:`TiePoints` is what matching produces, what the tie-point file holds
(:mod:`gtsam_mig.io.tiepoints` reads and writes it) and what batch geopositioning and the bundle
pipeline take. Pixels are (col, row) = (sample, line), **0-based with (0, 0) the centre of the
first pixel** (GDAL's RPC convention and the package's), the sensor models' measurement order.
A (point, image) pair may appear once; points seen in one image only are kept (the estimators
decide what to do with them) and counted in :attr:`TiePoints.views`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.validation import finite_array


@dataclass(frozen=True)
class TiePoints:
    """Measurements of ground points in images.

    Attributes
    ----------
    point_ids, image_ids : list of str
        The distinct points and images, in order of first appearance.
    point_index, image_index : (M,) int
        Each measurement's point and image (indices into the lists above).
    pixels : (M, 2)
        (col, row) = (sample, line), 0-based pixel centres.
    sigmas : (M, 2)
        Standard deviations in pixels; NaN where the file gives none.
    """

    point_ids: list[str]
    image_ids: list[str]
    point_index: NDArray[np.intp]
    image_index: NDArray[np.intp]
    pixels: NDArray[np.float64]
    sigmas: NDArray[np.float64]

    def __post_init__(self) -> None:
        m = len(self.point_index)
        if self.image_index.shape != (m,) or self.pixels.shape != (m, 2) or self.sigmas.shape != (m, 2):
            raise InputError("tie point arrays must all have one row per measurement")
        pairs = np.column_stack([self.point_index, self.image_index])
        if m and len(np.unique(pairs, axis=0)) != m:
            _, first, counts = np.unique(pairs, axis=0, return_index=True, return_counts=True)
            row = int(first[np.argmax(counts > 1)])
            raise InputError(
                f"point {self.point_ids[self.point_index[row]]!r} is measured more than once in image "
                f"{self.image_ids[self.image_index[row]]!r}"
            )

    @property
    def n_measurements(self) -> int:
        return len(self.point_index)

    @property
    def views(self) -> NDArray[np.intp]:
        """Number of images that see each point."""
        return np.bincount(self.point_index, minlength=len(self.point_ids))

    def with_default_sigma(self, sigma: float) -> NDArray[np.float64]:
        """(M, 2) sigmas with `sigma` where the file gives none."""
        if not (np.isfinite(sigma) and sigma > 0):
            raise InputError(f"the default pixel sigma must be positive, got {sigma}")
        return np.where(np.isnan(self.sigmas), sigma, self.sigmas)

    @classmethod
    def from_rows(
        cls,
        point_ids: Sequence[str],
        image_ids: Sequence[str],
        pixels: Sequence[Sequence[float]],
        sigmas: Sequence[Sequence[float]] | None = None,
    ) -> TiePoints:
        """From one (point id, image id, (col, row)[, (sigma_col, sigma_row)]) per measurement."""
        points: dict[str, int] = {}
        images: dict[str, int] = {}
        pi = np.array([points.setdefault(str(p), len(points)) for p in point_ids], dtype=np.intp)
        ii = np.array([images.setdefault(str(i), len(images)) for i in image_ids], dtype=np.intp)
        m = len(pi)
        px = finite_array(np.reshape(np.asarray(pixels, dtype=float), (m, 2)), (m, 2), "tie point pixels")
        sg = np.full((m, 2), np.nan) if sigmas is None else np.asarray(sigmas, dtype=float).reshape(m, 2)
        bad = ~np.isnan(sg) & ~(np.isfinite(sg) & (sg > 0))
        if bad.any():
            raise InputError(f"tie point sigmas must be positive, got {sg[bad][0]} in measurement {int(np.argmax(bad.any(axis=1)))}")
        return cls(list(points), list(images), pi, ii, px, sg)
