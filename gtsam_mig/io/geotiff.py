"""GeoTIFF images with RPC tags, read through rasterio (GDAL): the RPC and windows of pixels.

Pixel convention. GDAL keeps an RPC's image coordinates as given by RPC00B, with (0, 0) the
*centre* of the first pixel, and adds half a pixel when it converts them to its own
corner-based pixel space (``rasterio.transform.RPCTransformer.rowcol`` returns ours + 0.5;
tested). That is the package's convention, so the tags are used unchanged. Airbus DIMAP counts
from 1: the same Pleiades RPC has LINE_OFF / SAMP_OFF larger by exactly 1 in the DIMAP XML
(:func:`gtsam_mig.sensors.rpc_readers.read_rpc` shifts it; ``tests/test_geotiff.py`` checks the
two readers agree). OpenCV's keypoint coordinates also put integer values at pixel centres.

Large images are never read whole: :meth:`GeoTiffImage.read_window` reads one window, and the
matcher reads tiles.

Requires the ``raster`` extra (``pip install gtsam-mig[raster]``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.plumbing.extras import require_rasterio
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_readers import RPCFile, coefficients_from_metadata


@dataclass(frozen=True)
class GeoTiffImage:
    """An image file with its RPC, opened lazily (no pixels are held).

    Attributes
    ----------
    path : Path
    image_id : str
        The file name without its extension (the tie-point and GCP files' image name).
    rpc : RPCModel
    size : (columns, rows)
    dtype : str
    """

    path: Path
    image_id: str
    rpc: RPCModel
    size: tuple[int, int]
    dtype: str

    @property
    def rpc_file(self) -> RPCFile:
        return RPCFile(self.rpc, "geotiff", self.size, None, str(self.path))

    def read_window(self, col: int, row: int, width: int, height: int, band: int = 1) -> NDArray[np.float32]:
        """Pixels of the window whose top-left pixel is (col, row), clipped to the image, as float32."""
        rasterio = require_rasterio()
        from rasterio.windows import Window

        col0, row0 = max(int(col), 0), max(int(row), 0)
        col1, row1 = min(int(col) + int(width), self.size[0]), min(int(row) + int(height), self.size[1])
        if col1 <= col0 or row1 <= row0:
            raise InputError(f"window ({col}, {row}, {width} x {height}) lies outside {self.image_id} ({self.size[0]} x {self.size[1]})")
        with rasterio.open(self.path) as dataset:
            return dataset.read(band, window=Window(col0, row0, col1 - col0, row1 - row0)).astype(np.float32)


def open_geotiff(path: str | Path, image_id: str | None = None) -> GeoTiffImage:
    """Open a GeoTIFF (any GDAL raster) and read its RPC from the RPC metadata domain.

    Raises
    ------
    FileFormatError
        Not readable by GDAL, no RPC (neither tags nor an ``.RPB`` / ``_rpc.txt`` sidecar,
        which GDAL also reads), or a malformed RPC field
        (:func:`~gtsam_mig.sensors.rpc_readers.coefficients_from_metadata`).
    """
    rasterio = require_rasterio()
    path = Path(path)
    try:
        with rasterio.open(path) as dataset:
            rpcs = dataset.tags(ns="RPC")  # the text: rasterio's parsed RPC takes GDAL's 0 for a non-number
            size = (dataset.width, dataset.height)
            dtype = dataset.dtypes[0]
    except rasterio.errors.RasterioIOError as exc:
        raise FileFormatError(f"GDAL cannot read the image: {exc}", path) from exc
    if not rpcs:
        raise FileFormatError(
            "the image has no RPC (no RPC tags, no .RPB or _rpc.txt sidecar); give the RPC file instead", path
        )
    name = path.stem if image_id is None else image_id
    return GeoTiffImage(path, name, RPCModel(coefficients_from_metadata(rpcs, path), name=name), size, dtype)
