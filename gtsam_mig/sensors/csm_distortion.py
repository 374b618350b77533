"""Focal-plane lens distortion of the usgscsm camera models: the ISD's ``optical_distortion``.

Two of usgscsm's models (its ``Distortion.cpp``), in focal-plane millimetres, both mapping
between the *distorted* coordinates d (where the detector sees a ray) and the *undistorted* ones u
(the pinhole projection):

* ``radial`` (coefficients k0, k1, k2; MRO CTX's INS-74021_OD_K): removal is explicit,
  u = d (1 - (k0 + k1 r^2 + k2 r^4)) with r = |d|; application solves that for d, which is
  radial: d = u / (1 - dr(r)) with r the root of r (1 - dr(r)) = |u|, found here by Newton's
  method on r (usgscsm iterates the same equation by fixed point). Far off the focal plane
  (CTX: |u| > ~70 mm, twice the array) the polynomial has no inverse; there, as in usgscsm, the
  point is left undistorted (d = u), which keeps the line search of a distant ground point going.
* ``transverse`` (10 x and 10 y coefficients, ISIS's "transverse" cameras): application is
  explicit, d = (sum_i a_i f_i(u), sum_i b_i f_i(u)) over the cubic monomials
  f = (1, x, y, x^2, xy, y^2, x^3, x^2 y, x y^2, y^3); removal solves it by Newton's method.

Each model gives its application's 2x2 Jacobian dd/du, which the sensor partials need. Other
distortion models an ISD may name (kaguyalism, dawnfc, lrolrocnac, cahvor, lunarorbiter, radtan,
kplo_shadowcam) are refused by :func:`distortion_from_isd`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing.errors import ConvergenceError, FileFormatError

#: The distortion models this module implements, by their ISD names.
SUPPORTED_DISTORTIONS = ("radial", "transverse")
#: Newton iterations stop when the step is below this (mm; 1e-12 mm is ~1e-10 CTX pixel).
DISTORTION_TOLERANCE = 1e-12
DISTORTION_ITERATIONS = 30


@dataclass(frozen=True)
class RadialDistortion:
    """usgscsm's ``radial`` model: u = d (1 - (k0 + k1 r^2 + k2 r^4)), r = |d| (mm)."""

    coefficients: tuple[float, float, float]

    def _fraction(self, r2: NDArray[np.float64]) -> NDArray[np.float64]:
        k0, k1, k2 = self.coefficients
        return k0 + r2 * (k1 + r2 * k2)

    def remove(self, d: NDArray[np.float64]) -> NDArray[np.float64]:
        """Undistorted focal-plane points u (m, 2) of distorted points d (m, 2)."""
        return d * (1.0 - self._fraction(np.sum(d * d, axis=1)))[:, None]

    def apply(self, u: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distorted points d (m, 2) of undistorted u (m, 2) and the Jacobians dd/du (m, 2, 2)."""
        k0, k1, k2 = self.coefficients
        rp = np.sqrt(np.sum(u * u, axis=1))
        r = rp.copy()
        with np.errstate(all="ignore"):
            for _ in range(DISTORTION_ITERATIONS):
                # phi(r) = r (1 - k0 - k1 r^2 - k2 r^4) - rp
                phi = r * (1.0 - self._fraction(r * r)) - rp
                slope = 1.0 - k0 - 3.0 * k1 * r * r - 5.0 * k2 * r**4
                step = phi / slope
                r = r - step
                if np.all(np.abs(step) < DISTORTION_TOLERANCE):
                    break
            slope = 1.0 - k0 - 3.0 * k1 * r * r - 5.0 * k2 * r**4
            valid = (
                np.isfinite(r)
                & (np.abs(r * (1.0 - self._fraction(r * r)) - rp) < 1e3 * DISTORTION_TOLERANCE)
                & (slope > 0)
            )
        d = u / np.where(valid, 1.0 - self._fraction(r * r), 1.0)[:, None]
        jacobian = np.broadcast_to(np.eye(2), (len(u), 2, 2)).copy()
        if np.any(valid):
            jacobian[valid] = np.linalg.inv(self._removal_jacobian(d[valid]))
        return d, jacobian

    def _removal_jacobian(self, d: NDArray[np.float64]) -> NDArray[np.float64]:
        """du/dd (m, 2, 2): (1 - dr) I - d (d dr/dd)^T with d dr/dd = (2 k1 + 4 k2 r^2) d."""
        _, k1, k2 = self.coefficients
        r2 = np.sum(d * d, axis=1)
        ddr = (2.0 * k1 + 4.0 * k2 * r2)[:, None, None] * d[:, None, :]
        return (1.0 - self._fraction(r2))[:, None, None] * np.eye(2) - d[:, :, None] * ddr


@dataclass(frozen=True)
class TransverseDistortion:
    """usgscsm's ``transverse`` model: d = (a . f(u), b . f(u)) over the cubic monomials f."""

    x_coefficients: tuple[float, ...]
    y_coefficients: tuple[float, ...]

    def _matrix(self) -> NDArray[np.float64]:
        return np.array([self.x_coefficients, self.y_coefficients])

    def apply(self, u: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distorted points d (m, 2) of undistorted u (m, 2) and the Jacobians dd/du (m, 2, 2)."""
        x, y = u[:, 0], u[:, 1]
        one, zero = np.ones_like(x), np.zeros_like(x)
        f = np.stack([one, x, y, x * x, x * y, y * y, x**3, x * x * y, x * y * y, y**3], axis=1)
        fx = np.stack([zero, one, zero, 2 * x, y, zero, 3 * x * x, 2 * x * y, y * y, zero], axis=1)
        fy = np.stack([zero, zero, one, zero, x, 2 * y, zero, x * x, 2 * x * y, 3 * y * y], axis=1)
        c = self._matrix()
        return f @ c.T, np.stack([fx @ c.T, fy @ c.T], axis=2)

    def remove(self, d: NDArray[np.float64]) -> NDArray[np.float64]:
        """Undistorted points u (m, 2) of distorted d (m, 2), by Newton's method from u = d."""
        u = d.copy()
        for _ in range(DISTORTION_ITERATIONS):
            value, jacobian = self.apply(u)
            step = np.linalg.solve(jacobian, (value - d)[:, :, None])[:, :, 0]
            u = u - step
            if np.all(np.abs(step) < DISTORTION_TOLERANCE):
                return u
        raise ConvergenceError("transverse distortion: removing the distortion did not converge")


Distortion = RadialDistortion | TransverseDistortion


def distortion_from_isd(optical_distortion: object, source: str | None = None) -> Distortion:
    """The distortion model of an ISD's ``optical_distortion`` object.

    ``{"radial": {"coefficients": [k0, k1, k2]}}`` or ``{"transverse": {"x": [...], "y": [...]}}``
    (up to 10 coefficients each, missing ones zero, as usgscsm pads them).

    Raises
    ------
    FileFormatError
        For a model other than radial or transverse, or malformed coefficients.
    """
    if not isinstance(optical_distortion, Mapping) or len(optical_distortion) != 1:
        raise FileFormatError("optical_distortion must be an object naming exactly one distortion model", source)
    ((name, body),) = optical_distortion.items()
    if name not in SUPPORTED_DISTORTIONS:
        raise FileFormatError(
            f"optical_distortion {name!r} is not supported (supported: {', '.join(SUPPORTED_DISTORTIONS)})", source
        )
    if not isinstance(body, Mapping):
        raise FileFormatError(f"optical_distortion.{name} must be an object", source)

    def numbers(key: str, most: int) -> tuple[float, ...]:
        if key not in body:
            raise FileFormatError(f"optical_distortion.{name} has no {key!r}", source)
        try:
            values = np.asarray(body[key], dtype=float)
        except (TypeError, ValueError) as exc:
            raise FileFormatError(f"optical_distortion.{name}.{key} must be numbers", source) from exc
        if values.ndim != 1 or not 1 <= len(values) <= most or not np.all(np.isfinite(values)):
            raise FileFormatError(f"optical_distortion.{name}.{key} must be 1 to {most} finite numbers", source)
        return tuple(np.pad(values, (0, most - len(values))).tolist())

    if name == "radial":
        return RadialDistortion(numbers("coefficients", 3))  # type: ignore[arg-type]
    return TransverseDistortion(numbers("x", 10), numbers("y", 10))
