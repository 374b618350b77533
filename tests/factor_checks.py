"""The Python twin of GTSAM's EXPECT_CORRECT_FACTOR_JACOBIANS, for every factor of the package."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.utils.numerical_derivative import numericalDerivative11


def _read(values: gtsam.Values, key: int) -> tuple[np.ndarray, bool]:
    """The variable at `key` and whether it is stored as a Point3 (else a dynamic Vector)."""
    try:
        return values.atPoint3(key), True
    except RuntimeError:
        return values.atVector(key), False


def _with(values: gtsam.Values, key: int, value: np.ndarray) -> gtsam.Values:
    changed = gtsam.Values(values)
    changed.erase(key)
    if _read(values, key)[1]:
        changed.insertPoint3(key, value)
    else:
        changed.insert(key, value)
    return changed


def assert_factor_jacobians(
    factor: gtsam.NonlinearFactor,
    values: gtsam.Values,
    delta: float | dict[int, float | np.ndarray] = 1e-5,
    rtol: float = 1e-6,
    atol: float = 1e-7,
) -> None:
    """Check the linearised (whitened) Jacobian blocks of `factor` against central differences.

    Every variable of the factor must be a vector space (Point3 / Vector), which is what the
    package's factors use; the differences are taken by ``gtsam.utils.numerical_derivative``.
    `delta` is the difference step, one for all variables or per key: ground points in a local
    frame pass through pyproj, whose round trips are good to ~1e-8 m, so they need a step of
    centimetres, not the default 1e-5; `atol` is relative to the largest Jacobian entry and
    covers the same pyproj noise (~1e-8 m over a 0.1 m difference). A per-key array gives one
    step per component, for variables of mixed units (metres and radians).
    """
    linear = factor.linearize(values)
    assert isinstance(linear, gtsam.JacobianFactor)
    full, b = linear.jacobian()
    np.testing.assert_allclose(-b, factor.whitenedError(values), rtol=1e-12, atol=1e-12)
    offset = 0
    for key in factor.keys():
        x0 = _read(values, key)[0]
        step = delta.get(key, 1e-5) if isinstance(delta, dict) else delta
        if np.ndim(step):
            columns = []
            for c, h in enumerate(np.asarray(step, dtype=float)):
                direction = np.eye(x0.size)[c]
                column = numericalDerivative11(
                    lambda t, k=key, d=direction: factor.whitenedError(_with(values, k, x0 + t[0] * d)), np.zeros(1), h)
                columns.append(column[:, 0])
            numeric = np.column_stack(columns)
        else:
            numeric = numericalDerivative11(lambda x, k=key: factor.whitenedError(_with(values, k, x)), x0, step)
        analytic = full[:, offset : offset + x0.size]
        scale = np.max(np.abs(numeric)) or 1.0
        np.testing.assert_allclose(analytic, numeric, rtol=rtol, atol=atol * scale, err_msg=f"key {gtsam.DefaultKeyFormatter(key)}")
        offset += x0.size
    assert offset == full.shape[1]
