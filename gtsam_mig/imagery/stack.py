"""The images of a bundle: the stack the pipeline adjusts, and what it needs of an image.

A :class:`StackImage` is one image of the stack (its id, the file it came from, its RPC, its
size when known); :mod:`gtsam_mig.io.images` opens them from GeoTIFFs and RPC files. Matching
reads pixels through :class:`RasterImage`, which :class:`~gtsam_mig.io.geotiff.GeoTiffImage`
is. Images are named in tie-point files by file name, full path or stem (:func:`image_lookup`),
in GCP files by exact path or, without a folder, file name (:func:`gcp_image_lookup`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.dg_isd import DigitalGlobeImage
from gtsam_mig.sensors.rpc import RPCModel


class ImageNameWarning(UserWarning):
    """A GCP file names an image by its stem only: taken, but the name could fit another file."""


class RasterImage(Protocol):
    """An image whose pixels can be read by window, with its RPC (what matching needs).

    Attributes
    ----------
    image_id : str
    rpc : RPCModel
    size : (columns, rows)
    """

    image_id: str
    rpc: RPCModel
    size: tuple[int, int]

    def read_window(self, col: int, row: int, width: int, height: int, band: int = 1) -> NDArray[np.float32]:
        """Pixels of the window whose top-left pixel is (col, row), clipped to the image."""
        ...


@dataclass(frozen=True)
class StackImage:
    """One image of the stack.

    Attributes
    ----------
    image_id : str
    path : str
    rpc : RPCModel
    size : (columns, rows) or None
        None when the file does not say (an RPC text file).
    raster : bool
        The file is an image GDAL reads (an adjusted VRT can show it).
    dtype : str
    isd : DigitalGlobeImage or None
        The physical model of a DigitalGlobe ISD (its RPC is :attr:`rpc`): the bundle can adjust
        a subset of its 18 parameters instead of an image-space bias.
    """

    image_id: str
    path: str
    rpc: RPCModel
    size: tuple[int, int] | None
    raster: bool
    dtype: str = ""
    isd: DigitalGlobeImage | None = None

    def contains(self, pixels: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether pixels (n, 2) fall on the image (the RPC's image box when the size is unknown)."""
        pixels = np.atleast_2d(pixels)
        if self.size is not None:
            return np.all((pixels >= -0.5) & (pixels <= np.array(self.size) - 0.5), axis=1)
        c = self.rpc.coefficients
        return (np.abs(pixels[:, 0] - c.samp_offset) <= abs(c.samp_scale)) & (np.abs(pixels[:, 1] - c.line_offset) <= abs(c.line_scale))


def default_height_range(rpcs: Sequence[RPCModel]) -> tuple[float, float]:
    """The heights all the RPCs are fitted for: the intersection of their HEIGHT_OFF +/- HEIGHT_SCALE."""
    low = max(r.coefficients.height_offset - abs(r.coefficients.height_scale) for r in rpcs)
    high = min(r.coefficients.height_offset + abs(r.coefficients.height_scale) for r in rpcs)
    if not high > low:
        raise InputError("the RPCs' height validity ranges do not overlap; give height_range")
    return float(low), float(high)


def footprint(images: Sequence[StackImage | RasterImage], height_range: tuple[float, float] | None = None, margin_deg: float = 1e-3) -> tuple[float, float, float, float]:
    """(lon_min, lat_min, lon_max, lat_max) of the images' corners at the ends of `height_range`
    (default the RPCs' common height range): the part of a DEM the adjustment may touch.
    Any image with an ``rpc`` and a ``size`` (None: the RPC's image box) will do."""
    heights = default_height_range([im.rpc for im in images]) if height_range is None else height_range
    ground = []
    for im in images:
        if im.size is not None:
            w, h = im.size[0] - 0.5, im.size[1] - 0.5
            corners = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])
        else:
            c = im.rpc.coefficients
            corners = np.array([[c.samp_offset + sx * c.samp_scale, c.line_offset + sy * c.line_scale] for sx in (-1, 1) for sy in (-1, 1)])
        for height in heights:
            ground.append(im.rpc.image_to_ground_many(corners, height))
    ground = np.concatenate(ground)
    return (float(ground[:, 0].min() - margin_deg), float(ground[:, 1].min() - margin_deg),
            float(ground[:, 0].max() + margin_deg), float(ground[:, 1].max() + margin_deg))


def image_lookup(names: Sequence[str], stack_ids: Sequence[str], stack_paths: Sequence[str]) -> list[int | None]:
    """Position in the stack of each image name (full path, file name or stem), None if absent."""
    keys: dict[str, int] = {}
    for k, (image_id, full) in enumerate(zip(stack_ids, stack_paths)):
        for key in (full, Path(full).name, Path(full).stem, image_id):
            keys.setdefault(key, k)
    return [keys.get(n, keys.get(Path(n).name, keys.get(Path(n).stem))) for n in names]


def gcp_image_lookup(names: Sequence[str], stack_ids: Sequence[str], stack_paths: Sequence[str]) -> list[int | None]:
    """Position in the stack of each image a GCP file names, None if absent: the exact path (as
    given, or the same file), else, for a name without a folder, the file name -- as ASP
    matches them (a pair's ``pair/img_01.tif`` is not the triplet's ``img_01.tif``). A name
    matching only an image's stem or id is taken with an :class:`ImageNameWarning`.

    Raises
    ------
    InputError
        A file name that fits two images of the stack.
    """
    resolved = [Path(p).resolve() for p in stack_paths]
    found: list[int | None] = []
    for name in names:
        path = Path(name)
        exact = [k for k, full in enumerate(stack_paths) if name == full or path.resolve() == resolved[k]]
        by_name = [k for k, full in enumerate(stack_paths) if path.name == name and Path(full).name == name]
        by_stem = [k for k, (image_id, full) in enumerate(zip(stack_ids, stack_paths))
                   if path.name == name and name in (image_id, Path(full).stem)]
        for matches in (exact, by_name, by_stem):
            if len(set(matches)) > 1:
                raise InputError(f"the GCP image {name!r} fits {len(set(matches))} images: "
                                 f"{', '.join(stack_paths[k] for k in sorted(set(matches)))}")
            if matches:
                if matches is by_stem:
                    warnings.warn(f"the GCP image {name!r} is taken for {stack_paths[matches[0]]} by its stem only",
                                  ImageNameWarning, stacklevel=2)
                found.append(matches[0])
                break
        else:
            found.append(None)
    return found
