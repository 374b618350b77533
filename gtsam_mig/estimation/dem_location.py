"""Single-image geopositioning on the terrain: one measurement's ray meets a DEM.

:func:`locate_on_dem` sweeps the heights of the grid's range from the top: the first sign
change of h - D(ray(h)) with both ends on valid posts is the visible surface (later crossings
are occluded; their number is reported), and regula falsi (Illinois) on the sensor's own
image-to-ground refines it. Where the first sample below the surface follows samples over a
hole, the crossing is looked for between the last sample above a valid surface and the hole
(the ray can meet valid cells on the hole's near side within one sampling step). A crossing
inside a hole or a ray that leaves the grid is refused, never guessed.

Its covariance treats the DEM as a measurement: unknowns X = (E, N, U) at the point, the image
equation with weight W = (C_m + A C_p A')^-1 (Settergren & Merickel 2017, eq 5) and the surface
U = D(E, N) + e_d, linearised with g = (-dD/dE, -dD/dN, 1):

    C_X = (B' W B + g g' / s^2)^-1,   s^2 = sigma_d^2 + sigma_z^2 + |grad D|^2 sigma_xy^2

(eq 6 with one more row). s^2 is the variance of the DEM's height at a fixed place
(:meth:`~gtsam_mig.geometry.dem.DEM.height_variance`): its random vertical error sigma_d, its
common vertical offset sigma_z and, through the slope, its horizontal registration error
sigma_xy (per axis; the last two 0 unless given). s -> 0 on flat ground gives the known-height
covariance of :func:`gtsam_mig.estimation.mono.locate_at_height`; a slope couples height and
horizontal error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation import accuracy
from gtsam_mig.geodesy.frames import LocalFrame, transform
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import GeometryError, OutsideImageError

#: Extra metres above and below the grid's height range a ray is swept over.
SWEEP_MARGIN_M = 1.0


@dataclass(frozen=True)
class DemLocation:
    """One image measurement located on a DEM.

    Attributes
    ----------
    point_geodetic : (3,)
        Longitude (east), latitude (deg), ellipsoidal height (m) on the DEM's body (:attr:`DEM.body`;
        the sensor must be on it too), the order of every result.
    covariance_enu : (3, 3)
        Module docstring: image weight plus the DEM's sigma, m^2 in the ENU frame at the point.
    ce90, le90 : float
    dem_gradient : (2,)
        dD/dE, dD/dN at the point.
    crossings : int
        Times the ray crosses the surface in the grid's height range; > 1: the later ones are
        occluded (or the ray grazes the relief) and the first, visible one is returned.
    incidence : float
        Degrees between the ray and the surface normal (90: grazing).
    over_hole : bool
        The ray passed over a hole of the grid before the crossing: unknown surface there might
        have hidden the point.
    """

    point_geodetic: NDArray[np.float64]
    covariance_enu: NDArray[np.float64]
    ce90: float
    le90: float
    dem_gradient: NDArray[np.float64]
    crossings: int
    incidence: float
    over_hole: bool


def _ray_point(sensor, measurement: NDArray[np.float64], height: float, dem: DEM) -> NDArray[np.float64]:
    """The ray's point at `height` in the DEM body's geodetic coordinates (InputError off that body)."""
    return transform(sensor.image_to_ground(measurement, height), sensor.crs, dem.body.geodetic)


def locate_on_dem(observation: ImageObservation, dem: DEM, tolerance_m: float = 1e-4) -> DemLocation:
    """Intersect the measurement's ray with the DEM, with the covariance of the module docstring.

    Raises
    ------
    OutsideImageError
        The ray does not meet the surface inside the grid (no overlap, or it leaves the grid).
    GeometryError
        The ray meets the surface inside a hole (NaN) of the grid.
    """
    sensor, x = observation.sensor, observation.measurement
    low, high = dem.height_range()
    low, high = low - SWEEP_MARGIN_M, high + SWEEP_MARGIN_M
    # the ray at a few heights (an RPC ray bends slightly), resampled every half post
    knots = np.linspace(high, low, 3)
    ray = np.array([_ray_point(sensor, x, h, dem) for h in knots])
    frame = LocalFrame.at(ray[0], dem.body.geodetic)
    knots_enu = frame.from_crs(ray, dem.body.geodetic)
    length = float(np.linalg.norm(knots_enu[-1, :2] - knots_enu[0, :2]))
    step = 0.5 * dem.post_spacing_m(frame, knots_enu[0])
    n = max(int(np.ceil(length / max(step, 1e-3))), 8) + 1
    heights = np.linspace(high, low, n)
    lonlat = np.column_stack([np.interp(-heights, -knots, ray[:, 0]), np.interp(-heights, -knots, ray[:, 1])])
    if not np.any(dem.covers(lonlat)):
        raise OutsideImageError(
            f"the ray of {observation.image_id or 'the measurement'} at pixel {x.tolist()} does not pass over the DEM "
            f"{dem.path or ''} (no overlap)"
        )
    above = heights - dem.height_at(lonlat)
    valid = np.isfinite(above)
    sign_change = (above[:-1] >= 0) & (above[1:] < 0)
    crossings = int(np.sum(sign_change & valid[:-1] & valid[1:]))
    # the first place, from the top, where the ray is no longer above a valid surface
    first_below = np.flatnonzero(valid & (above < 0))
    first_gap = np.flatnonzero(~valid & dem.covers(lonlat))
    if len(first_below) == 0:
        if len(first_gap):
            raise GeometryError(f"the ray of pixel {x.tolist()} meets the DEM only in a hole (NaN) of {dem.path or 'the grid'}")
        raise OutsideImageError(f"the ray of pixel {x.tolist()} leaves the DEM {dem.path or ''} without meeting the surface")
    k = int(first_below[0])

    def surface_gap(h: float) -> float:
        return float(h - dem.height_at(_ray_point(sensor, x, h, dem)[None, :2])[0])

    bracket, last_above = None, k - 1
    if k > 0 and valid[k - 1]:
        bracket = float(heights[k - 1]), float(heights[k])
    elif k > 0:
        # a hole between the last sample above a valid surface and the first below: the ray may still
        # cross valid cells on the near side of the hole, within the sampling step
        last_above = int(np.flatnonzero(valid[:k])[-1]) if valid[:k].any() else -1
        if last_above >= 0 and above[last_above] >= 0:
            bracket = _before_the_hole(surface_gap, float(heights[last_above]), float(heights[last_above + 1]), tolerance_m)
            crossings += bracket is not None  # not among the sign changes counted between valid samples
    if bracket is None:
        raise GeometryError(
            f"the ray of pixel {x.tolist()} meets the DEM {dem.path or ''} in or next to a hole (NaN) or at the top of its "
            "height range: the surface height there is unknown"
        )
    top, bottom = bracket
    f_top, f_bottom = surface_gap(top), surface_gap(bottom)
    if not (np.isfinite(f_top) and np.isfinite(f_bottom)) or f_top < 0 or f_bottom > 0:
        raise GeometryError(f"the ray of pixel {x.tolist()} meets the DEM next to a hole (NaN)")
    # Illinois regula falsi: bracketing (robust where the bilinear surface has kinks), superlinear
    side = 0
    for _ in range(100):
        middle = (top * (-f_bottom) + bottom * f_top) / (f_top - f_bottom) if f_top != f_bottom else 0.5 * (top + bottom)
        f_middle = surface_gap(middle)
        if not np.isfinite(f_middle):
            raise GeometryError(f"the ray of pixel {x.tolist()} meets the DEM next to a hole (NaN)")
        if f_middle >= 0:
            top, f_top = middle, f_middle
            f_bottom = 0.5 * f_bottom if side == 1 else f_bottom
            side = 1
        else:
            bottom, f_bottom = middle, f_middle
            f_top = 0.5 * f_top if side == -1 else f_top
            side = -1
        if abs(f_middle) < tolerance_m or top - bottom < tolerance_m:
            break
    point = _ray_point(sensor, x, middle, dem)
    return _with_covariance(observation, dem, point, crossings, bool(np.any(first_gap < last_above)))


def _before_the_hole(surface_gap, top: float, bottom: float, tolerance_m: float) -> tuple[float, float] | None:
    """Heights (above, below) of a valid surface bracketing the first crossing between `top` (the ray
    above a valid surface) and `bottom` (over a hole), or None if the ray reaches the hole first:
    the interval is resampled, each time between the last valid-above sample and the first in the hole."""
    while top - bottom > tolerance_m:
        for h in np.linspace(top, bottom, 9)[1:]:
            gap = surface_gap(float(h))
            if not np.isfinite(gap):
                bottom = float(h)
                break
            if gap < 0:
                return top, float(h)
            top = float(h)
        else:  # `bottom` itself evaluated on valid surface and above it: no hole, no crossing here
            return None
    return None


def _with_covariance(observation: ImageObservation, dem: DEM, point: NDArray[np.float64], crossings: int, over_hole: bool) -> DemLocation:
    frame = LocalFrame.at(point, dem.body.geodetic)
    linearization = ObservationSet([observation]).linearize(frame, np.zeros(3))
    wb = linearization.whitened_partials[0]
    gradient = dem.gradient_enu(frame, np.zeros(3))[0]
    if not np.all(np.isfinite(gradient)):
        gradient = np.zeros(2)  # next to a hole: the cell's own slope is unknown; flat
    g = np.array([-gradient[0], -gradient[1], 1.0])
    normal = wb.T @ wb + np.outer(g, g) / dem.height_variance(gradient)[0]
    covariance = np.linalg.inv(normal)
    covariance = 0.5 * (covariance + covariance.T)
    direction = np.cross(wb[0], wb[1])
    cos_incidence = abs(direction @ g) / (np.linalg.norm(direction) * np.linalg.norm(g))
    return DemLocation(
        point_geodetic=point, covariance_enu=covariance,
        ce90=accuracy.ce90(covariance[:2, :2]), le90=accuracy.le90(covariance[2, 2]),
        dem_gradient=gradient, crossings=crossings, incidence=float(np.degrees(np.arccos(np.clip(cos_incidence, 0, 1)))),
        over_hole=over_hole,
    )


