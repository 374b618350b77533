"""Opening the images of a stack: GeoTIFFs (any GDAL raster) with RPC tags, or RPC files.

An image's id is its file name without extension, as in the tie-point and GCP files. Rasters
need the ``raster`` extra; RPC files (DigitalGlobe ISD, RPC text, DIMAP, VRT, JSON) need none. A
DigitalGlobe ISD brings its physical pushbroom model too
(:func:`~gtsam_mig.sensors.dg_isd.read_digitalglobe_isd`, :attr:`StackImage.isd`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from gtsam_mig.imagery.stack import StackImage
from gtsam_mig.io.geotiff import open_geotiff
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.rpc import RPCModel
from gtsam_mig.sensors.rpc_readers import read_rpc

#: File suffixes opened through GDAL (the RPC from the raster's tags or sidecar).
RASTER_SUFFIXES = (".tif", ".tiff", ".vrt", ".ntf", ".jp2", ".img")


def load_images(paths: Sequence[str | Path], physical: bool = False) -> list[StackImage]:
    """Open each image as a :class:`~gtsam_mig.imagery.stack.StackImage` (module docstring).

    With `physical`, a DigitalGlobe ISD's pushbroom model is read too (a stricter reader than
    its RPC's: optical distortion or non-uniform line timing are refused).

    Raises
    ------
    FileFormatError
        An image without an RPC, an unreadable file.
    InputError
        Two images with the same id.
    """
    images = []
    for path in map(Path, paths):
        if path.suffix.lower() in RASTER_SUFFIXES:
            tiff = open_geotiff(path)
            images.append(StackImage(tiff.image_id, str(path), tiff.rpc, tiff.size, True, tiff.dtype))
        else:
            rpc_file = read_rpc(path)
            name = path.name.split(".")[0]
            rpc = RPCModel(rpc_file.model.coefficients, name=name)
            isd = read_digitalglobe_isd(path) if physical and rpc_file.format == "digitalglobe_isd" else None
            images.append(StackImage(name, str(path), rpc, rpc_file.image_size, False, isd=isd))
    ids = [im.image_id for im in images]
    if len(set(ids)) != len(ids):
        raise InputError(f"two images share an id (file name without extension): {ids}")
    return images
