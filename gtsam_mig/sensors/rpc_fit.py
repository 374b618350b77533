"""Fit an RPC00B model to any sensor model: the terrain-independent fit vendors ship RPCs from.

The sensor is sampled on a longitude x latitude x height grid over its ground footprint; each
image coordinate's rational function r = N(L, P, H) / D(L, P, H) with D's constant term fixed at 1
is linear in the coefficients once multiplied out, N - r (D - 1) = r, so a least-squares solve
gives them; two reweightings by 1 / D^2 make it the least squares of r itself (the usual
iteration; Tao & Hu 2001). The 39-unknown rational fit is ill-posed on a thin cube (without
regularisation spurious near-zero denominators appear and the fit misses by pixels), so a ridge
of 1e-9 of the normal matrix's mean diagonal is added: it costs nothing measurable (the fits
stay at ~0.004 pixel) and makes them stable for any grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.geodesy.frames import GEODETIC, transform
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.rpc import RPCCoefficients, _terms

_RIDGE = 1e-9


@dataclass(frozen=True)
class RPCFit:
    """A fitted RPC and how well it reproduces the sensor on its own grid.

    Attributes
    ----------
    coefficients : RPCCoefficients
    max_error, rms_error : float
        Image-space disagreement (pixels) over the fitting grid.
    """

    coefficients: RPCCoefficients
    max_error: float
    rms_error: float


def _solve(values: NDArray[np.float64], terms: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    weights = np.ones(len(values))
    for _ in range(3):
        design = np.hstack([terms.T, -values[:, None] * terms[1:].T]) * weights[:, None]
        lhs = design.T @ design
        lhs += _RIDGE * np.trace(lhs) / len(lhs) * np.eye(len(lhs))
        solution = np.linalg.solve(lhs, design.T @ (values * weights))
        num, den = solution[:20], np.concatenate([[1.0], solution[20:]])
        weights = 1.0 / np.abs(den @ terms)
    return num, den


def fit_rpc(
    sensor: SensorModel,
    lon_range: tuple[float, float],
    lat_range: tuple[float, float],
    height_range: tuple[float, float],
    grid: int = 11,
    layers: int = 5,
    err_bias: float | None = None,
    err_rand: float | None = None,
    parameters: NDArray[np.float64] | None = None,
) -> RPCFit:
    """Fit RPC00B coefficients to `sensor` over a ground box (degrees, metres).

    Raises
    ------
    InputError
        Degenerate ranges or a grid too small for the 39 unknowns.
    """
    if grid < 5 or layers < 3 or grid * grid * layers < 80:
        raise InputError("the fitting grid needs at least 5 x 5 x 3 points")
    if lon_range[1] <= lon_range[0] or lat_range[1] <= lat_range[0] or height_range[1] <= height_range[0]:
        raise InputError("the fitting ranges must be increasing")
    lon, lat, h = np.meshgrid(np.linspace(*lon_range, grid), np.linspace(*lat_range, grid), np.linspace(*height_range, layers))
    ground = np.column_stack([lon.ravel(), lat.ravel(), h.ravel()])
    image = sensor.ground_to_image(transform(ground, GEODETIC, sensor.crs), parameters)
    centre_ground = np.array([np.mean(lon_range), np.mean(lat_range), np.mean(height_range)])
    scale_ground = np.array([np.ptp(lon_range), np.ptp(lat_range), np.ptp(height_range)]) / 2
    centre_image = 0.5 * (image.min(axis=0) + image.max(axis=0))
    scale_image = 0.5 * np.ptp(image, axis=0)
    normal_ground = (ground - centre_ground) / scale_ground
    terms = _terms(*normal_ground.T)
    normal_image = (image - centre_image) / scale_image
    samp_num, samp_den = _solve(normal_image[:, 0], terms)
    line_num, line_den = _solve(normal_image[:, 1], terms)
    coefficients = RPCCoefficients(
        line_num=line_num, line_den=line_den, samp_num=samp_num, samp_den=samp_den,
        line_offset=centre_image[1], line_scale=scale_image[1], samp_offset=centre_image[0], samp_scale=scale_image[0],
        lat_offset=centre_ground[1], lat_scale=scale_ground[1], lon_offset=centre_ground[0], lon_scale=scale_ground[0],
        height_offset=centre_ground[2], height_scale=scale_ground[2], err_bias=err_bias, err_rand=err_rand,
    )
    fitted = np.column_stack([
        (samp_num @ terms) / (samp_den @ terms) * scale_image[0] + centre_image[0],
        (line_num @ terms) / (line_den @ terms) * scale_image[1] + centre_image[1],
    ])
    error = np.linalg.norm(fitted - image, axis=1)
    return RPCFit(coefficients, float(error.max()), float(np.sqrt(np.mean(error**2))))
