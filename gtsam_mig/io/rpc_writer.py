"""Write RPC00B models in formats other tools read: RPC text and GDAL VRT.

* :func:`write_rpc_text` -- the ``KEY: value`` RPC text GDAL reads as an ``<image>_rpc.txt``
  sidecar (GDAL's RPC text layout: ``LINE_OFF: ... pixels``, ``LINE_NUM_COEFF_1`` .. ``_20``),
  which rpcm, s2p and ASP also read, and :func:`gtsam_mig.sensors.rpc_readers.read_rpc` reads
  back. Image coordinates are GDAL's: 0-based, (0, 0) the centre of the first pixel.
* :func:`write_rpc_vrt` -- a GDAL VRT that shows an existing image (not copied; by a path relative
  to the VRT where there is one) with this RPC in its ``RPC`` metadata domain: any GDAL-based tool (rasterio, s2p, QGIS, gdalwarp -rpc) opens the
  image with the adjusted RPC; the VRT's own RPC wins over the source image's tags.

ERR_BIAS / ERR_RAND of None (unknown) are written as -1, RPC00B's "unknown".
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from gtsam_mig.plumbing.errors import FileFormatError
from gtsam_mig.sensors.rpc import RPCCoefficients

_GDAL_TYPES = {"uint8": "Byte", "int8": "Int8", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32",
               "int32": "Int32", "float32": "Float32", "float64": "Float64"}


def rpc_fields(c: RPCCoefficients) -> dict[str, str]:
    """GDAL's RPC metadata keys and values (polynomials as 20 space-separated numbers)."""
    def number(value: float | None) -> str:
        return "-1" if value is None else repr(float(value))

    return {
        "ERR_BIAS": number(c.err_bias), "ERR_RAND": number(c.err_rand),
        "LINE_OFF": number(c.line_offset), "SAMP_OFF": number(c.samp_offset),
        "LAT_OFF": number(c.lat_offset), "LONG_OFF": number(c.lon_offset), "HEIGHT_OFF": number(c.height_offset),
        "LINE_SCALE": number(c.line_scale), "SAMP_SCALE": number(c.samp_scale),
        "LAT_SCALE": number(c.lat_scale), "LONG_SCALE": number(c.lon_scale), "HEIGHT_SCALE": number(c.height_scale),
        "LINE_NUM_COEFF": " ".join(repr(float(v)) for v in c.line_num),
        "LINE_DEN_COEFF": " ".join(repr(float(v)) for v in c.line_den),
        "SAMP_NUM_COEFF": " ".join(repr(float(v)) for v in c.samp_num),
        "SAMP_DEN_COEFF": " ".join(repr(float(v)) for v in c.samp_den),
    }


_UNITS = {"ERR_BIAS": "meters", "ERR_RAND": "meters", "LINE_OFF": "pixels", "SAMP_OFF": "pixels", "LAT_OFF": "degrees",
          "LONG_OFF": "degrees", "HEIGHT_OFF": "meters", "LINE_SCALE": "pixels", "SAMP_SCALE": "pixels",
          "LAT_SCALE": "degrees", "LONG_SCALE": "degrees", "HEIGHT_SCALE": "meters"}


def write_rpc_text(path: str | Path, coefficients: RPCCoefficients) -> Path:
    """Write GDAL's ``_rpc.txt`` layout (module docstring)."""
    path = Path(path)
    fields = rpc_fields(coefficients)
    lines = [f"{key}: {fields[key]} {unit}" for key, unit in _UNITS.items()]
    for key in ("LINE_NUM_COEFF", "LINE_DEN_COEFF", "SAMP_NUM_COEFF", "SAMP_DEN_COEFF"):
        lines += [f"{key}_{k}: {value}" for k, value in enumerate(fields[key].split(), 1)]
    try:
        path.write_text("\n".join(lines) + "\n", encoding="ascii")
    except OSError as exc:
        raise FileFormatError(f"cannot write the RPC file: {exc}", path) from exc
    return path


def _source_name(image: Path, vrt: Path) -> tuple[str, bool]:
    """The image's name as the VRT refers to it: relative to the VRT's folder when there is such a
    path (GDAL's own habit: the folder holding both can move), else absolute (another drive on Windows)."""
    image, folder = image.resolve(), vrt.resolve().parent
    try:
        return Path(os.path.relpath(image, folder)).as_posix(), True
    except ValueError:
        return str(image), False


def write_rpc_vrt(path: str | Path, coefficients: RPCCoefficients, image: str | Path, size: tuple[int, int],
                  dtype: str, bands: int = 1) -> Path:
    """Write a VRT showing `image` (columns x rows `size`, numpy `dtype`) with this RPC (module docstring)."""
    path = Path(path)
    if dtype not in _GDAL_TYPES:
        raise FileFormatError(f"no GDAL type for pixels of dtype {dtype}", path)
    width, height = (int(v) for v in size)
    root = ET.Element("VRTDataset", rasterXSize=str(width), rasterYSize=str(height))
    metadata = ET.SubElement(root, "Metadata", domain="RPC")
    for key, value in rpc_fields(coefficients).items():
        ET.SubElement(metadata, "MDI", key=key).text = value
    source_name, relative = _source_name(Path(image), path)
    for band in range(1, bands + 1):
        element = ET.SubElement(root, "VRTRasterBand", dataType=_GDAL_TYPES[dtype], band=str(band))
        source = ET.SubElement(element, "SimpleSource")
        ET.SubElement(source, "SourceFilename", relativeToVRT=str(int(relative))).text = source_name
        ET.SubElement(source, "SourceBand").text = str(band)
        rect = {"xOff": "0", "yOff": "0", "xSize": str(width), "ySize": str(height)}
        ET.SubElement(source, "SrcRect", rect)
        ET.SubElement(source, "DstRect", rect)
    ET.indent(root)
    try:
        ET.ElementTree(root).write(path, encoding="unicode")
    except OSError as exc:
        raise FileFormatError(f"cannot write the VRT: {exc}", path) from exc
    return path


def same_coefficients(a: RPCCoefficients, b: RPCCoefficients, rtol: float = 1e-15) -> bool:
    """Whether two coefficient sets are equal to `rtol` (the round-trip check of the tests and CLI)."""
    scalars = ("line_offset", "line_scale", "samp_offset", "samp_scale", "lat_offset", "lat_scale", "lon_offset",
               "lon_scale", "height_offset", "height_scale")
    return all(np.isclose(getattr(a, k), getattr(b, k), rtol=rtol, atol=0) for k in scalars) and all(
        np.allclose(getattr(a, k), getattr(b, k), rtol=rtol, atol=0) for k in ("line_num", "line_den", "samp_num", "samp_den")
    )
