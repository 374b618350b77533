"""The point-block Schur complement of bundle adjustment's normal equations.

Bundle adjustment's unknowns are P ground points X_j (3 each) and N images' parameter
corrections p_i (k_i each, padded here to k = max k_i; a padded dimension carries unit information
and a zero right-hand side, so its step is 0 and it never couples to anything). An observation m
of point j in image i contributes whitened, weighted blocks B_m (2x3) and A_m (2xk) and the
whitened residual e_m (2,). The Gauss-Newton (or damped) normal equations are

    [H_pp  H_pc] [dX]     [g_p]
    [H_cp  H_cc] [dp] = - [g_c],    H_pp = blockdiag_j sum_m B_m'B_m,  H_pc,m = B_m'A_m, ...

H_pp is block diagonal, so the points are eliminated in closed form (vectorised over all points):
with H_pp,j = L_j L_j' (Cholesky), T_m = L_j^-1 H_pc,m (3xk) and Z the (3P x K) matrix whose
block (j, i) is the sum of T_m over the observations of point j in image i,

    S = H_cc - Z'Z                     the reduced camera system on the image keys,
    S dp = -g_c + Z'u,                 u_j = L_j^-1 g_p,j,
    dX_j = -L_j^-T (u_j + Z_j dp)      back-substitution.

S is solved by dense Cholesky when it is small or dense (every image sees every other image's
points); otherwise, when the images can be ordered so that each shares points only with images
a few places away (strips: :mod:`.banded`), by a block-banded Cholesky with S formed block by
block from the T_m (Z is never built); otherwise it is handed to GTSAM as one ``HessianFactor``
per image and one per image pair that shares points, so GTSAM's sparse elimination (COLAMD)
solves it.

The inverse of the full normal matrix gives every covariance in one vectorised pass:

    C_cc = S^-1   (banded: only its blocks within the band, by Takahashi's recursion; GTSAM:
                   from the Bayes net R, R'R = S),
    C_pp,j = L_j^-T (I + Z_j C_cc Z_j') L_j^-1  = H_pp^-1 + H_pp^-1 H_pc C_cc H_cp H_pp^-1,
    C_pc,m = cov(X_j, p_i) = -L_j^-T (Z_j C_cc)[:, i]

The product Z_j C_cc restricted to the images of observation m, Q_m = sum_{m' of point j}
T_m' C_cc[i_m', i_m], is all any per-observation quantity needs: Z_j C_cc Z_j' = sum_m Q_m T_m'.
It is computed either as a dense product Z C_cc (dense blocks) or per point over the pairs of its
views (sparse blocks: 3-8 images per point; the points of equal view count as one batch), which
needs C_cc only for pairs of images that share a point: the blocks the banded route computes.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from functools import cache, cached_property

import gtsam
import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import NDArray
from threadpoolctl import ThreadpoolController

from gtsam_mig.estimation.bundle.banded import BandedCholesky, BandedLayout, SelectedInverse
from gtsam_mig.factors.keys import parameter_key
from gtsam_mig.plumbing import stacked
from gtsam_mig.plumbing.errors import CovarianceError, DegenerateGeometryError

#: Z is built dense when at least this fraction of its point-image blocks is filled ...
DENSE_FILL = 0.1
#: ... and it has at most this many entries (8 bytes each).
DENSE_MAX_ENTRIES = 40_000_000
#: The reduced camera system S is factored densely when it has at most this many image blocks
#: or at least this fraction of its off-diagonal blocks is nonzero.
DENSE_S_MAX_IMAGES = 64
DENSE_S_FILL = 0.25
#: Otherwise S is factored as a block-banded matrix (:mod:`.banded`) when its blocks (image
#: bandwidth times k scalars) have at most this size, else by GTSAM's sparse elimination.
BANDED_MAX_BLOCK = 256
#: C_cc is a dense K x K matrix (dense and GTSAM routes); refuse beyond this K (8 K^2 bytes: 3.2 GB at 20,000).
MAX_COVARIANCE_DIMENSION = 20_000
#: Points handled at once in the batched products over view groups: (c k)^2 numbers a point, 33 MB for
#: 8 views of k = 2 (100,000 took ~0.2 GB and ran 4% slower at 1.1M observations: out of cache).
POINT_CHUNK = 16_384
#: Observations per pass where a per-observation product needs its point's block gathered (the
#: chain rule by the frame Jacobians, T_m = L_j^-1 H_pc,m): the gathered (rows, 3, 3) blocks and the
#: products stay in cache, and no (M, 3, 3) gather is made (72 bytes an observation at the peak).
ROW_CHUNK = 16_384


@cache
def _controller() -> ThreadpoolController:
    return ThreadpoolController()


@cache
def _default_threads() -> int:
    """The BLAS thread count the process started with."""
    return max([pool.num_threads for pool in _controller().lib_controllers if pool.user_api == "blas"] or [1])


#: Matrix products of fewer floating-point operations than this run on one BLAS thread.
THREADED_PRODUCT_FLOPS = 2e9


def blas_threads(flops: float) -> AbstractContextManager:
    """The BLAS threads for an operation of `flops`: the process default for products of at
    least :data:`THREADED_PRODUCT_FLOPS`, one otherwise and for LAPACK's Cholesky routines (call
    with 0). OpenBLAS's threads collapse when the cores are shared: potrf of n = 200 took 31 ms
    on two threads under load and 0.4 ms on one (n = 2000: 1.3 s against 0.11 s), a 3000 x 200
    Z'Z 40-97 ms against 12 ms, and numpy's stacks of tiny products (500,000 2x3 by 3x3: 15 ms)
    took up to 0.2 s when the threads had to be woken, while a 3000 x 2000 Z'Z still gains from
    two threads (0.42 s against 0.54 s). :func:`gtsam_mig.estimation.bundle.solve_bundle` runs on one thread
    and opens the default only for the large products."""
    default = _default_threads()  # read (and cached) at the first call, before any limit is active
    return _controller().limit(limits=default if flops >= THREADED_PRODUCT_FLOPS else 1, user_api="blas")


@dataclass(frozen=True)
class Layout:
    """Which point and image each observation belongs to, and the point grouping of observations."""

    n_points: int
    n_images: int
    k: int
    point_index: NDArray[np.intp]
    image_index: NDArray[np.intp]
    #: Image pairs (i, i'), i < i', that a joint parameter prior couples, as codes i N + i'
    #: (:attr:`BundleProblem.parameter_correlation`): off-diagonal blocks of S like shared points.
    prior_pairs: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: The caller's index of each point when the solver works on renumbered points (:mod:`.renumbering`),
    #: for messages; None: the same numbering.
    point_labels: NDArray[np.intp] | None = None
    order: NDArray[np.intp] = field(init=False)
    starts: NDArray[np.intp] = field(init=False)
    counts: NDArray[np.intp] = field(init=False)
    n_blocks: int = field(init=False)          # distinct (point, image) pairs
    unique_blocks: bool = field(init=False)    # no image measures a point twice

    def __post_init__(self) -> None:
        order = np.argsort(self.point_index, kind="stable")
        counts = np.bincount(self.point_index, minlength=self.n_points)
        object.__setattr__(self, "order", order)
        object.__setattr__(self, "counts", counts)
        object.__setattr__(self, "starts", np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp))
        blocks = distinct(self.point_index.astype(np.int64) * self.n_images + self.image_index).size
        object.__setattr__(self, "n_blocks", blocks)
        object.__setattr__(self, "unique_blocks", blocks == len(self.point_index))

    def label(self, j: int) -> int:
        """The caller's index of point j."""
        return int(j if self.point_labels is None else self.point_labels[j])

    @property
    def n_parameters(self) -> int:
        """K = N k, the padded dimension of the reduced camera system."""
        return self.n_images * self.k

    @cached_property
    def view_groups(self) -> list[NDArray[np.intp]]:
        """The observations of the points seen c times, one (points, c) array for each c: Z_j of
        every point of a group is one batch of equal shape."""
        return [self.order[self.starts[np.flatnonzero(self.counts == c)][:, None] + np.arange(c)]
                for c in np.unique(self.counts[self.counts > 0])]

    @cached_property
    def image_pairs(self) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The image pairs (i, i'), i < i', that share a point or a joint prior: the off-diagonal
        blocks of S (so the band order and the dense/banded/GTSAM choice see the prior's couplings:
        a prior coupling images far apart widens the band, past :data:`BANDED_MAX_BLOCK` to GTSAM)."""
        codes = [np.asarray(self.prior_pairs, dtype=np.int64)]
        for obs in self.view_groups:
            images = self.image_index[obs].astype(np.int64)
            a, b = np.triu_indices(obs.shape[1], 1)
            low, high = np.minimum(images[:, a], images[:, b]), np.maximum(images[:, a], images[:, b])
            codes.append((low * self.n_images + high)[low < high])
        pairs = distinct(np.concatenate(codes)) if codes else np.zeros(0, dtype=np.int64)
        return (pairs // self.n_images).astype(np.intp), (pairs % self.n_images).astype(np.intp)

    @cached_property
    def banded(self) -> BandedLayout:
        """The band order of the images and its blocks (:mod:`.banded`)."""
        return BandedLayout.of(*self.image_pairs, self.n_images, self.k)

    @cached_property
    def band_targets(self) -> list[list[tuple[slice, int, int, NDArray[np.intp]]]]:
        """For each view group, in passes of :data:`POINT_CHUNK` points, where each (point, view a,
        view b) block of Z_j'Z_j goes in the banded layout's stacked storage: (the pass's points,
        first target t0, span n, targets - t0 with the blocks below the diagonal at n). A pass's
        points see images close in the band order, so its targets fill a short run of the storage:
        summed there, not over the whole storage (at 20,000 images, 640k blocks a pass)."""
        below = self.banded.n_image_blocks
        groups = []
        for obs in self.view_groups:
            images = self.image_index[obs]
            passes = []
            for lo in range(0, len(obs), POINT_CHUNK):
                rows = slice(lo, lo + POINT_CHUNK)
                target = self.banded.image_block_index(images[rows, :, None], images[rows, None, :]).ravel()
                stored = target < below  # a point's own views give diagonal blocks: never empty
                first = int(target[stored].min())
                span = int(target[stored].max()) - first + 1
                passes.append((rows, first, span, np.where(stored, target - first, span)))
            groups.append(passes)
        return groups


def distinct(codes: NDArray[np.int64]) -> NDArray[np.int64]:
    """The sorted distinct values of integer codes (np.unique by a sort: its hash table is ~10x slower here)."""
    ordered = np.sort(codes)
    return ordered[np.concatenate([[True], ordered[1:] != ordered[:-1]])] if len(ordered) else ordered


def sum_by(index: NDArray[np.intp], values: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """sum of values[m] over m with index[m] = t, for t in 0..n-1 (any trailing shape)."""
    flat = values.reshape(len(values), -1)
    out = np.zeros((n, flat.shape[1]))
    for c in range(flat.shape[1]):
        out[:, c] = np.bincount(index, weights=flat[:, c], minlength=n)
    return out.reshape((n,) + values.shape[1:])


@dataclass
class NormalEquations:
    """The undamped normal-equation blocks of one linearisation (module docstring).

    Attributes
    ----------
    layout : Layout
    h_pp : (P, 3, 3)
    h_cc : (N, k, k)
        Image blocks, with unit information on padded dimensions.
    h_pc : (M, 3, k)
        B_m' A_m per observation (zero for observations out of the fit).
    g_p : (P, 3), g_c : (N, k)
        Gradients J'e.
    cross : (rows (n,), cols (n,), blocks (n, k, k))
        The off-diagonal image blocks H_cc[i, i'] (i < i') of joint parameter priors (padded).
    """

    layout: Layout
    h_pp: NDArray[np.float64]
    h_cc: NDArray[np.float64]
    h_pc: NDArray[np.float64]
    g_p: NDArray[np.float64]
    g_c: NDArray[np.float64]
    cross: tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]] | None = None

    @classmethod
    def assemble(
        cls,
        layout: Layout,
        wb: NDArray[np.float64],
        wa: NDArray[np.float64],
        e: NDArray[np.float64],
        weights: NDArray[np.float64],
        point_priors: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]],
        image_priors: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]],
        padded: NDArray[np.bool_],
        joint_priors: list[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]] = (),
    ) -> NormalEquations:
        """Blocks from whitened observation blocks (weights w_m scale each observation's rows
        squared: IRLS weight times 0/1 fit mask) and whitened prior rows (index, R, residual).
        `padded` (N, k) marks the padded image dimensions. `joint_priors` are (images, offsets,
        R, residual) of correlated groups: R'R adds to the group's diagonal image blocks and
        gives the off-diagonal blocks :attr:`cross`."""
        if np.all(weights == 1.0):  # plain least squares, every observation in the fit: no weighted copies
            w, w_wa, we = None, wa, e
        else:
            w, w_wa, we = weights, weights[:, None, None] * wa, weights[:, None] * e
        # B'WB, A'WA and B'WA entry by entry (:mod:`gtsam_mig.plumbing.stacked`: matmul's BLAS call per
        # 3 x 3 matrix took 3-10x as long)
        h_pp = sum_by(layout.point_index, stacked.gram(wb, w), layout.n_points)
        h_cc = sum_by(layout.image_index, stacked.gram(wa, w), layout.n_images)
        h_pc = stacked.matmul(np.swapaxes(wb, 1, 2), w_wa)
        g_p = sum_by(layout.point_index, np.einsum("mji,mj->mi", wb, we), layout.n_points)
        g_c = sum_by(layout.image_index, np.einsum("mji,mj->mi", wa, we), layout.n_images)
        for j, root, r in point_priors:
            h_pp[j] += root.T @ root
            g_p[j] += root.T @ r
        for i, root, r in image_priors:
            k_i = root.shape[1]
            h_cc[i, :k_i, :k_i] += root.T @ root
            g_c[i, :k_i] += root.T @ r
        rows, cols, blocks = [], [], []
        for images, offsets, root, r in joint_priors:
            information, gradient = root.T @ root, root.T @ r
            for a, i in enumerate(images):
                ra = slice(offsets[a], offsets[a + 1])
                h_cc[i, : ra.stop - ra.start, : ra.stop - ra.start] += information[ra, ra]
                g_c[i, : ra.stop - ra.start] += gradient[ra]
                for b in range(a + 1, len(images)):
                    rb = slice(offsets[b], offsets[b + 1])
                    block = np.zeros((layout.k, layout.k))
                    block[: ra.stop - ra.start, : rb.stop - rb.start] = information[ra, rb]
                    rows.append(i), cols.append(images[b]), blocks.append(block)
        h_cc[padded] = 0.0
        h_cc[:, np.arange(layout.k), np.arange(layout.k)] += padded
        cross = (np.array(rows, dtype=np.intp), np.array(cols, dtype=np.intp), np.array(blocks)) if rows else None
        return cls(layout, h_pp, h_cc, h_pc, g_p, g_c, cross)

    def diagonal(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """diag(J'J) of the points (P, 3) and images (N, k), for Marquardt's damping."""
        return np.diagonal(self.h_pp, axis1=1, axis2=2).copy(), np.diagonal(self.h_cc, axis1=1, axis2=2).copy()

    def eliminate(self, damping: float = 0.0, diagonal: tuple[NDArray, NDArray] | None = None) -> ReducedSystem:
        """Eliminate the points from the (Marquardt-damped: + lambda diag(J'J)) normal equations."""
        h_pp, h_cc = self.h_pp, self.h_cc
        if damping > 0:
            d_p, d_c = self.diagonal() if diagonal is None else diagonal
            h_pp = h_pp + damping * _diag(np.maximum(d_p, 1e-12))
            h_cc = h_cc + damping * _diag(np.maximum(d_c, 1e-12))
        return ReducedSystem(self, h_pp, h_cc)


def _diag(d: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.zeros(d.shape + (d.shape[-1],))
    idx = np.arange(d.shape[-1])
    out[..., idx, idx] = d
    return out


class ReducedSystem:
    """The reduced camera system S of one (damped) normal matrix, its solution and its inverse."""

    def __init__(self, normal: NormalEquations, h_pp: NDArray[np.float64], h_cc: NDArray[np.float64]):
        self.normal = normal
        lay = self.layout = normal.layout
        try:
            with blas_threads(0):
                lower = np.linalg.cholesky(h_pp)
        except np.linalg.LinAlgError as exc:
            bad = next(j for j in range(lay.n_points) if np.linalg.eigvalsh(h_pp[j])[0] <= 0)
            raise DegenerateGeometryError(
                f"ground point {lay.label(bad)} is not determined by its observations (its 3x3 normal block is singular: "
                "its rays are parallel or it has fewer than two views)"
            ) from exc
        self.l_inv = stacked.inverse_lower_3x3(lower)  # L_j^-1, (P, 3, 3)
        self.u = np.einsum("pij,pj->pi", self.l_inv, normal.g_p)
        k, K = lay.k, lay.n_parameters
        self.t = np.empty_like(normal.h_pc)
        for lo in range(0, len(lay.point_index), ROW_CHUNK):
            rows = slice(lo, lo + ROW_CHUNK)
            stacked.matmul(self.l_inv[lay.point_index[rows]], normal.h_pc[rows], out=self.t[rows])
        self._c_cc: NDArray[np.float64] | None = None
        self.banded: BandedCholesky | None = None
        self._selected: SelectedInverse | None = None
        if K == 0:  # no image parameters: the points are independent
            self.s, self.dense_z, self.dense_s = None, True, True
            return
        self.dense_z = lay.n_blocks >= DENSE_FILL * lay.n_points * lay.n_images and 3 * lay.n_points * K <= DENSE_MAX_ENTRIES
        # Z dense (points see a good fraction of all images) makes S at least as dense
        self.dense_s = self.dense_z or lay.n_images <= DENSE_S_MAX_IMAGES or (
            len(lay.image_pairs[0]) >= DENSE_S_FILL * lay.n_images * (lay.n_images - 1) / 2)
        if not self.dense_s and lay.banded.size <= BANDED_MAX_BLOCK:
            self.z = None  # Z is never formed: S, Z'u and Z dp come from the T_m directly
            self.rhs = -normal.g_c.ravel() + sum_by(lay.image_index, np.einsum("mtk,mt->mk", self.t, self.u[lay.point_index]),
                                                    lay.n_images).ravel()
            self.banded = BandedCholesky(lay.banded, *lay.banded.band_blocks(self._banded_s(h_cc)))
            return
        if self.dense_z:
            z = np.zeros((lay.n_points, 3, lay.n_images, k))
            if lay.unique_blocks:
                z[lay.point_index, :, lay.image_index, :] = self.t
            else:
                np.add.at(z, (lay.point_index, slice(None), lay.image_index), self.t)
            self.z = z.reshape(3 * lay.n_points, K)
            with blas_threads(3 * lay.n_points * K * K):
                s = scipy.linalg.blas.dsyrk(-1.0, self.z, trans=1, lower=0)  # -Z'Z, upper triangle only
            diagonal_rows = (k * np.arange(lay.n_images))[:, None, None] + np.arange(k)[None, :, None] + np.zeros((1, 1, k), dtype=np.intp)
            s[diagonal_rows, np.swapaxes(diagonal_rows, 1, 2)] += h_cc  # S = H_cc - Z'Z; Cholesky reads the upper triangle
            if normal.cross is not None:  # i < i': blocks of the upper triangle
                rows, cols, blocks = normal.cross
                r_index = k * rows[:, None, None] + np.arange(k)[None, :, None] + np.zeros((1, 1, k), dtype=np.intp)
                c_index = k * cols[:, None, None] + np.arange(k)[None, None, :] + np.zeros((1, k, 1), dtype=np.intp)
                np.add.at(s, (r_index, c_index), blocks)
        else:
            rows = 3 * lay.point_index[:, None, None] + np.arange(3)[None, :, None] + np.zeros((1, 1, k), dtype=np.intp)
            cols = k * lay.image_index[:, None, None] + np.arange(k)[None, None, :] + np.zeros((1, 3, 1), dtype=np.intp)
            self.z = scipy.sparse.coo_matrix((self.t.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * lay.n_points, K)).tocsr()
            s = (scipy.sparse.block_diag(list(h_cc), format="csr") - self.z.T @ self.z).tocsr()
            if normal.cross is not None:
                s = (s + _cross_matrix(normal.cross, lay.n_images, k)).tocsr()
        self.rhs = -normal.g_c.ravel() + self.z.T @ self.u.ravel()
        if self.dense_s:
            dense = s if isinstance(s, np.ndarray) else s.toarray()
            try:
                with blas_threads(0):
                    self._cholesky = scipy.linalg.cho_factor(dense, lower=False, check_finite=False)
            except np.linalg.LinAlgError as exc:
                raise DegenerateGeometryError(
                    "the reduced camera system is singular: some image parameters are determined neither by "
                    "observations nor by a prior"
                ) from exc
        else:
            self.graph = reduced_camera_graph(s, self.rhs, lay.n_images, k)

    def _banded_s(self, h_cc: NDArray[np.float64]) -> NDArray[np.float64]:
        """S = H_cc - sum_j Z_j'Z_j in the banded layout's stored k x k blocks: per view group,
        Z_j'Z_j of every point as one batched product, summed into its image blocks by bincount."""
        lay = self.layout
        band, k = lay.banded, lay.k
        storage = np.zeros((band.n_image_blocks + 1, k, k))  # + a dummy for the blocks below the diagonal
        for obs, passes in zip(lay.view_groups, lay.band_targets):
            c = obs.shape[1]
            for rows, first, span, where in passes:
                chunk = obs[rows]
                z_j = np.swapaxes(self.t[chunk], 1, 2).reshape(len(chunk), 3, c * k)          # (points, 3, c k)
                products = (np.swapaxes(z_j, 1, 2) @ z_j).reshape(len(chunk), c, k, c, k)
                run = storage[first : first + span]
                for r in range(k):
                    for q in range(k):  # the blocks below the diagonal are summed into slot `span`, dropped
                        run[:, r, q] -= np.bincount(where, products[:, :, r, :, q].ravel(), span + 1)[:span]
        everyone = np.arange(lay.n_images)
        storage[band.image_block_index(everyone, everyone)] += h_cc
        if self.normal.cross is not None:  # both orientations: the one below the block diagonal lands in the dummy
            rows, cols, blocks = self.normal.cross
            np.add.at(storage, band.image_block_index(rows, cols), blocks)
            np.add.at(storage, band.image_block_index(cols, rows), np.swapaxes(blocks, 1, 2))
        return storage[:-1]

    def solve(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The step (dX (P, 3), dp (N, k)) of these normal equations."""
        lay = self.layout
        if lay.n_parameters == 0:
            dp = np.zeros((lay.n_images, 0))
            back = self.u
        else:
            if self.dense_s:
                with blas_threads(0):
                    dp_flat = scipy.linalg.cho_solve(self._cholesky, self.rhs, check_finite=False)
            elif self.banded is not None:
                dp_flat = self.banded.solve(self.rhs)
            else:
                delta = self.graph.optimize()
                dp_flat = np.concatenate([delta.at(parameter_key(i)) for i in range(lay.n_images)])
            dp = dp_flat.reshape(lay.n_images, lay.k)
            if self.z is None:
                back = self.u + sum_by(lay.point_index, np.einsum("mtk,mk->mt", self.t, dp[lay.image_index]), lay.n_points)
            else:
                back = self.u + (self.z @ dp_flat).reshape(-1, 3)
        dx = -np.einsum("pji,pj->pi", self.l_inv, back)
        if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(dp))):
            raise DegenerateGeometryError("the normal equations are numerically singular (non-finite step)")
        return dx, dp

    def parameter_covariance(self) -> NDArray[np.float64]:
        """C_cc = S^-1 (K x K, padded), dense: only on the dense and GTSAM routes."""
        if self.banded is not None:
            raise CovarianceError("the banded route holds only the blocks of C_cc within its band (image_covariances)")
        if self._c_cc is not None:
            return self._c_cc
        K = self.layout.n_parameters
        if K > MAX_COVARIANCE_DIMENSION:
            raise CovarianceError(
                f"the image-parameter covariance has dimension {K} > {MAX_COVARIANCE_DIMENSION}: too large to hold "
                "densely; adjust smaller blocks"
            )
        if K == 0:
            self._c_cc = np.zeros((0, 0))
        elif self.dense_s:
            with blas_threads(0):
                inverse, info = scipy.linalg.lapack.dpotri(self._cholesky[0], lower=0)
            if info != 0:
                raise CovarianceError(f"LAPACK dpotri failed (info {info}) inverting the reduced camera system")
            self._c_cc = np.triu(inverse) + np.triu(inverse, 1).T
        else:
            self._c_cc = gtsam_inverse(self.graph, self.layout.n_images, self.layout.k)
        return self._c_cc

    def image_covariances(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> NDArray[np.float64]:
        """C_cc[image rows[t], image cols[t]] (n, k, k): on the banded route from the selected
        inverse (pairs of images that share points, or the same image), else from the dense C_cc."""
        rows, cols = np.asarray(rows, dtype=np.intp), np.asarray(cols, dtype=np.intp)
        k = self.layout.k
        if self.banded is not None:
            if self._selected is None:
                self._selected = self.banded.selected_inverse()
            return self._selected.blocks(rows, cols)
        c4 = self.parameter_covariance().reshape(self.layout.n_images, k, self.layout.n_images, k)
        return c4[rows, :, cols, :]

    def cross_products(self) -> NDArray[np.float64]:
        """Q_m = (Z_j C_cc)[:, cols(i_m)] for every observation, (M, 3, k) (module docstring)."""
        lay = self.layout
        k = lay.k
        m = len(lay.point_index)
        if k == 0:
            return np.zeros((m, 3, 0))
        if self.dense_z:
            c = self.parameter_covariance()
            with blas_threads(2.0 * self.z.shape[0] * c.shape[0] ** 2):
                w = (self.z @ c).reshape(lay.n_points, 3, lay.n_images, k)
            return w[lay.point_index, :, lay.image_index, :]
        q = np.zeros((m, 3, k))
        for obs in lay.view_groups:  # Q[j, a] = sum_b T[j, b] C_cc[i_b, i_a], all views a, b of a point at once
            c = obs.shape[1]
            for lo in range(0, len(obs), POINT_CHUNK):
                chunk = obs[lo : lo + POINT_CHUNK]
                images = lay.image_index[chunk]
                blocks = self.image_covariances(np.repeat(images, c, axis=1), np.tile(images, (1, c)))
                # [j, a, (b, r), l] = C_cc[i_b, i_a][r, l] = C_cc[i_a, i_b][l, r]
                blocks = np.swapaxes(blocks.reshape(len(chunk), c, c, k, k), 3, 4).reshape(len(chunk), c, c * k, k)
                z_j = np.swapaxes(self.t[chunk], 1, 2).reshape(len(chunk), 1, 3, c * k)  # [j, t, (b, r)] = T[j, b][t, r]
                q[chunk] = z_j @ blocks
        return q


def _cross_matrix(cross, n_images: int, k: int) -> scipy.sparse.csr_matrix:
    """The joint priors' off-diagonal image blocks (i < i'), both triangles, as a sparse K x K matrix."""
    rows, cols, blocks = cross
    r_index = k * rows[:, None, None] + np.arange(k)[None, :, None] + np.zeros((1, 1, k), dtype=np.intp)
    c_index = k * cols[:, None, None] + np.arange(k)[None, None, :] + np.zeros((1, k, 1), dtype=np.intp)
    upper = scipy.sparse.coo_matrix((blocks.ravel(), (r_index.ravel(), c_index.ravel())), shape=(n_images * k,) * 2)
    return (upper + upper.T).tocsr()


def reduced_camera_graph(s, rhs: NDArray[np.float64], n_images: int, k: int) -> gtsam.GaussianFactorGraph:
    """S dp = rhs as GTSAM linear factors on the image keys p_i: a ``HessianFactor`` per image
    (its diagonal block and right-hand side) and one per image pair sharing points (the
    off-diagonal block; the pair's own diagonal blocks are zero). The factors' summed error is
    0.5 dp'S dp - dp'rhs, minimised where S dp = rhs."""
    bsr = scipy.sparse.bsr_matrix(s, blocksize=(k, k))
    bsr.sort_indices()
    graph = gtsam.GaussianFactorGraph()
    zero_block, zero_vector = np.zeros((k, k)), np.zeros(k)
    rhs = rhs.reshape(n_images, k)
    for i in range(n_images):
        for position in range(bsr.indptr[i], bsr.indptr[i + 1]):
            i2 = int(bsr.indices[position])
            block = bsr.data[position]
            if i2 == i:
                graph.add(gtsam.HessianFactor(parameter_key(i), block, rhs[i], 0.0))
            elif i2 > i and np.any(block):
                graph.add(gtsam.HessianFactor(parameter_key(i), parameter_key(i2), zero_block, block, zero_vector,
                                              zero_block, zero_vector, 0.0))
    return graph


def gtsam_inverse(graph: gtsam.GaussianFactorGraph, n_images: int, k: int) -> NDArray[np.float64]:
    """S^-1 from GTSAM's sequential elimination (COLAMD order): the Bayes net's upper-triangular
    R with R'R = S (permuted to the order of its conditionals, which the elimination tree may
    reorder away from COLAMD's: a joint prior over images far apart does), inverted by LAPACK ``dpotri``."""
    ordering = gtsam.Ordering.ColamdGaussianFactorGraph(graph)
    bayes_net = graph.eliminateSequential(ordering)
    r, _ = bayes_net.matrix()  # columns in the Bayes net's conditional order (the elimination tree's, not `ordering`'s)
    with blas_threads(0):
        inverse, info = scipy.linalg.lapack.dpotri(r, lower=0)
    if info != 0:
        raise CovarianceError(f"LAPACK dpotri failed (info {info}) on GTSAM's factor of the reduced camera system")
    inverse = np.triu(inverse) + np.triu(inverse, 1).T
    symbols = {gtsam.Symbol(bayes_net.at(t).keys()[0]).index(): t for t in range(bayes_net.size())}  # one frontal each
    columns = np.concatenate([symbols[i] * k + np.arange(k) for i in range(n_images)])
    return inverse[np.ix_(columns, columns)]
