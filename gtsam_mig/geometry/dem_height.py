"""The DEM as a height measurement of ground points in bundle adjustment.

:class:`DemHeightModel` is ASP's ``--heights-from-dem`` with ``--heights-from-dem-uncertainty``,
with the DEM's registration as a shared offset to adjust, so that many points cannot tie the
block to the DEM more tightly than the DEM itself is placed; :func:`valid_heights` says which
points may take a DEM measurement.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.plumbing.errors import InputError, OutsideImageError
from gtsam_mig.sensors.base import Projection, SensorModel

#: Posts by which :class:`DemHeightModel` continues the grid's edge, for points the adjustment
#: moves just off it.
EDGE_PADDING_POSTS = 32


class DemHeightModel(SensorModel):
    """The DEM as a measurement of ground points' heights, with a systematic offset to adjust.

    A tie point X seen "by the DEM" contributes the residual h(X) - D(E(X) - dE, N(X) - dN) - dU:
    the DEM's random error sigma_d per point (its measurement noise), and a shift p = (dE, dN,
    dU) common to every point (metres, East/North/Up) with prior C_p = diag(sigma_xy^2,
    sigma_xy^2, sigma_z^2): the DEM's registration. Treating the whole sigma_d as independent
    per point (ASP's ``--heights-from-dem``) lets a thousand points pin the block's height to a
    few centimetres of the DEM, whatever the DEM's own bias; the shared shift keeps the datum
    only as good as the DEM's registration.

    Bundle measurements are image-like 2-vectors, so the model's "image" is (height residual, 0):
    the second component is identically zero with no partials and unit variance, adding nothing
    to chi-square or any test statistic; only the redundancy count must drop one row per DEM
    measurement (:func:`gtsam_mig.imagery.rpc_bundle.adjust` does). The measurement itself is (0, 0).

    The shift's components with a zero sigma are fixed (not adjusted); with both zero the model
    has no parameters and the DEM's position is taken as exact. Points are only measured over
    valid posts (:func:`valid_heights`); should the adjustment move one into a hole (or just off
    the grid), the hole reads as its nearest valid post (a flat patch; the grid's edge posts
    continue for :data:`EDGE_PADDING_POSTS`) rather than stopping the solve.

    Parameters
    ----------
    dem : DEM
        sigma_d = ``dem.sigma``, sigma_xy = ``dem.horizontal_sigma``, sigma_z = ``dem.offset_sigma``.
        The model's ground frame (:attr:`crs`) is the DEM body's geodetic CRS.
    """

    def __init__(self, dem: DEM):
        from scipy import ndimage

        self.dem = dem
        self.crs = dem.body.geodetic
        holes = np.isnan(dem.heights)
        nearest = ndimage.distance_transform_edt(holes, return_distances=False, return_indices=True)
        pad = EDGE_PADDING_POSTS
        t = dem.transform
        origin = [t[0] - pad * (t[1] + t[2]), t[1], t[2], t[3] - pad * (t[4] + t[5]), t[4], t[5]]
        self._surface = DEM(np.pad(dem.heights[tuple(nearest)], pad, mode="edge"), np.array(origin), dem.crs, dem.sigma, dem.path)
        sigmas = np.array([dem.horizontal_sigma, dem.horizontal_sigma, dem.offset_sigma])
        self._active = np.flatnonzero(sigmas > 0)
        self._covariance = np.diag(sigmas[self._active] ** 2)
        lon, lat = DEM.centre_lonlat(dem.transform, dem.heights.shape, dem.crs)
        # metres -> degrees at the grid's centre, for the small shift p (metres East, North)
        frame = LocalFrame.at([lon, lat, 0.0], self.crs)
        self._degrees_per_metre = np.abs(np.diag(frame.jacobian_to_crs(np.zeros(3), self.crs))[:2])

    @property
    def n_parameters(self) -> int:
        return len(self._active)

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._covariance

    @property
    def reference_height(self) -> float:
        return float(np.nanmedian(self.dem.heights))

    @property
    def measurement_covariance(self) -> NDArray[np.float64]:
        """diag(sigma_d^2, 1): the DEM's random error, and the unused second row's unit variance."""
        return np.diag([self.dem.sigma**2, 1.0])

    def shift(self, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        """(dE, dN, dU) in metres of the adjusted parameters (zero where fixed)."""
        full = np.zeros(3)
        full[self._active] = self.checked_parameters(parameters)
        return full

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        g = np.atleast_2d(np.asarray(ground, dtype=float))
        p = self.shift(parameters)
        shifted = g[:, :2] - p[:2] * self._degrees_per_metre
        surface = self._surface.height_at(shifted)
        gradient = self._surface.gradient_lonlat(shifted)  # dD / d(lon, lat)
        bad = ~np.isfinite(surface) | ~np.all(np.isfinite(gradient), axis=1)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise OutsideImageError(
                f"ground point (lon {g[k, 0]:.6f}, lat {g[k, 1]:.6f}) is off the DEM {self.dem.path or ''}"
            )
        m = len(g)
        image = np.zeros((m, 2))
        image[:, 0] = g[:, 2] - surface - p[2]
        b = np.zeros((m, 2, 3))
        b[:, 0, :2] = -gradient
        b[:, 0, 2] = 1.0
        a = np.zeros((m, 2, 3))
        a[:, 0, :2] = gradient * self._degrees_per_metre
        a[:, 0, 2] = -1.0
        return Projection(image, b, a[:, :, self._active])

    def image_to_ground(self, image: ArrayLike, height: float, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        raise InputError("a DEM height measurement has no ray: it cannot be cast to the ground")


def valid_heights(dem: DEM, lonlath: ArrayLike, gate: float | None = 3.0) -> NDArray[np.bool_]:
    """Which points (lon, lat, h) (n, 3) may take a DEM height measurement: a valid bilinear cell
    under them and, with `gate`, a height within `gate` sigma_d of the DEM's.

    The gate keeps a mismatched tie point (or a roof against a terrain model) from dragging its
    images towards the wrong surface; ASP attenuates such points with a robust loss instead
    (``--heights-from-dem-robust-threshold``), which the robust adjustment adds.
    """
    points = np.atleast_2d(np.asarray(lonlath, dtype=float))
    surface = dem.height_at(points[:, :2])
    ok = np.isfinite(surface)
    if gate is not None:
        ok &= np.abs(np.where(ok, points[:, 2] - surface, np.inf)) <= gate * dem.sigma
    return ok
