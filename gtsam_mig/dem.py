"""Digital elevation / surface models: single-image geopositioning on the terrain, height priors.

A :class:`DEM` is a grid of ellipsoidal heights (m) in any horizontal CRS pyproj can relate to
WGS84 (a UTM DSM, a geographic DEM...), with NaN holes and its own vertical uncertainty sigma_d.
Queries come in longitude/latitude and go through pyproj into the grid's CRS; heights are
bilinear between posts (the posts are the pixel centres, GDAL's pixel-is-area convention).

* :func:`locate_on_dem` -- the ray of one image measurement meets the surface: the heights of
  the grid's range are swept from the top, the first sign change of h - D(ray(h)) with both ends
  on valid posts is the visible surface (later crossings are occluded; their number is
  reported), and regula falsi (Illinois) on the sensor's own image-to-ground refines it. A crossing inside a
  hole or a ray that leaves the grid is refused, never guessed.
  Its covariance treats the DEM as a measurement: unknowns X = (E, N, U) at the point, the
  image eq. with weight W = (C_m + A C_p A')^-1 (Settergren & Merickel 2017, eq 5) and the
  surface U = D(E, N) + e_d, linearised with g = (-dD/dE, -dD/dN, 1):

      C_X = (B' W B + g g' / s^2)^-1,   s^2 = sigma_d^2 + |grad D|^2 sigma_xy^2

  (eq 6 with one more row). s^2 is the variance of the DEM's height at a fixed place: its
  vertical error plus, through the slope, its horizontal registration error sigma_xy (per
  axis; 0 unless given). s -> 0 on flat ground gives the known-height covariance of
  :func:`gtsam_mig.mono.locate_at_height`; a slope couples height and horizontal error.
* :func:`height_priors` -- the DEM as a height prior on tie points in bundle adjustment (as ASP's
  ``--heights-from-dem`` with ``--heights-from-dem-uncertainty``), in the Gaussian control-prior
  form :class:`~gtsam_mig.bundle.BundleProblem` takes (see there).

Reading GeoTIFFs needs the ``raster`` extra (``pip install gtsam-mig[raster]``); a DEM can also
be built from arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer

from gtsam_mig import accuracy
from gtsam_mig.errors import GeometryError, InputError, OutsideImageError
from gtsam_mig.frames import GEODETIC, LocalFrame, transform
from gtsam_mig.observations import ImageObservation, ObservationSet
from gtsam_mig.validation import finite_array

#: Horizontal standard deviation (m) of the regulariser that makes a height prior a proper 3D
#: Gaussian: uninformative next to any tie point's metres, and well conditioned.
PRIOR_HORIZONTAL_SIGMA_M = 1000.0
#: Extra metres above and below the grid's height range a ray is swept over.
SWEEP_MARGIN_M = 1.0


@dataclass(frozen=True)
class DEM:
    """A height grid.

    Attributes
    ----------
    heights : (rows, cols)
        Ellipsoidal heights (m); NaN where unknown.
    transform : (6,)
        GDAL geotransform (x0, dx, rx, y0, ry, dy): x = x0 + dx col + rx row of pixel *corners*.
    crs : CRS
        Horizontal CRS of the grid.
    sigma : float
        Vertical standard deviation of the heights (m).
    path : str
    horizontal_sigma : float
        Standard deviation (m, per axis) of the grid's horizontal registration.
    """

    heights: NDArray[np.float64]
    transform: NDArray[np.float64]
    crs: CRS
    sigma: float
    path: str = ""
    horizontal_sigma: float = 0.0

    def __post_init__(self) -> None:
        heights = np.asarray(self.heights, dtype=float)
        if heights.ndim != 2 or min(heights.shape) < 2:
            raise InputError(f"a DEM needs a 2D grid of at least 2 x 2 posts, got shape {heights.shape}")
        if not np.any(np.isfinite(heights)):
            raise InputError(f"the DEM {self.path or ''} has no valid height")
        heights = np.where(np.isfinite(heights), heights, np.nan)
        t = finite_array(self.transform, (6,), "geotransform")
        if t[1] * t[5] - t[2] * t[4] == 0:
            raise InputError("the DEM geotransform is singular")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise InputError(f"the DEM's vertical sigma must be positive metres, got {self.sigma}")
        if not (np.isfinite(self.horizontal_sigma) and self.horizontal_sigma >= 0):
            raise InputError(f"the DEM's horizontal sigma must be non-negative metres, got {self.horizontal_sigma}")
        crs = CRS.from_user_input(self.crs)
        if crs.is_vertical or (crs.is_compound and any(sub.is_vertical for sub in crs.sub_crs_list)):
            raise InputError(
                f"the DEM's CRS {crs.name!r} has a vertical datum (heights above a geoid?); convert its heights to "
                "ellipsoidal (WGS84) and give a horizontal CRS"
            )
        try:
            to_grid = Transformer.from_crs(CRS.from_epsg(4326), crs, always_xy=True)
            probe = np.array(to_grid.transform(*self._centre_lonlat(t, heights.shape, crs)))
        except Exception as exc:  # pyproj raises several types for unrelated datums
            raise InputError(f"pyproj cannot relate the DEM's CRS {crs.name!r} to WGS84: {exc}") from exc
        if not np.all(np.isfinite(probe)):
            raise InputError(f"pyproj cannot relate the DEM's CRS {crs.name!r} to WGS84 (non-finite coordinates)")
        object.__setattr__(self, "heights", heights)
        object.__setattr__(self, "transform", t)
        object.__setattr__(self, "crs", crs)
        object.__setattr__(self, "sigma", float(self.sigma))
        object.__setattr__(self, "_to_grid", to_grid)
        object.__setattr__(self, "_to_lonlat", Transformer.from_crs(crs, CRS.from_epsg(4326), always_xy=True))

    @staticmethod
    def _centre_lonlat(t: NDArray[np.float64], shape: tuple[int, int], crs: CRS) -> tuple[float, float]:
        col, row = shape[1] / 2, shape[0] / 2
        x, y = t[0] + t[1] * col + t[2] * row, t[3] + t[4] * col + t[5] * row
        lon, lat = Transformer.from_crs(crs, CRS.from_epsg(4326), always_xy=True).transform(x, y)
        return lon, lat

    @classmethod
    def open(cls, path: str | Path, sigma: float, bounds: tuple[float, float, float, float] | None = None,
             margin: int = 2, horizontal_sigma: float = 0.0) -> DEM:
        """Read a GeoTIFF (any GDAL raster) DEM, only the window covering `bounds` when given.

        Parameters
        ----------
        sigma : float
            Vertical 1-sigma of the heights (m); for a product quoting LE90, LE90 / 1.6449.
        bounds : (lon_min, lat_min, lon_max, lat_max), optional
            Read only the posts covering this box (plus `margin` posts).

        Raises
        ------
        FileFormatError
            Unreadable by GDAL.
        InputError
            No CRS; a CRS pyproj cannot relate to WGS84; `bounds` outside the grid.
        """
        from gtsam_mig.errors import FileFormatError
        from gtsam_mig.io.geotiff import require_rasterio

        rasterio = require_rasterio()
        from rasterio.windows import Window

        path = Path(path)
        try:
            dataset = rasterio.open(path)
        except rasterio.errors.RasterioIOError as exc:
            raise FileFormatError(f"GDAL cannot read the DEM: {exc}", path) from exc
        with dataset:
            if dataset.crs is None:
                raise InputError(f"the DEM {path} has no CRS: its posts cannot be placed on the ground")
            crs = CRS.from_wkt(dataset.crs.to_wkt())
            window = Window(0, 0, dataset.width, dataset.height)
            if bounds is not None:
                to_grid = Transformer.from_crs(CRS.from_epsg(4326), crs, always_xy=True)
                lon = np.array([bounds[0], bounds[2], bounds[2], bounds[0]])
                lat = np.array([bounds[1], bounds[1], bounds[3], bounds[3]])
                x, y = to_grid.transform(lon, lat)
                a, b, c, d, e, f = (dataset.transform[k] for k in range(6))
                dx, dy = np.asarray(x) - c, np.asarray(y) - f
                cols, rows = (e * dx - b * dy) / (a * e - b * d), (-d * dx + a * dy) / (a * e - b * d)
                c0, c1 = int(np.floor(np.min(cols))) - margin, int(np.ceil(np.max(cols))) + margin
                r0, r1 = int(np.floor(np.min(rows))) - margin, int(np.ceil(np.max(rows))) + margin
                c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, dataset.width), min(r1, dataset.height)
                if c1 - c0 < 2 or r1 - r0 < 2:
                    raise InputError(f"the DEM {path} does not cover lon {bounds[0]:.6f}..{bounds[2]:.6f}, "
                                     f"lat {bounds[1]:.6f}..{bounds[3]:.6f}")
                window = Window(c0, r0, c1 - c0, r1 - r0)
            heights = dataset.read(1, window=window, masked=True).astype(float).filled(np.nan)
            t = dataset.window_transform(window)
        return cls(heights, np.array([t.c, t.a, t.b, t.f, t.d, t.e]), crs, sigma, str(path), horizontal_sigma)

    def height_variance(self, gradient: ArrayLike) -> NDArray[np.float64]:
        """s^2 = sigma_d^2 + |grad D|^2 sigma_xy^2 for gradients (n, 2) (module docstring)."""
        gradient = np.atleast_2d(np.asarray(gradient, dtype=float))
        return self.sigma**2 + np.sum(gradient**2, axis=1) * self.horizontal_sigma**2

    @property
    def post_spacing(self) -> float:
        """The larger grid step, in the grid's units (m for projected CRSs)."""
        t = self.transform
        return float(max(np.hypot(t[1], t[4]), np.hypot(t[2], t[5])))

    def _grid_xy(self, lonlat: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        x, y = self._to_grid.transform(lonlat[:, 0], lonlat[:, 1])  # type: ignore[attr-defined]
        t = self.transform
        det = t[1] * t[5] - t[2] * t[4]
        dx, dy = np.asarray(x) - t[0], np.asarray(y) - t[3]
        col = (t[5] * dx - t[2] * dy) / det - 0.5  # posts at pixel centres
        row = (-t[4] * dx + t[1] * dy) / det - 0.5
        return col, row

    def height_at(self, lonlat: ArrayLike) -> NDArray[np.float64]:
        """Bilinear heights at (lon, lat) points (n, 2); NaN outside the grid or next to a hole."""
        points = np.atleast_2d(np.asarray(lonlat, dtype=float))[:, :2]
        col, row = self._grid_xy(points)
        rows, cols = self.heights.shape
        c0, r0 = np.floor(col).astype(int), np.floor(row).astype(int)
        inside = (c0 >= 0) & (r0 >= 0) & (c0 < cols - 1) & (r0 < rows - 1)
        out = np.full(len(points), np.nan)
        c0, r0, fc, fr = c0[inside], r0[inside], (col - np.floor(col))[inside], (row - np.floor(row))[inside]
        h = self.heights
        out[inside] = ((1 - fr) * ((1 - fc) * h[r0, c0] + fc * h[r0, c0 + 1])
                       + fr * ((1 - fc) * h[r0 + 1, c0] + fc * h[r0 + 1, c0 + 1]))
        return out

    def covers(self, lonlat: ArrayLike) -> NDArray[np.bool_]:
        """Whether each (lon, lat) falls inside the grid (holes included)."""
        col, row = self._grid_xy(np.atleast_2d(np.asarray(lonlat, dtype=float))[:, :2])
        rows, cols = self.heights.shape
        return (col >= 0) & (row >= 0) & (col <= cols - 1) & (row <= rows - 1)

    def height_range(self) -> tuple[float, float]:
        """The smallest and largest valid height."""
        return float(np.nanmin(self.heights)), float(np.nanmax(self.heights))

    def gradient_enu(self, frame: LocalFrame, enu: ArrayLike) -> NDArray[np.float64]:
        """(dD/dE, dD/dN) at ENU points (n, 3): the slope of the bilinear cell each point is in
        (the surface :meth:`height_at` interpolates); NaN where that cell has a hole."""
        points = np.atleast_2d(np.asarray(enu, dtype=float))
        probes = np.concatenate([points, points + [1.0, 0, 0], points + [0, 1.0, 0]])
        col, row = self._grid_xy(frame.to_crs(probes, GEODETIC))
        col, row = col.reshape(3, -1), row.reshape(3, -1)
        jacobian = np.stack([np.stack([col[1] - col[0], col[2] - col[0]], -1), np.stack([row[1] - row[0], row[2] - row[0]], -1)], 1)
        rows, cols = self.heights.shape
        c0 = np.clip(np.floor(col[0]).astype(int), 0, cols - 2)
        r0 = np.clip(np.floor(row[0]).astype(int), 0, rows - 2)
        fc, fr = col[0] - c0, row[0] - r0
        h = self.heights
        d_col = (1 - fr) * (h[r0, c0 + 1] - h[r0, c0]) + fr * (h[r0 + 1, c0 + 1] - h[r0 + 1, c0])
        d_row = (1 - fc) * (h[r0 + 1, c0] - h[r0, c0]) + fc * (h[r0 + 1, c0 + 1] - h[r0, c0 + 1])
        return np.einsum("ni,nij->nj", np.column_stack([d_col, d_row]), jacobian)

    def _metric_step(self, frame: LocalFrame, enu: NDArray[np.float64]) -> float:
        """One post spacing in metres near `enu` (the grid may be in degrees)."""
        lon, lat, _ = frame.to_crs(enu, GEODETIC)
        x, y = self._to_grid.transform(lon, lat)  # type: ignore[attr-defined]
        t = self.transform
        ends = np.array([[lon, lat], self._to_lonlat.transform(x + t[1], y + t[4])])  # type: ignore[attr-defined]
        enu_ends = frame.from_crs(np.column_stack([ends, np.zeros(2)]), GEODETIC)
        return float(np.linalg.norm(enu_ends[1, :2] - enu_ends[0, :2]))


@dataclass(frozen=True)
class DemLocation:
    """One image measurement located on a DEM.

    Attributes
    ----------
    point_lonlath : (3,)
        Longitude, latitude (deg), ellipsoidal height (m).
    point_geodetic : (3,)
        Latitude, longitude, height (the order of the other results).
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

    point_lonlath: NDArray[np.float64]
    point_geodetic: NDArray[np.float64]
    covariance_enu: NDArray[np.float64]
    ce90: float
    le90: float
    dem_gradient: NDArray[np.float64]
    crossings: int
    incidence: float
    over_hole: bool


def _ray_point(sensor, measurement: NDArray[np.float64], height: float) -> NDArray[np.float64]:
    return transform(sensor.image_to_ground(measurement, height), sensor.crs, GEODETIC)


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
    ray = np.array([_ray_point(sensor, x, h) for h in knots])
    frame = LocalFrame.at(ray[0], GEODETIC)
    knots_enu = frame.from_crs(ray, GEODETIC)
    length = float(np.linalg.norm(knots_enu[-1, :2] - knots_enu[0, :2]))
    step = 0.5 * dem._metric_step(frame, knots_enu[0])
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
    if k == 0 or not valid[k - 1] or above[k - 1] < 0:
        raise GeometryError(
            f"the ray of pixel {x.tolist()} meets the DEM {dem.path or ''} next to a hole (NaN) or at the top of its "
            "height range: the surface height there is unknown"
        )

    def surface_gap(h: float) -> float:
        return float(h - dem.height_at(_ray_point(sensor, x, h)[None, :2])[0])

    top, bottom = float(heights[k - 1]), float(heights[k])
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
    point = _ray_point(sensor, x, middle)
    return _with_covariance(observation, dem, point, crossings, bool(np.any(first_gap < k)))


def _with_covariance(observation: ImageObservation, dem: DEM, point: NDArray[np.float64], crossings: int, over_hole: bool) -> DemLocation:
    frame = LocalFrame.at(point, GEODETIC)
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
    lon, lat, h = point
    return DemLocation(
        point_lonlath=point, point_geodetic=np.array([lat, lon, h]), covariance_enu=covariance,
        ce90=accuracy.ce90(covariance[:2, :2]), le90=accuracy.le90(covariance[2, 2]),
        dem_gradient=gradient, crossings=crossings, incidence=float(np.degrees(np.arccos(np.clip(cos_incidence, 0, 1)))),
        over_hole=over_hole,
    )


def height_prior(dem: DEM, frame: LocalFrame, enu: ArrayLike, sigma: float | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The DEM's height at a point as a Gaussian prior (mean (3,), covariance (3, 3)) in `frame`.

    The height observation U - D(E, N) = e_d, linearised at `enu` with g = (-dD/dE, -dD/dN, 1),
    is the information g g' / s^2 about X (s^2 = sigma^2 + |grad D|^2 sigma_xy^2); adding (1 / PRIOR_HORIZONTAL_SIGMA_M^2) I makes it
    a proper Gaussian whose mean m = X0 - g r0 / |g|^2 (r0 = h0 - D(E0, N0)) satisfies
    g'(X - m) = g'(X - X0) + r0: the same linearised height residual. The caller relinearises
    (re-evaluates the prior at the new point) until the points stop moving.

    Returns None where the DEM has no valid height (a hole, or off the grid).
    """
    priors = height_priors(dem, frame, finite_array(enu, (3,), "ENU point")[None, :], sigma, gate=None)
    return priors.get(0)


def height_priors(dem: DEM, frame: LocalFrame, points_enu: ArrayLike, sigma: float | None = None,
                  gate: float | None = 3.0, indices: ArrayLike | None = None) -> dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """:func:`height_prior` of the points with a valid DEM height, keyed by point index (vectorised).

    Parameters
    ----------
    gate : float or None
        Leave out points whose height differs from the DEM's by more than `gate` sigma (a
        mismatched tie point, or a roof against a terrain model): a Gaussian prior would drag
        them, and their images, towards the wrong surface. ASP attenuates them with a robust
        loss instead (``--heights-from-dem-robust-threshold``). None: no gate.
    indices : optional
        Only these points, ungated (e.g. the set that passed the gate at the first linearisation).
    """
    points = finite_array(points_enu, (None, 3), "ENU points")
    sigma = dem.sigma if sigma is None else float(sigma)
    chosen = np.arange(len(points)) if indices is None else np.asarray(indices, dtype=np.intp).ravel()
    if len(chosen) == 0:
        return {}
    lonlath = frame.to_crs(points[chosen], GEODETIC).reshape(-1, 3)
    residual = lonlath[:, 2] - dem.height_at(lonlath[:, :2])
    keep = np.isfinite(residual)
    gradient = dem.gradient_enu(frame, points[chosen])
    gradient = np.where(np.isfinite(gradient), gradient, 0.0)  # a cell touching a hole: flat
    if gate is not None and indices is None:
        spread = np.sqrt(sigma**2 + np.sum(gradient**2, axis=1) * dem.horizontal_sigma**2)
        keep &= np.abs(np.where(keep, residual, 0.0)) <= gate * spread
    g = np.column_stack([-gradient, np.ones(len(chosen))])
    means = points[chosen] - g * (residual / np.sum(g * g, axis=1))[:, None]
    variance = sigma**2 + np.sum(gradient**2, axis=1) * dem.horizontal_sigma**2
    information = g[:, :, None] * g[:, None, :] / variance[:, None, None] + np.eye(3) / PRIOR_HORIZONTAL_SIGMA_M**2
    covariances = np.linalg.inv(information)
    covariances = 0.5 * (covariances + np.swapaxes(covariances, 1, 2))
    return {int(j): (means[k], covariances[k]) for k, j in enumerate(chosen) if keep[k]}
