"""Where the numpy route of a chunk keeps each row's numbers: :class:`RowLayout`.

The numpy route of :class:`~gtsam_mig.estimation.batch.chunk._ChunkSolver` stores the numbers of
its rows by column: each of a row's numbers is one entry of a contiguous array over the rows (a
pass over a strided column of packed rows costs ~7x). The rows are in chunk order (sorted by
point), or, where every point is seen by the same k images in the same order (the usual block),
image-major: row q of point p at ``q n + p``, so that each image's evaluation is stored in place
in one contiguous run and a point's sums are k contiguous passes. :class:`RowLayout` answers,
for either order, where rows are, how to take the rows of some points, and how to sum or repeat
per point; :func:`segment_sums` and :func:`evenly_spaced` are its two building blocks.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: Points per block of the numpy route's row-wise passes over a chunk (:meth:`RowLayout.blocks`).
BLOCK = 8192

#: The longest segments :func:`segment_sums` adds in passes (reduceat's association, in order up to 8).
MOST_SUMMED = 8


@dataclass(frozen=True)
class RowLayout:
    """The stored order of a chunk's rows in the numpy route.

    Attributes
    ----------
    n : int
        Points of the chunk.
    images_per_point : int or None
        k where the rows are stored image-major (every point seen by the same k images in the
        same order, 2 <= k <= :data:`MOST_SUMMED`), else None: chunk order.
    """

    n: int
    images_per_point: int | None = None

    @classmethod
    def of(cls, n_images: NDArray[np.intp], image_index: NDArray[np.intp]) -> RowLayout:
        """The layout of a chunk whose points have `n_images` rows each, seen by `image_index`
        (chunk order): image-major where every point has the same k images in the same order."""
        n = len(n_images)
        k = int(n_images[0]) if n else 0
        if 2 <= k <= MOST_SUMMED and np.all(n_images == k) and np.all(image_index.reshape(n, k) == image_index[:k]):
            return cls(n, k)
        return cls(n)

    @property
    def image_major(self) -> bool:
        return self.images_per_point is not None

    def slots(self, rows: NDArray[np.intp]) -> NDArray[np.intp]:
        """Where chunk `rows` are stored: themselves, or row q of point p at q n + p (image-major)."""
        k = self.images_per_point
        return rows if k is None else (rows % k) * self.n + rows // k

    def positions(self, positions: NDArray[np.intp], starts: NDArray[np.intp]) -> NDArray[np.intp]:
        """Where `positions` in the rows of some points (chunk order, offsets `starts`) are in
        those rows' stored order (:meth:`gathered`)."""
        if not self.image_major:
            return positions
        k, n = int(starts[1] - starts[0]), len(starts) - 1
        return (positions % k) * n + positions // k

    def gathered(self, stored: NDArray[np.float64], points: NDArray[np.intp], rows: NDArray[np.intp]
                 ) -> NDArray[np.float64]:
        """Of numbers (..., rows) of every row in stored order (:meth:`slots`), those of the rows
        of `points` (ascending; `rows` theirs) in their stored order: `stored` itself for all
        points, else a gathered copy."""
        if len(rows) == stored.shape[-1]:
            return stored
        k = self.images_per_point
        if k is None:
            return stored[..., rows]
        return stored.reshape(*stored.shape[:-1], k, self.n)[..., points].reshape(*stored.shape[:-1], -1)

    def point_sums(self, terms: NDArray[np.float64], starts: NDArray[np.intp]) -> NDArray[np.float64]:
        """Per point, the sum of `terms` (..., rows) over its rows, given in stored order
        (:meth:`gathered`): :func:`segment_sums`' numbers."""
        return segment_sums(terms, starts, self.image_major)

    def per_row(self, values: NDArray[np.float64], starts: NDArray[np.intp]) -> NDArray[np.float64]:
        """Per-point `values` for each of the points' rows, as an operand of numbers of those rows
        in :meth:`by_image` form: repeated in chunk order, or `values` themselves (broadcast over
        the images) where image-major."""
        return values if self.image_major else np.repeat(values, np.diff(starts))

    def by_image(self, columns: NDArray[np.float64]) -> NDArray[np.float64]:
        """Numbers (c, rows) of the rows of some points in stored order (:meth:`gathered`) as
        (c, images, points) where image-major (a view), else themselves."""
        k = self.images_per_point
        return columns if k is None else columns.reshape(len(columns), k, -1)

    def by_point(self, columns: NDArray[np.float64], starts: NDArray[np.intp]) -> NDArray[np.float64]:
        """Numbers (c, rows) of the rows of some points in their stored order as (c, points, their
        rows), in chunk order (a view where image-major; `starts`: the points' row offsets, equal
        counts)."""
        k = self.images_per_point
        if k is None:
            return columns.reshape(len(columns), len(starts) - 1, -1)
        return columns.reshape(len(columns), k, -1).transpose(0, 2, 1)

    def blocks(self, starts: NDArray[np.intp]) -> Iterator[tuple[slice, NDArray[np.intp]]]:
        """The points of `starts` (row offsets, stored order of :meth:`gathered`) in blocks of
        :data:`BLOCK` points, with each block's row offsets: row-wise passes over a block keep
        their temporaries in cache and in the heap (at a chunk's size, ~20 MB of them, the
        allocator hands their pages back after each chunk, and the next chunk's first touches
        cost ~10% of the numpy batch's time)."""
        n = len(starts) - 1
        for first in range(0, n, BLOCK):
            block = slice(first, min(first + BLOCK, n))
            yield block, starts[first:block.stop + 1] - starts[first]

    def block(self, columns: NDArray[np.float64], block: slice, starts: NDArray[np.intp]) -> NDArray[np.float64]:
        """The numbers (c, rows) of the points of `starts` (stored order) for the points `block`:
        a view, (c, images, block) where image-major (:meth:`by_image`), else (c, block's rows)."""
        if not self.image_major:
            return columns[:, starts[block.start]:starts[block.stop]]
        return self.by_image(columns)[:, :, block]

    def kept(self, columns: NDArray[np.float64], keep: NDArray[np.bool_], starts: NDArray[np.intp]
             ) -> NDArray[np.float64]:
        """The numbers (c, rows) of some points' rows (stored order) of the points `keep` (a mask
        over the points)."""
        if not self.image_major:
            return columns[:, np.repeat(keep, np.diff(starts))]
        return columns.reshape(len(columns), self.images_per_point, -1)[:, :, keep].reshape(len(columns), -1)


def segment_sums(terms: NDArray[np.float64], starts: NDArray[np.intp], image_major: bool = False
                 ) -> NDArray[np.float64]:
    """``np.add.reduceat(terms, starts[:-1], axis=-1)`` (segments not empty), with its numbers: where
    every segment has the same length k <= :data:`MOST_SUMMED` (the usual block: each point seen
    by the same images), as k passes in reduceat's association a_0 + (((a_1 + a_2) + a_3) + ...)
    (a segment of up to 8 is summed in order; reduceat's calls per segment cost ~2x these passes).
    `image_major`: the rows of `terms` are in :meth:`RowLayout.slots`' image-major order (each
    segment's j-th rows one contiguous run), of equal segments."""
    counts = np.diff(starts)
    k = int(counts[0]) if len(counts) else 0
    if not image_major and (not 2 <= k <= MOST_SUMMED or not np.all(counts == k)):
        return np.add.reduceat(terms, starts[:-1], axis=-1)
    if image_major:
        by_segment = np.moveaxis(terms.reshape(*terms.shape[:-1], k, len(counts)), -2, -1)
    else:
        by_segment = terms.reshape(*terms.shape[:-1], len(counts), k)
    if k == 2:
        return by_segment[..., 0] + by_segment[..., 1]
    rest = by_segment[..., 1] + by_segment[..., 2]
    for j in range(3, k):
        rest += by_segment[..., j]
    return np.add(by_segment[..., 0], rest, out=rest)


def evenly_spaced(index: NDArray[np.intp]) -> slice | NDArray[np.intp]:
    """`index` as the equal slice where its entries are evenly spaced and ascending (then arrays
    indexed by it are views, written and read in place), else itself."""
    if len(index) < 2:
        return index
    step = int(index[1] - index[0])
    if step <= 0 or int(index[-1] - index[0]) != step * (len(index) - 1) or np.any(np.diff(index) != step):
        return index
    return slice(int(index[0]), int(index[-1]) + 1, step)
