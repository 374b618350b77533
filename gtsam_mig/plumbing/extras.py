"""The optional dependencies that only some users need: imported where they are used, or a
:class:`~gtsam_mig.plumbing.errors.MigError` that names the extra to install.

numba (``fast``) has its own switch, :mod:`gtsam_mig.plumbing.compiled`, and dask.distributed
(``dask``) its runner, :mod:`gtsam_mig.plumbing.distributed`.
"""

from __future__ import annotations

from types import ModuleType

from gtsam_mig.plumbing.errors import MigError


def require_rasterio() -> ModuleType:
    """Import rasterio (GDAL), or raise a MigError naming the ``raster`` extra."""
    try:
        import rasterio
    except ImportError as exc:
        raise MigError("reading GeoTIFFs needs rasterio: pip install gtsam-mig[raster]") from exc
    return rasterio


def require_cv2() -> ModuleType:
    """Import OpenCV, or raise a MigError naming the ``match`` extra."""
    try:
        import cv2
    except ImportError as exc:
        raise MigError("feature matching needs OpenCV: pip install gtsam-mig[match]") from exc
    return cv2
