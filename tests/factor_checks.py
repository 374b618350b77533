"""The Python twin of GTSAM's EXPECT_CORRECT_FACTOR_JACOBIANS, for every factor of the package."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import numericalDerivative11


def _with(values: gtsam.Values, key: int, value: np.ndarray) -> gtsam.Values:
    changed = gtsam.Values(values)
    changed.update(key, value)
    return changed


def assert_factor_jacobians(
    factor: gtsam.NonlinearFactor,
    values: gtsam.Values,
    delta: float = 1e-5,
    rtol: float = 1e-6,
    atol: float = 1e-9,
) -> None:
    """Check the linearised (whitened) Jacobian blocks of `factor` against central differences.

    Every variable of the factor must be a vector space (Point3 / Vector), which is what the
    package's factors use; the differences are taken by ``gtsam.utils.numerical_derivative``.
    """
    linear = factor.linearize(values)
    assert isinstance(linear, gtsam.JacobianFactor)
    full, b = linear.jacobian()
    np.testing.assert_allclose(-b, factor.whitenedError(values), rtol=1e-12, atol=1e-12)
    offset = 0
    for key in factor.keys():
        x0 = values.atVector(key)
        numeric = numericalDerivative11(lambda x, k=key: factor.whitenedError(_with(values, k, x)), x0, delta)
        analytic = full[:, offset : offset + x0.size]
        scale = np.max(np.abs(numeric)) or 1.0
        np.testing.assert_allclose(analytic, numeric, rtol=rtol, atol=atol * scale, err_msg=f"key {gtsam.DefaultKeyFormatter(key)}")
        offset += x0.size
    assert offset == full.shape[1]
