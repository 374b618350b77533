"""Rebuild the small Pleiades crops of this folder from the s2p test images (provenance: SOURCE.md).

    python tests/data/pleiades/make_crops.py /path/to/images   # the folder with pleiades_pair/ and pleiades_triplet/

Each crop is a SIZE x SIZE window of the original GeoTIFF, its RPC moved with it (SAMP_OFF and
LINE_OFF minus the window's first column and row: exact). The triplet windows are centred on
where the s2p DSM's central post projects into each image; the pair's on where image 1's centre
at the ground's height (PAIR_HEIGHT) projects. The DSM crop covers the triplet crops' common ground.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import rasterio
from pyproj import CRS
from rasterio.rpc import RPC
from rasterio.windows import Window

from gtsam_mig.geodesy.frames import GEODETIC, as_3d_crs, transform
from gtsam_mig.io.geotiff import open_geotiff

SIZE = 320
#: The pair's ground height (m): the median of its tie points' heights (`gtsam-mig match` on the full images).
PAIR_HEIGHT = 2300.0
HERE = Path(__file__).parent


def crop(source: Path, target: Path, centre_pixel: np.ndarray) -> None:
    col0, row0 = (int(round(v)) - SIZE // 2 for v in centre_pixel)
    with rasterio.open(source) as src:
        col0 = min(max(col0, 0), src.width - SIZE)
        row0 = min(max(row0, 0), src.height - SIZE)
        pixels = src.read(1, window=Window(col0, row0, SIZE, SIZE))
        r = src.rpcs
        moved = RPC(height_off=r.height_off, height_scale=r.height_scale, lat_off=r.lat_off, lat_scale=r.lat_scale,
                    line_den_coeff=r.line_den_coeff, line_num_coeff=r.line_num_coeff, line_off=r.line_off - row0,
                    line_scale=r.line_scale, long_off=r.long_off, long_scale=r.long_scale, samp_den_coeff=r.samp_den_coeff,
                    samp_num_coeff=r.samp_num_coeff, samp_off=r.samp_off - col0, samp_scale=r.samp_scale,
                    err_bias=r.err_bias, err_rand=r.err_rand)
    target.parent.mkdir(parents=True, exist_ok=True)
    profile = dict(driver="GTiff", width=SIZE, height=SIZE, count=1, dtype=pixels.dtype, compress="deflate", predictor=2)
    with rasterio.open(target, "w", **profile) as dst:
        dst.write(pixels, 1)
        dst.rpcs = moved
    print(f"{target.relative_to(HERE)}: window col {col0} row {row0} of {source.name}")


def main(images: Path) -> None:
    triplet = images / "pleiades_triplet"
    with rasterio.open(triplet / "s2p_dsm.tif") as dsm:
        dsm_crs, heights, t = dsm.crs, dsm.read(1), dsm.transform
        middle = np.array([dsm.width / 2, dsm.height / 2])
        e, n = t * middle
        h = float(np.nanmedian(heights))
    lonlath = transform(np.array([e, n, h]), as_3d_crs(CRS.from_wkt(dsm_crs.to_wkt())), GEODETIC)
    for k in (1, 2, 3):
        image = open_geotiff(triplet / f"img_0{k}.tif")
        crop(image.path, HERE / "triplet" / image.path.name, image.rpc.ground_to_image(lonlath))
    # the DSM under the crops (they are ~160 m across at 0.5 m GSD): SIZE posts of 0.5 m
    with rasterio.open(triplet / "s2p_dsm.tif") as dsm:
        col0, row0 = (int(v) - SIZE // 2 for v in middle)
        window = Window(col0, row0, SIZE, SIZE)
        profile = dict(dsm.profile, width=SIZE, height=SIZE, transform=dsm.window_transform(window), compress="deflate", predictor=3)
        data = dsm.read(1, window=window)
    with rasterio.open(HERE / "triplet" / "s2p_dsm.tif", "w", **profile) as dst:
        dst.write(data, 1)
    print(f"triplet/s2p_dsm.tif: window col {col0} row {row0}, {np.isnan(data).mean():.0%} NaN")
    pair = images / "pleiades_pair"
    first = open_geotiff(pair / "img_01.tif")
    ground = first.rpc.image_to_ground(np.array(first.size) / 2.0, PAIR_HEIGHT)
    for k in (1, 2):
        image = open_geotiff(pair / f"img_0{k}.tif")
        crop(image.path, HERE / "pair" / image.path.name, image.rpc.ground_to_image(ground))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
