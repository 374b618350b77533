"""Heights above a geoid to heights above the WGS84 ellipsoid, through pyproj: h = H + N.

SRTM and Copernicus DEMs give orthometric heights H above the EGM96 or EGM2008 geoid; every
estimator here works with ellipsoidal heights h. The undulation N of the geoid above the
ellipsoid comes from a grid (NOAA GTX or PROJ GeoTIFF) that PROJ interpolates bilinearly
(``+proj=vgridshift``): the grid the user names, or the one PROJ's own transformation from the
vertical CRS to WGS84 3D picks from its data directory (``pyproj.datadir``, ``PROJ_DATA``).
PROJ's "ballpark" fallback (N = 0, off by up to 100 m) is never taken: without a grid the
conversion is refused.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyproj
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer
from pyproj.crs import CompoundCRS
from pyproj.exceptions import ProjError
from pyproj.transformer import TransformerGroup

from gtsam_mig.plumbing.errors import InputError

#: The vertical CRS of SRTM heights (.hgt tiles say nothing themselves): EGM96 height.
SRTM_VERTICAL_CRS = CRS.from_epsg(5773)
#: The vertical CRS of Copernicus DEM GLO-30/GLO-90 heights (stated in the product's documentation): EGM2008 height.
COPERNICUS_VERTICAL_CRS = CRS.from_epsg(3855)
_WGS84_2D, _WGS84_3D = CRS.from_epsg(4326), CRS.from_epsg(4979)


@dataclass(frozen=True)
class GeoidModel:
    """The geoid of a vertical CRS as pyproj evaluates it.

    Attributes
    ----------
    vertical_crs : CRS
        The heights' vertical CRS (e.g. EGM96 height, EPSG:5773).
    source : str
        The grid given, or the PROJ operation chosen (its name and pipeline).
    """

    vertical_crs: CRS
    source: str
    transformer: Transformer = field(repr=False)

    @classmethod
    def of(cls, vertical_crs: CRS | str, grid: str | Path | None = None) -> GeoidModel:
        """The geoid of `vertical_crs`, from `grid` when given, else from PROJ's data directory.

        Raises
        ------
        InputError
            `grid` missing or unreadable by PROJ; no grid found for `vertical_crs` (the message
            names the grid PROJ looks for and where to put it).
        """
        vertical = CRS.from_user_input(vertical_crs)
        if grid is not None:
            path = Path(grid).expanduser().resolve()
            if not path.is_file():
                raise InputError(f"the geoid grid {grid} does not exist")
            # vgridshift's forward direction adds the grid value: z_out = z_in + N (PROJ's multiplier)
            pipeline = (
                f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
                f"+step +proj=vgridshift +grids={path} +multiplier=1 +step +proj=unitconvert +xy_in=rad +xy_out=deg"
            )
            try:
                transformer = Transformer.from_pipeline(pipeline)
            except ProjError as exc:
                raise InputError(
                    f"PROJ cannot read the geoid grid {grid} (GTX or GeoTIFF of undulations): {exc}"
                ) from exc
            return cls(vertical, f"grid {path}", transformer)
        source = CompoundCRS(f"WGS 84 + {vertical.name}", [_WGS84_2D, vertical])
        try:
            with warnings.catch_warnings():  # pyproj warns of the missing grid; the error below names it
                warnings.simplefilter("ignore", UserWarning)
                group = TransformerGroup(source, _WGS84_3D, always_xy=True)
        except ProjError as exc:
            raise InputError(f"pyproj cannot relate {vertical.name!r} to WGS84 ellipsoidal heights: {exc}") from exc
        # a ballpark horizontal step (WGS 84 for a national datum's frame) leaves heights alone; a ballpark
        # vertical one is N = 0
        usable = [t for t in group.transformers if "ballpark vertical" not in t.description.lower()]
        if not usable:
            grids = sorted({g.short_name for op in group.unavailable_operations for g in op.grids if not g.available})
            needed = f" (PROJ looks for {', '.join(grids)})" if grids else ""
            raise InputError(
                f"heights above {vertical.name!r} need a geoid grid to become ellipsoidal, and none was found{needed}: "
                f"give one with --geoid GRID (DEM.open(geoid=...)) or put it in PROJ's data directory "
                f"{pyproj.datadir.get_data_dir()}"
            )
        return cls(vertical, f"{usable[0].description}: {usable[0].definition}", usable[0])

    def undulation(self, lon: ArrayLike, lat: ArrayLike) -> NDArray[np.float64]:
        """N (m) at WGS84 longitudes, latitudes (degrees).

        Raises
        ------
        InputError
            A point the grid does not cover (the first is named).
        """
        lon, lat = np.asarray(lon, dtype=float), np.asarray(lat, dtype=float)
        n = np.asarray(self.transformer.transform(lon, lat, np.zeros_like(lon))[2], dtype=float)
        bad = ~np.isfinite(n)
        if bad.any():
            k = np.unravel_index(np.argmax(bad), bad.shape)
            raise InputError(
                f"the geoid ({self.source}) does not cover lon {lon[k]:.6f}, lat {lat[k]:.6f} "
                f"({int(bad.sum())} point(s) outside it)"
            )
        return n

    def ellipsoidal_heights(self, lon: ArrayLike, lat: ArrayLike, orthometric: ArrayLike) -> NDArray[np.float64]:
        """h = H + N; NaN heights (holes) stay NaN and need no undulation."""
        heights = np.array(orthometric, dtype=float)
        known = np.isfinite(heights)
        lon, lat = np.broadcast_to(lon, heights.shape), np.broadcast_to(lat, heights.shape)
        heights[known] += self.undulation(lon[known], lat[known])
        return heights
