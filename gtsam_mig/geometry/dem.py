"""Digital elevation / surface models: single-image geopositioning on the terrain, DEM heights in bundle adjustment.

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

      C_X = (B' W B + g g' / s^2)^-1,   s^2 = sigma_d^2 + sigma_z^2 + |grad D|^2 sigma_xy^2

  (eq 6 with one more row). s^2 is the variance of the DEM's height at a fixed place: its
  random vertical error sigma_d, its common vertical offset sigma_z and, through the slope, its
  horizontal registration error sigma_xy (per axis; the last two 0 unless given). s -> 0 on flat ground gives the known-height covariance of
  :func:`gtsam_mig.estimation.mono.locate_at_height`; a slope couples height and horizontal error.
* :meth:`DEM.valid_height_at` -- heights at (lon, lat) that must exist (off the grid or in a
  hole is an error): the Landsat filter's ``height_at``.
* :class:`DemHeightModel` -- the DEM as a height measurement of tie points in bundle adjustment
  (ASP's ``--heights-from-dem`` with ``--heights-from-dem-uncertainty``), with the DEM's
  registration as a shared offset to adjust, so that many points cannot tie the block to the
  DEM more tightly than the DEM itself is placed.

Reading GeoTIFFs needs the ``raster`` extra (``pip install gtsam-mig[raster]``); a DEM can also
be built from arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer

from gtsam_mig.estimation import accuracy
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame, transform
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import GeometryError, InputError, OutsideImageError
from gtsam_mig.plumbing.validation import finite_array
from gtsam_mig.sensors.base import Projection, SensorModel

#: Posts by which :class:`DemHeightModel` continues the grid's edge, for points the adjustment
#: moves just off it.
EDGE_PADDING_POSTS = 32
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
        Standard deviation (m, per axis) of the grid's horizontal registration (common to all
        posts).
    offset_sigma : float
        Standard deviation (m) of a vertical offset common to all posts (the part of the
        vertical error that does not average out over many points).
    """

    heights: NDArray[np.float64]
    transform: NDArray[np.float64]
    crs: CRS
    sigma: float
    path: str = ""
    horizontal_sigma: float = 0.0
    offset_sigma: float = 0.0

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
        for name in ("horizontal_sigma", "offset_sigma"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"the DEM's {name.replace('_', ' ')} must be non-negative metres, got {value}")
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
             margin: int = 2, horizontal_sigma: float = 0.0, offset_sigma: float = 0.0) -> DEM:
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
        from gtsam_mig.io.geotiff import require_rasterio
        from gtsam_mig.plumbing.errors import FileFormatError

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
        return cls(heights, np.array([t.c, t.a, t.b, t.f, t.d, t.e]), crs, sigma, str(path), horizontal_sigma, offset_sigma)

    def height_variance(self, gradient: ArrayLike) -> NDArray[np.float64]:
        """s^2 = sigma_d^2 + sigma_z^2 + |grad D|^2 sigma_xy^2 at one place, for gradients (n, 2) (module docstring)."""
        gradient = np.atleast_2d(np.asarray(gradient, dtype=float))
        return self.sigma**2 + self.offset_sigma**2 + np.sum(gradient**2, axis=1) * self.horizontal_sigma**2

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

    def valid_height_at(self, lon: ArrayLike, lat: ArrayLike) -> NDArray[np.float64]:
        """:meth:`height_at` at longitudes, latitudes (n,) that must all have a height: the
        ``height_at(lon, lat)`` of :class:`~gtsam_mig.landsat.filter.ControlPointFilter`.

        Raises
        ------
        ShapeError, NonFiniteError
            `lon`, `lat` not finite arrays of one length.
        OutsideImageError
            A point off the grid (the first is named).
        GeometryError
            A point in or next to a hole (NaN post) of the grid.
        """
        lon = finite_array(np.atleast_1d(lon), (None,), "longitudes")
        lonlat = np.column_stack([lon, finite_array(np.atleast_1d(lat), (len(lon),), "latitudes")])
        heights = self.height_at(lonlat)
        bad = ~np.isfinite(heights)
        if bad.any():
            k = int(np.argmax(bad))
            where = f"lon {lonlat[k, 0]:.6f}, lat {lonlat[k, 1]:.6f}"
            others = f" (and {bad.sum() - 1} more)" if bad.sum() > 1 else ""
            col, row = self._grid_xy(lonlat[k : k + 1])
            rows, cols = self.heights.shape
            if not (0 <= col[0] < cols - 1 and 0 <= row[0] < rows - 1):  # as height_at's cells
                raise OutsideImageError(f"{where}{others} is off the DEM {self.path or ''}")
            raise GeometryError(f"{where}{others} falls in or next to a hole (NaN) of the DEM {self.path or ''}")
        return heights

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
        return np.einsum("ni,nij->nj", self._cell_slope(col[0], row[0]), jacobian)

    def gradient_lonlat(self, lonlat: ArrayLike) -> NDArray[np.float64]:
        """(dD/dlon, dD/dlat) (m per degree) at points (n, 2): the bilinear cell's slope; NaN at holes."""
        points = np.atleast_2d(np.asarray(lonlat, dtype=float))[:, :2]
        step = 1e-6  # degrees: the grid coordinates are affine in lon/lat over far more than this
        col, row = self._grid_xy(np.concatenate([points, points + [step, 0.0], points + [0.0, step]]))
        col, row = col.reshape(3, -1), row.reshape(3, -1)
        jacobian = np.stack([np.stack([col[1] - col[0], col[2] - col[0]], -1), np.stack([row[1] - row[0], row[2] - row[0]], -1)], 1) / step
        return np.einsum("ni,nij->nj", self._cell_slope(col[0], row[0]), jacobian)

    def _cell_slope(self, col: NDArray[np.float64], row: NDArray[np.float64]) -> NDArray[np.float64]:
        """(dD/dcol, dD/drow) of the bilinear cell holding each (col, row) post coordinate."""
        rows, cols = self.heights.shape
        c0 = np.clip(np.floor(col).astype(int), 0, cols - 2)
        r0 = np.clip(np.floor(row).astype(int), 0, rows - 2)
        fc, fr = col - c0, row - r0
        h = self.heights
        d_col = (1 - fr) * (h[r0, c0 + 1] - h[r0, c0]) + fr * (h[r0 + 1, c0 + 1] - h[r0 + 1, c0])
        d_row = (1 - fc) * (h[r0 + 1, c0] - h[r0, c0]) + fc * (h[r0 + 1, c0 + 1] - h[r0, c0 + 1])
        inside = (col >= 0) & (row >= 0) & (col <= cols - 1) & (row <= rows - 1)
        return np.where(inside[:, None], np.column_stack([d_col, d_row]), np.nan)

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
    point_geodetic : (3,)
        Longitude, latitude (deg), ellipsoidal height (m), the order of every result.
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
    return DemLocation(
        point_geodetic=point, covariance_enu=covariance,
        ce90=accuracy.ce90(covariance[:2, :2]), le90=accuracy.le90(covariance[2, 2]),
        dem_gradient=gradient, crossings=crossings, incidence=float(np.degrees(np.arccos(np.clip(cos_incidence, 0, 1)))),
        over_hole=over_hole,
    )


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
    """

    crs = GEODETIC

    def __init__(self, dem: DEM):
        from scipy import ndimage

        self.dem = dem
        holes = np.isnan(dem.heights)
        nearest = ndimage.distance_transform_edt(holes, return_distances=False, return_indices=True)
        pad = EDGE_PADDING_POSTS
        t = dem.transform
        origin = [t[0] - pad * (t[1] + t[2]), t[1], t[2], t[3] - pad * (t[4] + t[5]), t[4], t[5]]
        self._surface = DEM(np.pad(dem.heights[tuple(nearest)], pad, mode="edge"), np.array(origin), dem.crs, dem.sigma, dem.path)
        sigmas = np.array([dem.horizontal_sigma, dem.horizontal_sigma, dem.offset_sigma])
        self._active = np.flatnonzero(sigmas > 0)
        self._covariance = np.diag(sigmas[self._active] ** 2)
        lon, lat = DEM._centre_lonlat(dem.transform, dem.heights.shape, dem.crs)
        # metres -> degrees at the grid's centre, for the small shift p (metres East, North)
        frame = LocalFrame.at([lon, lat, 0.0], GEODETIC)
        self._degrees_per_metre = np.abs(np.diag(frame.jacobian_to_crs(np.zeros(3), GEODETIC))[:2])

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
