"""Products of stacks of small matrices, entry by entry: :func:`matmul`, :func:`gram`, and the
inverse of lower-triangular 3 x 3 matrices, :func:`inverse_lower_3x3`.

numpy's ``matmul`` multiplies a stack of tiny matrices by calling BLAS once per matrix, which
costs 55-110 ns a matrix whatever its size: 1.1M products of 3 x 2 by 2 x 3 took 90 ms, of 2 x 2 by
2 x 2 121 ms, where the same products as elementwise passes over the stack -- one multiply per
entry and inner index -- take about a quarter of that. The passes run over blocks of
:data:`BLOCK` matrices, so that each block's strided columns are read from cache, not memory.
The inner index is summed in order, as numpy's own loop sums it: results agree with ``matmul``
to the last bit or within an ulp.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing.errors import ShapeError

#: Matrices per pass: a block of (8192, 3, 3) operands is 0.6 MB, in cache between its passes.
BLOCK = 8192


def matmul(left: NDArray[np.float64], right: NDArray[np.float64], out: NDArray[np.float64] | None = None
           ) -> NDArray[np.float64]:
    """left @ right of stacks (m, i, k) and (m, k, j) -> (m, i, j), entry by entry (module docstring).

    `left` and `right` may be strided views (``np.swapaxes(a, 1, 2)`` multiplies by a transpose
    without a copy); `out`, if given, must not overlap them."""
    m, rows, inner = left.shape
    if right.shape[:2] != (m, inner):
        raise ShapeError(f"stacks of shapes {left.shape} and {right.shape} do not multiply")
    columns = right.shape[2]
    out = np.empty((m, rows, columns)) if out is None else out
    term = np.empty(min(m, BLOCK))
    for lo in range(0, m, BLOCK):
        a, b, c = left[lo : lo + BLOCK], right[lo : lo + BLOCK], out[lo : lo + BLOCK]
        t = term[: len(a)]
        for i in range(rows):
            for j in range(columns):
                entry = np.multiply(a[:, i, 0], b[:, 0, j], out=c[:, i, j])
                for k in range(1, inner):
                    entry += np.multiply(a[:, i, k], b[:, k, j], out=t)
    return out


def gram(a: NDArray[np.float64], weights: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """a' diag(w) a of a stack (m, r, c) with one weight per matrix (m,) -> (m, c, c), symmetric:
    the upper triangle entry by entry (module docstring), mirrored."""
    m, rows, columns = a.shape
    out = np.empty((m, columns, columns))
    term = np.empty(min(m, BLOCK))
    for lo in range(0, m, BLOCK):
        x, c = a[lo : lo + BLOCK], out[lo : lo + BLOCK]
        t = term[: len(x)]
        for i in range(columns):
            for j in range(i, columns):
                entry = np.multiply(x[:, 0, i], x[:, 0, j], out=c[:, i, j])
                for r in range(1, rows):
                    entry += np.multiply(x[:, r, i], x[:, r, j], out=t)
                if weights is not None:
                    entry *= weights[lo : lo + BLOCK]
                if j > i:
                    c[:, j, i] = entry
    return out


def inverse_lower_3x3(lower: NDArray[np.float64]) -> NDArray[np.float64]:
    """L^-1 of a stack of lower-triangular 3 x 3 matrices with nonzero diagonals (n, 3, 3), by
    forward substitution entry by entry (numpy's inverse, LAPACK per matrix: 2.4x as long at 600,000)."""
    inverse = np.zeros_like(lower)
    d0, d1, d2 = (1.0 / lower[:, i, i] for i in range(3))
    inverse[:, 0, 0], inverse[:, 1, 1], inverse[:, 2, 2] = d0, d1, d2
    inverse[:, 1, 0] = -lower[:, 1, 0] * d0 * d1
    inverse[:, 2, 1] = -lower[:, 2, 1] * d1 * d2
    inverse[:, 2, 0] = -(lower[:, 2, 0] * d0 + lower[:, 2, 1] * inverse[:, 1, 0]) * d2
    return inverse
