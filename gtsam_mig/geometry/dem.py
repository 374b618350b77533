"""Digital elevation / surface models: a height grid, its heights and slopes anywhere in it.

A :class:`DEM` is a grid of ellipsoidal heights (m) in any horizontal CRS pyproj can relate to
its body's geodetic coordinates (a UTM DSM, a geographic DEM, a Mars equirectangular DTM...), with
NaN holes and its own vertical uncertainty sigma_d, its horizontal registration sigma_xy and a
common vertical offset sigma_z. The body is the grid CRS's (:attr:`DEM.body`, Earth's WGS84 for any
terrestrial CRS). Queries come in the body's longitude (east)/latitude and go through pyproj into
the grid's CRS; heights are
bilinear between posts (the posts are the pixel centres, GDAL's pixel-is-area convention).
:meth:`DEM.height_variance` is the variance of the DEM's height at a fixed place,

    s^2 = sigma_d^2 + sigma_z^2 + |grad D|^2 sigma_xy^2,

which its users weight it by: :func:`gtsam_mig.estimation.dem_location.locate_on_dem` (one ray
meets the surface), :class:`gtsam_mig.geometry.dem_height.DemHeightModel` (the DEM as a height
measurement in bundle adjustment) and :meth:`DEM.valid_height_at` (heights at (lon, lat) that
must exist, off the grid or in a hole is an error: the Landsat filter's ``height_at``).

Reading GeoTIFFs needs the ``raster`` extra (``pip install gtsam-mig[raster]``); a DEM can also
be built from arrays. :meth:`DEM.open` reads any GDAL raster, SRTM ``.hgt`` and ``.hgt.zip`` tiles
too; heights whose file declares a vertical CRS on a geoid (a compound CRS such as
EPSG:4326+5773; every SRTM tile: EGM96; a Copernicus DEM tile by its product name: EGM2008)
become ellipsoidal, h = H + N, through :class:`gtsam_mig.geodesy.geoid.GeoidModel`. Another
file that declares no vertical CRS is taken as ellipsoidal unless ``vertical_crs`` says.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer

from gtsam_mig.geodesy.bodies import Body, body_of
from gtsam_mig.geodesy.frames import LocalFrame, require_longitude_east
from gtsam_mig.geodesy.geoid import COPERNICUS_VERTICAL_CRS, SRTM_VERTICAL_CRS, GeoidModel
from gtsam_mig.plumbing.errors import FileFormatError, GeometryError, InputError, OutsideImageError
from gtsam_mig.plumbing.extras import require_rasterio
from gtsam_mig.plumbing.validation import finite_array

#: How Copernicus DEM tiles are named (``Copernicus_DSM_COG_10_N43_00_E005_00_DEM.tif``).
COPERNICUS_PREFIX = "Copernicus_DSM_"
#: Plausible heights (m) above the ellipsoid: below the deepest trench, above the highest summit.
_LOWEST, _HIGHEST = -12_000.0, 10_000.0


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
    geoid : str
        The geoid whose undulation :meth:`open` added to the file's orthometric heights, and its
        source (empty: the file's heights were ellipsoidal).
    """

    heights: NDArray[np.float64]
    transform: NDArray[np.float64]
    crs: CRS
    sigma: float
    path: str = ""
    horizontal_sigma: float = 0.0
    offset_sigma: float = 0.0
    geoid: str = ""

    def __post_init__(self) -> None:
        heights = np.asarray(self.heights, dtype=float)
        if heights.ndim != 2 or min(heights.shape) < 2:
            raise InputError(f"a DEM needs a 2D grid of at least 2 x 2 posts, got shape {heights.shape}")
        if not np.any(np.isfinite(heights)):
            raise InputError(f"the DEM {self.path or ''} has no valid height")
        heights = np.where(np.isfinite(heights), heights, np.nan)
        implausible = np.isfinite(heights) & ((heights < _LOWEST) | (heights > _HIGHEST))
        if implausible.any():
            k = np.unravel_index(np.argmax(implausible), heights.shape)
            raise InputError(
                f"the DEM {self.path or ''} has {int(implausible.sum())} post(s) at heights no place on Earth has "
                f"(e.g. {heights[k]:.6g} m at row {k[0]}, col {k[1]}): an undeclared nodata value? declare it "
                "(gdal_edit.py -a_nodata VALUE) or set those posts to NaN"
            )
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
                f"the DEM's CRS {crs.name!r} has a vertical datum (heights above a geoid?); give ellipsoidal heights "
                "(WGS84 on Earth) and a horizontal CRS, or read the file with DEM.open, which converts them"
            )
        body = body_of(crs)
        require_longitude_east(crs)
        try:
            to_grid = Transformer.from_crs(body.geographic_2d, crs, always_xy=True)
            probe = np.array(to_grid.transform(*self.centre_lonlat(t, heights.shape, crs)))
        except Exception as exc:  # pyproj raises several types for unrelated datums
            raise InputError(f"pyproj cannot relate the DEM's CRS {crs.name!r} to {body.name}: {exc}") from exc
        if not np.all(np.isfinite(probe)):
            raise InputError(f"pyproj cannot relate the DEM's CRS {crs.name!r} to {body.name} (non-finite coordinates)")
        object.__setattr__(self, "heights", heights)
        object.__setattr__(self, "transform", t)
        object.__setattr__(self, "crs", crs)
        object.__setattr__(self, "sigma", float(self.sigma))
        object.__setattr__(self, "_to_grid", to_grid)
        object.__setattr__(self, "_to_lonlat", Transformer.from_crs(crs, body.geographic_2d, always_xy=True))

    @property
    def body(self) -> Body:
        """The body the grid is on (its CRS's; Earth's WGS84 for any terrestrial CRS)."""
        return body_of(self.crs)

    @staticmethod
    def centre_lonlat(t: NDArray[np.float64], shape: tuple[int, int], crs: CRS) -> tuple[float, float]:
        """Longitude, latitude of the grid's centre on its body (degrees)."""
        col, row = shape[1] / 2, shape[0] / 2
        x, y = t[0] + t[1] * col + t[2] * row, t[3] + t[4] * col + t[5] * row
        lon, lat = Transformer.from_crs(crs, body_of(crs).geographic_2d, always_xy=True).transform(x, y)
        return lon, lat

    @classmethod
    def open(cls, path: str | Path, sigma: float, bounds: tuple[float, float, float, float] | None = None,
             margin: int = 2, horizontal_sigma: float = 0.0, offset_sigma: float = 0.0,
             geoid: str | Path | None = None, vertical_crs: str | None = None) -> DEM:
        """Read a GeoTIFF (any GDAL raster, SRTM ``.hgt`` / ``.hgt.zip``) DEM, only the window
        covering `bounds` when given; heights above a geoid become ellipsoidal (module docstring).

        Parameters
        ----------
        sigma : float
            Vertical 1-sigma of the heights (m); for a product quoting LE90, LE90 / 1.6449.
        bounds : (lon_min, lat_min, lon_max, lat_max), optional
            On the grid's body (longitude east). Read only the posts covering this box (plus `margin` posts).
        geoid : path, optional
            The undulation grid (GTX, GeoTIFF) of the file's vertical CRS; by default PROJ's own
            (from its data directory). Unused for a file of ellipsoidal heights.
        vertical_crs : str, optional
            The vertical CRS of a file that declares none (e.g. ``"EPSG:3855"``, EGM2008 height);
            by default such a file's heights are ellipsoidal, but for an SRTM tile (EGM96) and a
            Copernicus DEM tile named ``Copernicus_DSM_...`` (EGM2008).

        Raises
        ------
        FileFormatError
            Unreadable by GDAL.
        InputError
            No CRS; a CRS pyproj cannot relate to its body's geodetic coordinates; `bounds` outside
            the grid; heights on a geoid with no grid found or a grid not covering the posts.
        """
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
            vertical = None
            if crs.is_compound:
                crs, vertical = crs.sub_crs_list[0], crs.sub_crs_list[1]
                if vertical_crs is not None:
                    raise InputError(f"the DEM {path} declares its vertical CRS ({vertical.name}); vertical_crs is for files "
                                     "that declare none")
            elif vertical_crs is not None:
                vertical = CRS.from_user_input(vertical_crs)
                if not vertical.is_vertical:
                    raise InputError(f"vertical_crs must be a vertical CRS (e.g. EPSG:3855, EGM2008 height), got "
                                     f"{vertical.name!r}")
            elif dataset.driver == "SRTMHGT":  # SRTM heights are EGM96 by the product's definition, the tile says nothing
                vertical = SRTM_VERTICAL_CRS
            elif path.name.startswith(COPERNICUS_PREFIX):  # GLO-30/90 tiles state EGM2008 only in their documentation
                vertical = COPERNICUS_VERTICAL_CRS
            window = Window(0, 0, dataset.width, dataset.height)
            if bounds is not None:
                to_grid = Transformer.from_crs(body_of(crs).geographic_2d, crs, always_xy=True)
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
        transform = np.array([t.c, t.a, t.b, t.f, t.d, t.e])
        geoid_source = ""
        if vertical is not None:
            model = GeoidModel.of(vertical, geoid)
            cols, rows = np.meshgrid(np.arange(heights.shape[1]) + 0.5, np.arange(heights.shape[0]) + 0.5)  # posts
            x, y = t.c + t.a * cols + t.b * rows, t.f + t.d * cols + t.e * rows
            lon, lat = Transformer.from_crs(crs, CRS.from_epsg(4326), always_xy=True).transform(x, y)
            heights = model.ellipsoidal_heights(lon, lat, heights)
            geoid_source = f"{vertical.name} ({model.source})"
        return cls(heights, transform, crs, sigma, str(path), horizontal_sigma, offset_sigma, geoid_source)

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
        col, row = self._grid_xy(frame.to_crs(probes, self.body.geodetic))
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

    def post_spacing_m(self, frame: LocalFrame, enu: NDArray[np.float64]) -> float:
        """One post spacing in metres near `enu` (the grid may be in degrees)."""
        lon, lat, _ = frame.to_crs(enu, self.body.geodetic)
        x, y = self._to_grid.transform(lon, lat)  # type: ignore[attr-defined]
        t = self.transform
        ends = np.array([[lon, lat], self._to_lonlat.transform(x + t[1], y + t[4])])  # type: ignore[attr-defined]
        enu_ends = frame.from_crs(np.column_stack([ends, np.zeros(2)]), self.body.geodetic)
        return float(np.linalg.norm(enu_ends[1, :2] - enu_ends[0, :2]))


