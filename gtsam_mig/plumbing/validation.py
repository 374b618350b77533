"""Checks applied to every array that enters the package, raising :mod:`gtsam_mig.plumbing.errors`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import CovarianceError, InputError, NonFiniteError, ShapeError

#: Relative tolerance for the symmetry test of a covariance matrix.
SYMMETRY_RTOL = 1e-9


def finite_array(value: ArrayLike, shape: Sequence[int | None], name: str) -> NDArray[np.float64]:
    """Return `value` as a float array of `shape` (``None`` = any length), all entries finite.

    Raises
    ------
    ShapeError
        When the shape does not match, or the entries are not numbers (booleans and strings are
        refused rather than converted).
    NonFiniteError
        When any entry is NaN or infinite.
    """
    try:
        raw = np.asarray(value)
        if raw.dtype.kind in "bUSV":  # True/False or "1.5" would otherwise be read as numbers
            raise TypeError("booleans are not numbers" if raw.dtype.kind == "b" else "strings are not numbers")
        array = np.asarray(raw, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be numeric, got {type(value).__name__}: {exc}") from exc
    if array.ndim != len(shape) or any(
        want is not None and have != want for have, want in zip(array.shape, shape)
    ):
        wanted = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name} must have shape {wanted}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise NonFiniteError(f"{name} contains NaN or infinite values")
    return array


def covariance_matrix(
    value: ArrayLike, size: int, name: str, *, allow_singular: bool = False
) -> NDArray[np.float64]:
    """Return a finite, symmetric, positive definite (or semidefinite) ``size x size`` matrix.

    Parameters
    ----------
    allow_singular : bool
        Accept positive *semi*definite matrices (e.g. a zero measurement covariance).

    Raises
    ------
    ShapeError, NonFiniteError
        As :func:`finite_array`.
    CovarianceError
        When the matrix is not symmetric or not positive (semi)definite.
    """
    matrix = finite_array(value, (size, size), name)
    scale = max(float(np.max(np.abs(matrix))), np.finfo(float).tiny)
    if not np.allclose(matrix, matrix.T, rtol=0.0, atol=SYMMETRY_RTOL * scale):
        raise CovarianceError(f"{name} is not symmetric")
    matrix = 0.5 * (matrix + matrix.T)
    kind = "positive semidefinite" if allow_singular else "positive definite"
    diagonal = np.diag(matrix)
    if np.any(diagonal < 0) or (not allow_singular and np.any(diagonal <= 0)):
        raise CovarianceError(f"{name} is not {kind}: a diagonal entry is {diagonal.min():.3e}")
    # Test the correlation matrix, so parameters of very different units (m and rad) compare.
    used = diagonal > 0
    if np.any(matrix[~used]):
        raise CovarianceError(f"{name} is not {kind}: a zero variance has non-zero covariances")
    root = np.sqrt(diagonal[used])
    correlation = matrix[np.ix_(used, used)] / np.outer(root, root)
    smallest = np.linalg.eigvalsh(correlation)[0] if used.any() else 1.0
    if smallest <= (-1e-12 if allow_singular else 1e-12):
        raise CovarianceError(f"{name} is not {kind} (smallest eigenvalue of its correlation matrix {smallest:.3e})")
    return matrix


def positive_sigmas(value: ArrayLike, size: int | None, name: str) -> NDArray[np.float64]:
    """Return a vector of strictly positive, finite standard deviations."""
    sigmas = finite_array(value, (size,), name)
    if np.any(sigmas <= 0):
        raise CovarianceError(f"{name} must be strictly positive, got {sigmas[sigmas <= 0]}")
    return sigmas


def finite_number(value: object, name: str, *, minimum: float | None = None, strict: bool = False) -> float:
    """`value` as a finite float (not a bool or string), at least `minimum` (above it if `strict`).

    Raises
    ------
    InputError
        Not a number, not finite, or below the bound (e.g. a negative sigma, which squaring
        would otherwise silently accept).
    """
    if isinstance(value, (bool, np.bool_, str, bytes)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if not np.isfinite(number):
        raise NonFiniteError(f"{name} must be finite, got {number}")
    if minimum is not None and (number < minimum or (strict and number == minimum)):
        raise InputError(f"{name} must be {'>' if strict else '>='} {minimum:g}, got {number:g}")
    return number


def index_array(value: ArrayLike, size: int, name: str, *, distinct: bool = False) -> NDArray[np.intp]:
    """`value` as a 1-D array of integer indices into a sequence of `size` items.

    Integral floats (2.0) are accepted; 1.5, booleans, negative indices (which numpy would count
    from the end) and indices >= `size` are refused.

    Raises
    ------
    InputError
        As above, or repeated indices when `distinct`.
    """
    raw = np.asarray(value)
    if raw.dtype.kind == "b" or (raw.dtype.kind not in "iuf" and raw.size):
        raise InputError(f"{name} must be integer indices, got {raw.dtype} values")
    flat = raw.ravel()
    if raw.dtype.kind == "f" and not np.all(np.isfinite(flat) & (flat == np.round(flat))):
        bad = flat[~(np.isfinite(flat) & (flat == np.round(flat)))][0]
        raise InputError(f"{name} must be integer indices, got {bad}")
    indices = flat.astype(np.intp)
    if indices.size and (indices.min() < 0 or indices.max() >= size):
        bad = indices[(indices < 0) | (indices >= size)][0]
        raise InputError(f"{name}: index {bad} is outside 0..{size - 1}")
    if distinct and len(np.unique(indices)) != indices.size:
        raise InputError(f"{name} must be distinct")
    return indices
