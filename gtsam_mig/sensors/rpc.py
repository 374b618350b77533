"""The RPC00B rational polynomial camera: ground-to-image, partials, image-to-ground at a height.

Normalised ground coordinates L = (lon - LONG_OFF) / LONG_SCALE, P = (lat - LAT_OFF) / LAT_SCALE,
H = (h - HEIGHT_OFF) / HEIGHT_SCALE give line = (Num_L / Den_L) LINE_SCALE + LINE_OFF and
sample = (Num_S / Den_S) SAMP_SCALE + SAMP_OFF, each a ratio of cubics with the 20 RPC00B terms

    1 L P H LP LH PH L^2 P^2 H^2 PLH L^3 LP^2 LH^2 L^2P P^3 PH^2 L^2H P^2H H^3

(NGA STDI-0002, RPC00B; the order GDAL, DigitalGlobe and Airbus DIMAP use). Image coordinates
are returned as (x, y) = (sample, line), zero-based at the centre of the first pixel, the order
of every sensor in the package. The ground frame is geographic (lon, lat, ellipsoidal h).

The error fields follow RPC00B: ERR_BIAS and ERR_RAND are RMS errors in metres per horizontal
axis, -1 when unknown (:mod:`gtsam_mig.sensors.rpc_error` turns them into covariances).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.errors import ConvergenceError, DegenerateGeometryError, InputError, OutsideImageError
from gtsam_mig.frames import GEODETIC
from gtsam_mig.sensors.base import Projection, SensorModel
from gtsam_mig.validation import finite_array

#: |denominator| below which a rational polynomial counts as singular at a point.
MIN_DENOMINATOR = 1e-6
#: Normalised coordinates beyond this magnitude are outside the RPC's fitted volume.
VALIDITY_LIMIT = 1.1


class RPCValidityWarning(UserWarning):
    """A ground point lies outside the RPC's validity box (|normalised coordinate| > 1.1)."""


#: Exponents (of L, P, H) of the 20 RPC00B terms, in order.
_EXPONENTS = np.array([
    (0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (2, 0, 0), (0, 2, 0), (0, 0, 2),
    (1, 1, 1), (3, 0, 0), (1, 2, 0), (1, 0, 2), (2, 1, 0), (0, 3, 0), (0, 1, 2), (2, 0, 1), (0, 2, 1), (0, 0, 3),
])


def _derivative_matrices() -> NDArray[np.float64]:
    """D (3, 20, 20) with d(terms)/d(L, P, H)[g] = D[g] @ terms: a derivative of a cubic term is a
    multiple of a term of lower degree, itself one of the 20."""
    index = {tuple(e): t for t, e in enumerate(_EXPONENTS)}
    d = np.zeros((3, 20, 20))
    for t, e in enumerate(_EXPONENTS):
        for g in range(3):
            if e[g]:
                lower = e.copy()
                lower[g] -= 1
                d[g, t, index[tuple(lower)]] = e[g]
    return d


_DERIVATIVES = _derivative_matrices()


def _terms(l: NDArray[np.float64], p: NDArray[np.float64], h: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 20 RPC00B monomials (20, m)."""
    out = np.empty((20, len(l)))
    out[0] = 1.0
    out[1], out[2], out[3] = l, p, h
    out[4], out[5], out[6] = l * p, l * h, p * h
    out[7], out[8], out[9] = l * l, p * p, h * h
    out[10] = out[4] * h
    out[11], out[12], out[13] = out[7] * l, l * out[8], l * out[9]
    out[14], out[15], out[16] = out[7] * p, out[8] * p, p * out[9]
    out[17], out[18], out[19] = out[7] * h, out[8] * h, out[9] * h
    return out


@dataclass(frozen=True)
class RPCCoefficients:
    """An RPC00B model's numbers.

    Attributes
    ----------
    line_num, line_den, samp_num, samp_den : (20,)
    line_offset, line_scale, samp_offset, samp_scale : float
        Pixels (zero-based line / sample).
    lat_offset, lat_scale, lon_offset, lon_scale : float
        Degrees.
    height_offset, height_scale : float
        Metres above the ellipsoid.
    err_bias, err_rand : float or None
        RPC00B ERR_BIAS / ERR_RAND (m, RMS per horizontal axis); None when the file says -1
        or has no such field.
    """

    line_num: NDArray[np.float64]
    line_den: NDArray[np.float64]
    samp_num: NDArray[np.float64]
    samp_den: NDArray[np.float64]
    line_offset: float
    line_scale: float
    samp_offset: float
    samp_scale: float
    lat_offset: float
    lat_scale: float
    lon_offset: float
    lon_scale: float
    height_offset: float
    height_scale: float
    err_bias: float | None = None
    err_rand: float | None = None

    def __post_init__(self) -> None:
        for name in ("line_num", "line_den", "samp_num", "samp_den"):
            object.__setattr__(self, name, finite_array(getattr(self, name), (20,), name))
        for name in ("line_offset", "line_scale", "samp_offset", "samp_scale", "lat_offset", "lat_scale",
                     "lon_offset", "lon_scale", "height_offset", "height_scale"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise InputError(f"RPC {name} is not finite")
            object.__setattr__(self, name, value)
        for name in ("line_scale", "samp_scale", "lat_scale", "lon_scale", "height_scale"):
            if getattr(self, name) == 0:
                raise InputError(f"RPC {name} is zero")
        for name in ("err_bias", "err_rand"):
            value = getattr(self, name)
            if value is not None and (not np.isfinite(value) or value < 0):
                raise InputError(f"RPC {name} must be a non-negative number or unknown (None), got {value}")


class RPCModel(SensorModel):
    """A ground-to-image function from RPC00B coefficients.

    Parameters
    ----------
    coefficients : RPCCoefficients
    validity : {"warn", "raise", "ignore"}
        What to do with ground points outside the RPC's normalised validity box
        (|L|, |P| or |H| > 1.1): extrapolating a cubic fit is unreliable.
    name : str

    Notes
    -----
    The RPC has no adjustable parameters of its own; :mod:`gtsam_mig.sensors.rpc_error` adds
    image-space bias parameters. Here ``n_parameters`` is 0 and the parameter covariance empty.
    """

    crs = GEODETIC

    def __init__(self, coefficients: RPCCoefficients, validity: str = "warn", name: str = ""):
        if validity not in ("warn", "raise", "ignore"):
            raise InputError(f"validity must be 'warn', 'raise' or 'ignore', got {validity!r}")
        self.coefficients = coefficients
        self.validity = validity
        self.name = name

    @property
    def n_parameters(self) -> int:
        return 0

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return np.zeros((0, 0))

    @property
    def reference_height(self) -> float:
        return self.coefficients.height_offset

    def normalise(self, ground: ArrayLike) -> NDArray[np.float64]:
        """(lon, lat, h) (m, 3) -> normalised (L, P, H) (3, m), checked against the validity box."""
        g = finite_array(np.atleast_2d(ground), (None, 3), "ground points (lon, lat, h)")
        c = self.coefficients
        normal = np.stack([
            (g[:, 0] - c.lon_offset) / c.lon_scale,
            (g[:, 1] - c.lat_offset) / c.lat_scale,
            (g[:, 2] - c.height_offset) / c.height_scale,
        ])
        outside = np.any(np.abs(normal) > VALIDITY_LIMIT, axis=0)
        if np.any(outside) and self.validity != "ignore":
            point = g[int(np.argmax(outside))]
            message = (f"ground point (lon {point[0]:.6f}, lat {point[1]:.6f}, h {point[2]:.1f}) lies outside the "
                       f"RPC validity box of {self.name or 'the image'} (normalised |coordinate| > {VALIDITY_LIMIT})")
            if self.validity == "raise":
                raise OutsideImageError(message)
            warnings.warn(message, RPCValidityWarning, stacklevel=3)
        return normal

    def _polynomials(self) -> NDArray[np.float64]:
        """(16, 20): rows samp_num, samp_den, line_num, line_den, then their d/dL, d/dP, d/dH
        (coefficients times the derivative matrices), so that one product with the terms gives
        every polynomial and partial."""
        if getattr(self, "_polynomial_rows", None) is None:
            c = self.coefficients
            values = np.stack([c.samp_num, c.samp_den, c.line_num, c.line_den])
            self._polynomial_rows = np.concatenate([values] + [values @ _DERIVATIVES[g] for g in range(3)])
        return self._polynomial_rows

    def _evaluate(self, normal: NDArray[np.float64], with_partials: bool) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        c = self.coefficients
        terms = _terms(*normal)
        rows = self._polynomials() if with_partials else self._polynomials()[:4]
        values = rows @ terms
        small = np.abs(values[[1, 3]]) < MIN_DENOMINATOR
        if np.any(small):
            raise DegenerateGeometryError(
                f"an RPC denominator of {self.name or 'the image'} is near zero ({np.abs(values[[1, 3]]).min():.2e}) at the ground point"
            )
        x = values[0] / values[1] * c.samp_scale + c.samp_offset
        y = values[2] / values[3] * c.line_scale + c.line_offset
        image = np.column_stack([x, y])
        if not with_partials:
            return image, None
        partials = np.empty((len(x), 2, 3))
        scales = np.array([c.lon_scale, c.lat_scale, c.height_scale])
        for row, scale in ((0, c.samp_scale), (1, c.line_scale)):
            n_val, d_val = values[2 * row], values[2 * row + 1]
            dn, dd = values[4 + 2 * row :: 4], values[5 + 2 * row :: 4]   # (3, m) d/d(L, P, H)
            partials[:, row, :] = (scale * (dn * d_val - n_val * dd) / d_val**2 / scales[:, None]).T
        return image, partials

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        self.checked_parameters(parameters)
        image, partials = self._evaluate(self.normalise(ground), with_partials=True)
        return Projection(image, partials, np.zeros((len(image), 2, 0)))

    def ground_to_image(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        array = np.asarray(ground, dtype=float)
        image, _ = self._evaluate(self.normalise(np.atleast_2d(array)), with_partials=False)
        return image[0] if array.ndim == 1 else image

    def image_to_ground(
        self, image: ArrayLike, height: float, parameters: ArrayLike | None = None, tolerance: float = 1e-6
    ) -> NDArray[np.float64]:
        """Newton's method on (lon, lat) at ellipsoidal `height`, from the RPC's offsets.

        `tolerance` is in pixels: a micro-pixel is far below any use and well above the rounding
        floor (an ulp of a longitude is ~1e-14 deg, ~4e-9 pixel at 3e5 pixels per degree).

        Raises
        ------
        ConvergenceError
            When the image point is not reached to `tolerance` pixels in 30 iterations.
        """
        target = finite_array(image, (2,), "image point")
        c = self.coefficients
        ground = np.array([[c.lon_offset, c.lat_offset, float(height)]])
        for _ in range(30):
            projection = self.project(ground)
            residual = target - projection.image[0]
            if np.max(np.abs(residual)) < tolerance:
                return ground[0]
            step = np.linalg.solve(projection.ground_partials[0][:, :2], residual)
            ground[0, :2] += step
        raise ConvergenceError(f"RPC image-to-ground did not converge for image point {target.tolist()} at h = {height}")
