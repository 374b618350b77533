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
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.geodesy.frames import GEODETIC
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import ConvergenceError, DegenerateGeometryError, InputError, OutsideImageError
from gtsam_mig.plumbing.validation import finite_array
from gtsam_mig.sensors.base import Projection, SensorModel

#: |denominator| below which a rational polynomial counts as singular at a point.
MIN_DENOMINATOR = 1e-6
#: Normalised coordinates beyond this magnitude are outside the RPC's fitted volume.
VALIDITY_LIMIT = 1.1


class RPCValidityWarning(UserWarning):
    """A ground point lies outside the RPC's validity box (|normalised coordinate| > 1.1)."""


def _terms(l: NDArray[np.float64], p: NDArray[np.float64], h: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 20 RPC00B monomials (20, m), each cubic as a product of a quadratic one."""
    out = np.empty((20, len(l)))
    out[0], out[1], out[2], out[3] = 1.0, l, p, h
    out[4], out[5], out[6] = l * p, l * h, p * h
    out[7], out[8], out[9] = l * l, p * p, h * h
    out[10], out[11], out[12], out[13] = out[4] * h, out[7] * l, l * out[8], l * out[9]
    out[14], out[15], out[16] = out[7] * p, out[8] * p, p * out[9]
    out[17], out[18], out[19] = out[7] * h, out[8] * h, out[9] * h
    return out


def _derivative_maps() -> NDArray[np.float64]:
    """d(monomial k)/d(L, P, H) as combinations of the first ten (degree <= 2) monomials: (3, 20, 10).

    A polynomial's gradient is then its coefficients times this map, applied to ten monomials
    already computed for the value: three small matrix products instead of 60 monomials.
    """
    maps = np.zeros((3, 20, 10))
    # (monomial, derivative monomial, factor) per axis, in the order of _terms.
    d_l = [(1, 0, 1), (4, 2, 1), (5, 3, 1), (7, 1, 2), (10, 6, 1), (11, 7, 3), (12, 8, 1), (13, 9, 1), (14, 4, 2), (17, 5, 2)]
    d_p = [(2, 0, 1), (4, 1, 1), (6, 3, 1), (8, 2, 2), (10, 5, 1), (12, 4, 2), (14, 7, 1), (15, 8, 3), (16, 9, 1), (18, 6, 2)]
    d_h = [(3, 0, 1), (5, 1, 1), (6, 2, 1), (9, 3, 2), (10, 4, 1), (13, 5, 2), (16, 6, 2), (17, 7, 1), (18, 8, 1), (19, 9, 3)]
    for axis, entries in enumerate((d_l, d_p, d_h)):
        for k, j, factor in entries:
            maps[axis, k, j] = factor
    return maps


_DERIVATIVES = _derivative_maps()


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
            if not np.any(getattr(self, name)):
                kind = "numerator: the image coordinate would not depend on the ground" if "num" in name else "denominator"
                raise InputError(f"RPC {name.upper()} coefficients are all zero (a degenerate {kind})")
        for name in ("line_offset", "line_scale", "samp_offset", "samp_scale", "lat_offset", "lat_scale",
                     "lon_offset", "lon_scale", "height_offset", "height_scale"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise InputError(f"RPC {name} is not finite")
            object.__setattr__(self, name, value)
        for name in ("line_scale", "samp_scale", "lat_scale", "lon_scale", "height_scale"):
            if getattr(self, name) == 0:
                raise InputError(f"RPC {name} is zero")
        for name, limit in (("lat_offset", 90.0), ("lon_offset", 180.0)):  # RPC00B's ranges
            if abs(getattr(self, name)) > limit:
                raise InputError(f"RPC {name} {getattr(self, name)} is outside [-{limit:g}, {limit:g}] degrees")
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

    @cached_property
    def _polynomials(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The four polynomials (samp num, samp den, line num, line den) as rows (4, 20), and their
        gradients over the degree-2 monomials (3 axes x 4 polynomials, 10)."""
        c = self.coefficients
        rows = np.stack([c.samp_num, c.samp_den, c.line_num, c.line_den])
        return rows, np.concatenate([rows @ _DERIVATIVES[axis] for axis in range(3)])

    def _evaluate(self, normal: NDArray[np.float64], with_partials: bool) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        c = self.coefficients
        rows, gradient_rows = self._polynomials
        terms = _terms(*normal)
        # einsum, not matmul: OpenBLAS threads a (4 x 20) @ (20 x m) product, and on a busy
        # machine its thread start-up costs ~10x the product itself.
        values = np.einsum("kj,jm->km", rows, terms)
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
        gradients = np.einsum("kj,jm->km", gradient_rows, terms[:10]).reshape(3, 4, -1)  # axis, polynomial, point
        numerators, denominators = values[[0, 2]], values[[1, 3]]
        image_scales = np.array([c.samp_scale, c.line_scale])[:, None]
        ground_scales = np.array([c.lon_scale, c.lat_scale, c.height_scale])[:, None, None]
        # Quotient rule, (3 axes, 2 image coordinates, m).
        quotient = (gradients[:, [0, 2]] * denominators - numerators * gradients[:, [1, 3]]) / denominators**2
        partials = np.ascontiguousarray((quotient * (image_scales / ground_scales)).transpose(2, 1, 0))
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
        DegenerateGeometryError
            When the RPC's horizontal partials are singular on the way.
        """
        target = finite_array(image, (2,), "image point")
        c = self.coefficients
        ground = np.array([[c.lon_offset, c.lat_offset, float(height)]])
        for _ in range(30):
            projection = self.project(ground)
            residual = target - projection.image[0]
            if np.max(np.abs(residual)) < tolerance:
                return ground[0]
            horizontal = projection.ground_partials[0][:, :2]
            if abs(np.linalg.det(horizontal)) <= 1e-12 * np.sum(horizontal**2):
                raise DegenerateGeometryError(
                    f"the RPC of {self.name or 'the image'} does not vary with longitude and latitude at "
                    f"{ground[0].tolist()}: its horizontal ground partials are singular"
                )
            step = np.linalg.solve(horizontal, residual)
            ground[0, :2] += step
            if self._lost(ground)[0]:
                raise ConvergenceError(self._diverged(target, height))
        raise ConvergenceError(f"RPC image-to-ground did not converge for image point {target.tolist()} at h = {height}")

    def _lost(self, ground: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Newton iterates that left for good: non-finite, or 1000 validity boxes from the RPC's centre."""
        c = self.coefficients
        # By columns, without reductions over an axis of 2 or 3 (the Newton loop's largest
        # bookkeeping cost otherwise); a NaN or infinite coordinate fails the comparisons.
        with np.errstate(invalid="ignore", over="ignore"):
            near = (np.abs(ground[:, 0] - c.lon_offset) < 1e3 * abs(c.lon_scale)) & (
                np.abs(ground[:, 1] - c.lat_offset) < 1e3 * abs(c.lat_scale))
        return ~(near & np.isfinite(ground[:, 2]))

    def _diverged(self, image: NDArray[np.float64], height: float) -> str:
        return (f"RPC image-to-ground of {self.name or 'the image'} diverged for image point {image.tolist()} at h = {height}: "
                "no ground point near the RPC's validity box projects there (a pixel far outside the image?)")

    def image_to_ground_many(self, images: ArrayLike, height: float, tolerance: float = 1e-6) -> NDArray[np.float64]:
        """:meth:`image_to_ground` of (m, 2) image points at one `height`: the same Newton
        iteration for all points at once, each stopping when it reaches `tolerance` pixels.

        Raises
        ------
        ConvergenceError
            Naming the first image point not reached in 30 iterations.
        """
        return self.image_to_ground_many_with_partials(images, height, tolerance)[0]

    def image_to_ground_many_with_partials(
        self, images: ArrayLike, height: float, tolerance: float = 1e-6
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`image_to_ground_many` and the ground partials at the points found: those of
        the Newton iteration's last evaluation, which is at them (no evaluation more).

        Every point starts at the RPC's offsets, so the first evaluation is of one point, shared.
        """
        targets = finite_array(images, (None, 2), "image points")
        c = self.coefficients
        m = len(targets)
        ground = np.tile([c.lon_offset, c.lat_offset, float(height)], (m, 1))
        partials = np.empty((m, 2, 3))
        if not m:
            return ground, partials
        # Until some point converges every row is active: whole arrays, no gathers and scatters.
        active: slice | NDArray[np.intp] = slice(None)
        first = self.project(ground[:1])
        image, b = np.broadcast_to(first.image, (m, 2)), np.broadcast_to(first.ground_partials, (m, 2, 3))
        limits = np.array([c.lon_offset, c.lat_offset, 1e3 * abs(c.lon_scale), 1e3 * abs(c.lat_scale), tolerance])
        for iteration in range(30):
            if iteration:
                projection = self.project(ground[active])
                image, b = projection.image, projection.ground_partials
            if compiled.enabled():  # the step's bookkeeping in one loop over the active rows
                rows = np.arange(m) if isinstance(active, slice) else active
                moving, lost = _newton_step(targets, image, b, ground, rows, partials, limits)
                if lost >= 0:
                    raise ConvergenceError(self._diverged(targets[lost], height))
                if not len(moving):
                    return ground, partials
                if len(moving) < len(rows):
                    active = moving
                continue
            residual = targets[active] - image
            moving = (np.abs(residual[:, 0]) >= tolerance) | (np.abs(residual[:, 1]) >= tolerance)
            if not moving.any():
                partials[active] = b
                return ground, partials
            if not moving.all():
                if isinstance(active, slice):  # all rows: one contiguous copy, the moving rows' overwritten later
                    partials[:] = b
                    active = np.arange(m)
                else:
                    partials[active[~moving]] = b[~moving]
                active, residual, b = active[moving], residual[moving], b[moving]
            det = b[:, 0, 0] * b[:, 1, 1] - b[:, 0, 1] * b[:, 1, 0]  # 2x2 solve by Cramer's rule
            ground[active, 0] += (b[:, 1, 1] * residual[:, 0] - b[:, 0, 1] * residual[:, 1]) / det
            ground[active, 1] += (b[:, 0, 0] * residual[:, 1] - b[:, 1, 0] * residual[:, 0]) / det
            lost = self._lost(ground[active])
            if lost.any():
                where = np.arange(m)[active] if isinstance(active, slice) else active
                raise ConvergenceError(self._diverged(targets[where[np.argmax(lost)]], height))
        if isinstance(active, slice):
            active = np.arange(m)
        raise ConvergenceError(
            f"RPC image-to-ground did not converge for image point {targets[active[0]].tolist()} at h = {height}"
        )


@compiled.jit(ieee_division=True)
def _newton_step(targets, image, b, ground, rows, partials, limits):
    """One Newton step of :meth:`RPCModel.image_to_ground_many_with_partials` over `rows` (whose
    evaluations are `image`, `b`, in order) in one compiled loop: rows within ``limits[4]`` pixels
    keep their partials and stop; the others step by Cramer's rule. Returns the rows still moving
    and the first row lost for good (:meth:`RPCModel._lost`: non-finite, or 1000 validity boxes
    from the offsets ``limits[:2]``, half-widths ``limits[2:4]``), -1 if none. A singular B
    divides as numpy does: the row's point is then not finite, and lost."""
    moving = np.empty(len(rows), dtype=np.intp)
    count = 0
    tolerance, offset0, offset1, half0, half1 = limits[4], limits[0], limits[1], limits[2], limits[3]
    for i in range(len(rows)):
        row = rows[i]
        r0, r1 = targets[row, 0] - image[i, 0], targets[row, 1] - image[i, 1]
        # B in scalars: a slice assignment partials[row] = b[i] costs more than the rest of the step
        b00, b01, b02, b10, b11, b12 = b[i, 0, 0], b[i, 0, 1], b[i, 0, 2], b[i, 1, 0], b[i, 1, 1], b[i, 1, 2]
        if not (abs(r0) >= tolerance or abs(r1) >= tolerance):
            partials[row, 0, 0], partials[row, 0, 1], partials[row, 0, 2] = b00, b01, b02
            partials[row, 1, 0], partials[row, 1, 1], partials[row, 1, 2] = b10, b11, b12
            continue
        det = b00 * b11 - b01 * b10
        g0 = ground[row, 0] + (b11 * r0 - b01 * r1) / det
        g1 = ground[row, 1] + (b00 * r1 - b10 * r0) / det
        ground[row, 0], ground[row, 1] = g0, g1
        if not (abs(g0 - offset0) < half0 and abs(g1 - offset1) < half1 and np.isfinite(ground[row, 2])):
            return moving[:0], row
        moving[count] = row
        count += 1
    return moving[:count], -1
