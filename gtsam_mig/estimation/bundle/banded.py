"""Block-banded Cholesky of the reduced camera system and its selected inverse (Takahashi's recursion).

When the images can be ordered so that every image shares points only with images within g
places of it (a strip, a block flown line by line), the reduced camera system S (K x K, k
parameters an image) is banded. Grouping g consecutive images into blocks of s = g k scalars
makes S block tridiagonal, and its upper Cholesky factor S = U'U block upper bidiagonal:

    U_bb' U_bb = S_bb - U_b-1,b' U_b-1,b,        U_b,b+1 = U_bb^-T S_b,b+1.

The inverse Sigma = S^-1 = U^-1 U^-T satisfies U Sigma = U^-T, whose block row b above the
diagonal is zero (Takahashi, Fagan & Chen 1973; Erisman & Tinney 1975). With W_b = U_bb^-1 U_b,b+1,
from the last block up:

    Sigma_nn = U_nn^-1 U_nn^-T,
    Sigma_b,b+1 = -W_b Sigma_b+1,b+1,
    Sigma_bb = U_bb^-1 U_bb^-T - W_b Sigma_b,b+1'.

These blocks hold every entry of Sigma within the band, so every image's covariance and the
covariance of every pair of images that share a point (all the point covariances and the
per-observation joint blocks need, :mod:`.schur`), in O(K s^2) time and memory instead of the
dense inverse's O(K^3) and 8 K^2 bytes. The image order is scipy's reverse Cuthill-McKee when it
narrows the band (else the given order).

Hand-rolled because scipy has no sparse Cholesky or selected inversion, and the packages that
have them (scikit-sparse / CHOLMOD, SelInv) need SuiteSparse or a compiler not among the core
dependencies (this machine has no SuiteSparse headers); a block-tridiagonal factor is a few
LAPACK calls a block.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
from numpy.typing import NDArray

from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError

#: Images per block at least this many (the Python loop runs once per block: fewer, larger blocks).
MIN_GROUP = 16


def band_order(pairs_i: NDArray[np.intp], pairs_j: NDArray[np.intp], n_images: int) -> tuple[NDArray[np.intp], int]:
    """(position of each image in the band order, image bandwidth g) for the coupled image pairs
    (i, j): reverse Cuthill-McKee when it gives a narrower band than the given order."""
    if len(pairs_i) == 0:
        return np.arange(n_images), 0
    natural = int(np.abs(pairs_i - pairs_j).max())
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs_i)), (pairs_i, pairs_j)), shape=(n_images, n_images)).tocsr()
    order = scipy.sparse.csgraph.reverse_cuthill_mckee(graph + graph.T, symmetric_mode=True)
    position = np.empty(n_images, dtype=np.intp)
    position[order] = np.arange(n_images)
    rcm = int(np.abs(position[pairs_i] - position[pairs_j]).max())
    if rcm < natural:
        return position, rcm
    return np.arange(n_images), natural


@dataclass
class BandedLayout:
    """Where image i's k parameters sit: scalar rows position[i] k .. + k of the permuted S, in
    blocks of `size` = group k scalars (padded with unit diagonal to n_blocks blocks)."""

    position: NDArray[np.intp]
    k: int
    group: int

    @property
    def size(self) -> int:
        return self.group * self.k

    @property
    def n_blocks(self) -> int:
        return max(1, -(-len(self.position) // self.group))

    @classmethod
    def of(cls, pairs_i: NDArray[np.intp], pairs_j: NDArray[np.intp], n_images: int, k: int) -> BandedLayout:
        position, bandwidth = band_order(pairs_i, pairs_j, n_images)
        return cls(position, k, min(max(bandwidth, MIN_GROUP), max(n_images, 1)))

    @property
    def n_image_blocks(self) -> int:
        """Size of the stacked k x k block storage: block row b's diagonal (g, g) image blocks, then
        its upper ones (unused in the last row), row after row -- so that the blocks of images
        close in the band order are close in the storage (:meth:`image_block_index`)."""
        return 2 * self.n_blocks * self.group**2

    def image_block_index(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> NDArray[np.intp]:
        """Where the k x k block (image rows, image cols) of the permuted S sits in the stacked
        storage, or n_image_blocks for a block below the block diagonal (the transpose of a
        stored one). Pairs outside the band raise InputError."""
        g = self.group
        pr, pc = self.position[rows], self.position[cols]
        br, bc = pr // g, pc // g
        if np.any(np.abs(br - bc) > 1):
            raise InputError("an image pair outside the band was asked for")
        local = 2 * br * g * g + (pr % g) * g + pc % g
        return np.where(br == bc, local, np.where(bc == br + 1, local + g * g, self.n_image_blocks))

    def band_blocks(self, stacked: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Diagonal blocks D (n_blocks, s, s) and upper blocks E (n_blocks - 1, s, s) from the
        stacked image blocks (n_image_blocks, k, k); padded scalars get a unit diagonal."""
        g, k, nb, s = self.group, self.k, self.n_blocks, self.size
        rows = stacked.reshape(nb, 2, g, g, k, k)
        d = rows[:, 0].transpose(0, 1, 3, 2, 4).reshape(nb, s, s).copy()
        e = rows[: nb - 1, 1].transpose(0, 1, 3, 2, 4).reshape(nb - 1, s, s)
        padding = np.arange(len(self.position) * k, nb * s)
        d[padding // s, padding % s, padding % s] = 1.0  # coupled to nothing
        return d, e


class BandedCholesky:
    """S = U'U of a symmetric positive definite block-tridiagonal matrix (module docstring)."""

    def __init__(self, layout: BandedLayout, diagonal: NDArray[np.float64], upper: NDArray[np.float64]):
        self.layout = layout
        nb = len(diagonal)
        potrf, trtri = scipy.linalg.lapack.dpotrf, scipy.linalg.lapack.dtrtri
        self.u_inv = np.empty_like(diagonal)  # U_bb^-1 (upper triangular)
        self.u_off = np.empty_like(upper)  # U_b,b+1
        for b in range(nb):
            a = diagonal[b] if b == 0 else diagonal[b] - self.u_off[b - 1].T @ self.u_off[b - 1]
            u, info = potrf(a, lower=0, clean=1)
            if info != 0:
                raise DegenerateGeometryError(
                    "the reduced camera system is singular: some image parameters are determined neither by "
                    "observations nor by a prior"
                )
            self.u_inv[b], info = trtri(u, lower=0)
            if b < nb - 1:
                self.u_off[b] = self.u_inv[b].T @ upper[b]

    def solve(self, rhs: NDArray[np.float64]) -> NDArray[np.float64]:
        """x with S x = rhs, rhs in the original (image-major, K) order."""
        lay = self.layout
        s, nb, n = lay.size, len(self.u_inv), len(lay.position) * lay.k
        permuted = np.zeros(nb * s)
        index = (lay.position[:, None] * lay.k + np.arange(lay.k)).ravel()
        permuted[index] = rhs
        r = permuted.reshape(nb, s)
        y = np.empty_like(r)
        for b in range(nb):  # U' y = r
            y[b] = self.u_inv[b].T @ (r[b] if b == 0 else r[b] - self.u_off[b - 1].T @ y[b - 1])
        x = np.empty_like(r)
        for b in range(nb - 1, -1, -1):  # U x = y
            x[b] = self.u_inv[b] @ (y[b] if b == nb - 1 else y[b] - self.u_off[b] @ x[b + 1])
        return x.ravel()[index][:n]

    def selected_inverse(self) -> SelectedInverse:
        """The blocks of S^-1 within the band, by Takahashi's recursion (module docstring)."""
        nb = len(self.u_inv)
        diagonal, upper = np.empty_like(self.u_inv), np.empty_like(self.u_off)
        diagonal[-1] = self.u_inv[-1] @ self.u_inv[-1].T
        for b in range(nb - 2, -1, -1):
            w = self.u_inv[b] @ self.u_off[b]
            upper[b] = -w @ diagonal[b + 1]
            diagonal[b] = self.u_inv[b] @ self.u_inv[b].T - w @ upper[b].T
        diagonal = 0.5 * (diagonal + np.swapaxes(diagonal, 1, 2))
        return SelectedInverse(self.layout, diagonal, upper)


@dataclass
class SelectedInverse:
    """The entries of S^-1 within the block band: diagonal (n_blocks, s, s) and upper (n_blocks - 1, s, s)."""

    layout: BandedLayout
    diagonal: NDArray[np.float64]
    upper: NDArray[np.float64]

    def blocks(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> NDArray[np.float64]:
        """S^-1[image rows[t], image cols[t]] (n, k, k) for pairs of images in the band (e.g. sharing a point).

        Raises
        ------
        InputError
            A pair lies outside the band, where this selected inverse holds nothing.
        """
        lay = self.layout
        g, k, nb = lay.group, lay.k, lay.n_blocks
        pr, pc = lay.position[np.asarray(rows)], lay.position[np.asarray(cols)]
        br, bc, lr, lc = pr // g, pc // g, pr % g, pc % g
        same, above, below = br == bc, bc == br + 1, br == bc + 1
        if not np.all(same | above | below):
            raise InputError("an image pair outside the band of the selected inverse was asked for")
        diagonal = self.diagonal.reshape(nb, g, k, g, k)
        upper = self.upper.reshape(nb - 1, g, k, g, k)
        out = np.empty(pr.shape + (k, k))
        out[same] = diagonal[br[same], lr[same], :, lc[same], :]
        out[above] = upper[br[above], lr[above], :, lc[above], :]
        out[below] = np.swapaxes(upper[bc[below], lc[below], :, lr[below], :], -1, -2)
        return out
