"""The optional dependencies that only some users need: imported where they are used, or a
:class:`~gtsam_mig.plumbing.errors.MigError` that names the extra to install.

numba (``fast``) has its own switch, :mod:`gtsam_mig.plumbing.compiled`, and dask.distributed
(``dask``) its runner, :mod:`gtsam_mig.plumbing.distributed`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from gtsam_mig.plumbing.errors import MigError


def require_rasterio() -> ModuleType:
    """Import rasterio (GDAL), or raise a MigError naming the ``raster`` extra."""
    return _require("rasterio", "reading GeoTIFFs needs rasterio", "raster")


def require_cv2() -> ModuleType:
    """Import OpenCV, or raise a MigError naming the ``match`` extra."""
    return _require("cv2", "feature matching needs OpenCV", "match")


def _require(module: str, needed_for: str, extra: str) -> ModuleType:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MigError(f"{needed_for}: pip install gtsam-mig[{extra}]") from exc
