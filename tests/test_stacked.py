"""Entry-by-entry products of stacks of small matrices (gtsam_mig.plumbing.stacked) against numpy."""

import numpy as np
import pytest

from gtsam_mig.plumbing import stacked
from gtsam_mig.plumbing.errors import ShapeError


@pytest.mark.parametrize("shapes", [((2, 3), (3, 3)), ((3, 2), (2, 3)), ((2, 2), (2, 2)), ((3, 3), (3, 2)), ((1, 4), (4, 5))])
def test_matmul_is_numpys_product(shapes):
    rng = np.random.default_rng(7)
    m = 2 * stacked.BLOCK + 17  # blocks, and a short last one
    left, right = rng.normal(size=(m,) + shapes[0]), rng.normal(size=(m,) + shapes[1])
    expected = np.einsum("mik,mkj->mij", left, right)
    assert np.allclose(stacked.matmul(left, right), expected, rtol=0, atol=1e-14)


def test_matmul_by_a_transposed_view_and_into_a_given_array():
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(1000, 2, 3)), rng.normal(size=(1000, 2, 2))
    out = np.full((1000, 3, 2), np.nan)
    result = stacked.matmul(np.swapaxes(a, 1, 2), b, out=out)
    assert result is out
    assert np.allclose(out, np.swapaxes(a, 1, 2) @ b, rtol=0, atol=1e-14)


def test_matmul_refuses_stacks_that_do_not_multiply():
    with pytest.raises(ShapeError, match="do not multiply"):
        stacked.matmul(np.zeros((5, 2, 3)), np.zeros((5, 2, 3)))
    with pytest.raises(ShapeError):
        stacked.matmul(np.zeros((5, 2, 3)), np.zeros((4, 3, 3)))


def test_gram_is_the_weighted_symmetric_product():
    rng = np.random.default_rng(9)
    m = stacked.BLOCK + 3
    a, w = rng.normal(size=(m, 2, 3)), rng.uniform(0, 2, size=m)
    plain, weighted = stacked.gram(a), stacked.gram(a, w)
    assert np.allclose(plain, np.swapaxes(a, 1, 2) @ a, rtol=0, atol=1e-14)
    assert np.allclose(weighted, np.swapaxes(a, 1, 2) @ (w[:, None, None] * a), rtol=0, atol=1e-14)
    assert np.array_equal(weighted, np.swapaxes(weighted, 1, 2))  # mirrored exactly


def test_inverse_of_lower_triangular_matrices():
    rng = np.random.default_rng(10)
    a = rng.normal(size=(500, 3, 3))
    lower = np.linalg.cholesky(a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3))
    inverse = stacked.inverse_lower_3x3(lower)
    assert np.allclose(inverse @ lower, np.eye(3), rtol=0, atol=1e-10)
    assert np.allclose(inverse, np.linalg.inv(lower), rtol=1e-12, atol=1e-12)
    assert np.all(np.triu(inverse, 1) == 0.0)
