"""Readers for RPC00B models in the formats satellite products ship them in.

:func:`read_rpc` detects the format from the content:

* DigitalGlobe/Maxar ISD XML (``<isd>``: the ``RPB`` section; ERRBIAS/ERRRAND in metres);
* ``KEY: value`` RPC text files (IKONOS, Planet, SkySat; ``LINE_NUM_COEFF_1`` ...; ERR_BIAS,
  ERR_RAND when present);
* Airbus DIMAP v2 (Pleiades, SPOT 6/7; ``Rational_Function_Model``): the *Inverse_Model* is the
  ground-to-image RPC. DIMAP counts pixels from 1 (its direct-model validity domain starts at
  FIRST_ROW = FIRST_COL = 1), so LINE_OFF and SAMP_OFF are shifted by -1 to the zero-based
  convention of the package (GDAL does the same). DIMAP's ERR_BIAS_ROW/COL/X/Y are the rational
  function's fit residuals to Airbus' rigorous model, not RPC00B accuracies: the reader records
  the image's accuracy as unknown;
* GDAL VRT with an ``RPC`` metadata domain (``<MDI key="LINE_NUM_COEFF">`` 20 values);
* JSON with an ``"rpc"`` object of ``row_*``/``col_*``/``lat_*``/``lon_*``/``alt_*`` fields
  (the DFC2019 / Sat-NeRF crops);
* DLR EnMAP metadata (``<level_X>``): one RPC per spectral band (``ROW_NUM_01`` ... under
  ``specific/.../RPC/bandID``), chosen by ``band`` (default 1), with the scene's corner
  coordinates from ``base/spatialCoverage``.

Files ending in ``.xz`` are decompressed on the fly.

Every reader returns an :class:`RPCFile`, with the image corners on the ground when the file
states them (used by the tests to check normalisation and coefficient order).
"""

from __future__ import annotations

import lzma
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.plumbing import strict_json
from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.sensors.rpc import RPCCoefficients, RPCModel

_KEYS = ("LINE_OFF", "SAMP_OFF", "LAT_OFF", "LONG_OFF", "HEIGHT_OFF", "LINE_SCALE", "SAMP_SCALE", "LAT_SCALE", "LONG_SCALE", "HEIGHT_SCALE")
_POLYNOMIALS = ("LINE_NUM_COEFF", "LINE_DEN_COEFF", "SAMP_NUM_COEFF", "SAMP_DEN_COEFF")


@dataclass(frozen=True)
class RPCFile:
    """An RPC read from a file.

    Attributes
    ----------
    model : RPCModel
    format : str
        "digitalglobe_isd", "rpc_text", "dimap", "gdal_vrt", "json" or "enmap".
    image_size : (columns, rows) or None
    corners : (4, 2) image points and (4, 3) lon, lat, h, or None
        Image corners and where the file says they are on the ground.
    path : str
    """

    model: RPCModel
    format: str
    image_size: tuple[int, int] | None
    corners: tuple[NDArray[np.float64], NDArray[np.float64]] | None
    path: str


def _coefficients(values: dict[str, object], path: Path, err_bias: float | None, err_rand: float | None, pixel_origin: float = 0.0) -> RPCCoefficients:
    numbers: dict[str, float] = {}
    polys: dict[str, NDArray[np.float64]] = {}
    for key in _KEYS + _POLYNOMIALS:
        if values.get(key) is None:
            raise FileFormatError(f"missing RPC field {key}", path)
        try:
            if key in _POLYNOMIALS:
                polys[key] = np.asarray(values[key], dtype=float)
            else:
                numbers[key] = float(values[key])  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise FileFormatError(f"RPC field {key} is not numeric: {values[key]!r}", path) from exc
    for name, poly in polys.items():
        if poly.shape != (20,):
            raise FileFormatError(f"{name} needs 20 coefficients, has {poly.size}", path)
    try:
        return RPCCoefficients(
            line_num=polys["LINE_NUM_COEFF"], line_den=polys["LINE_DEN_COEFF"],
            samp_num=polys["SAMP_NUM_COEFF"], samp_den=polys["SAMP_DEN_COEFF"],
            line_offset=numbers["LINE_OFF"] - pixel_origin, line_scale=numbers["LINE_SCALE"],
            samp_offset=numbers["SAMP_OFF"] - pixel_origin, samp_scale=numbers["SAMP_SCALE"],
            lat_offset=numbers["LAT_OFF"], lat_scale=numbers["LAT_SCALE"],
            lon_offset=numbers["LONG_OFF"], lon_scale=numbers["LONG_SCALE"],
            height_offset=numbers["HEIGHT_OFF"], height_scale=numbers["HEIGHT_SCALE"],
            err_bias=err_bias, err_rand=err_rand,
        )
    except InputError as exc:
        raise FileFormatError(str(exc), path) from exc


def coefficients_from_metadata(tags: dict[str, str], path: str | Path) -> RPCCoefficients:
    """RPCCoefficients from GDAL's RPC metadata domain as text (GeoTIFF RPC tags, ``.RPB`` and
    ``_rpc.txt`` sidecars), every field parsed and checked here: GDAL's own parser reads a
    non-numeric value as 0, and GDAL writes a coefficient list of other than 20 numbers as zeros.

    Raises
    ------
    FileFormatError
        A missing or non-numeric field, a coefficient list of other than 20 numbers, a value out
        of range (:class:`~gtsam_mig.sensors.rpc.RPCCoefficients`); the message names the field.
    """
    path = Path(path)
    # a scalar's first token is its value: sidecars carry units ("LINE_OFF: 17961.5 pixels")
    values: dict[str, object] = {k: (str(tags[k]).split() or [""])[0] if tags.get(k) is not None else None for k in _KEYS}
    for key in _POLYNOMIALS:
        if tags.get(key) is not None:
            tokens = str(tags[key]).split()
            try:
                values[key] = [float(t) for t in tokens]
            except ValueError:
                raise FileFormatError(f"RPC field {key} is not a list of numbers: {tags[key]!r}", path) from None
            if len(tokens) == 20 and not any(values[key]):  # type: ignore[arg-type]
                raise FileFormatError(f"RPC field {key} is all zeros: GDAL writes zeros in place of a list it cannot "
                                      "parse (other than 20 numbers) when it writes the RPC tags", path)
    err_bias, err_rand = (accuracy_field(tags.get(k), k, path) for k in ("ERR_BIAS", "ERR_RAND"))
    return _coefficients(values, path, err_bias, err_rand)


def accuracy_field(value: object, field: str, path: str | Path) -> float | None:
    """An RPC00B ERR_BIAS / ERR_RAND value as read from a file: None when unknown.

    Absent (``None``) or negative (RPC00B writes -1) means unknown, never zero. A field that is
    present but empty or not a number (``<ERRBIAS></ERRBIAS>``, ``n/a``) is malformed: every
    reader (text, VRT, ISD here and :func:`~gtsam_mig.sensors.dg_isd.read_digitalglobe_isd`)
    refuses it alike rather than guessing.

    Raises
    ------
    FileFormatError
        Naming the file and the field.
    """
    if value is None:
        return None
    try:
        number = float(value.strip() if isinstance(value, str) else value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise FileFormatError(f"{field} is not a number: {value!r} (write -1 for unknown)", path) from None
    if not np.isfinite(number):
        raise FileFormatError(f"{field} is not finite: {value!r}", path)
    return None if number < 0 else number


def _integer_field(value: object, field: str, path: Path, positive: bool = True) -> int:
    """An image size (rows, columns; positive) or pixel bound (any sign) field: a whole number."""
    try:
        number = float(str(value).strip())
    except ValueError:
        raise FileFormatError(f"{field} is not a number: {value!r}", path) from None
    if not np.isfinite(number) or number != round(number) or (positive and number <= 0):
        raise FileFormatError(f"{field} must be a {'positive ' if positive else ''}whole number, got {value!r}", path)
    return int(number)


def _unique_text(root: ET.Element, where: str, path: Path) -> str | None:
    """The text of the one element at `where` (None when absent); a repeated field is an error,
    since which copy a reader takes is arbitrary."""
    found = root.findall(where)
    if len(found) > 1:
        raise FileFormatError(f"<{where}> appears {len(found)} times", path)
    return None if not found else (found[0].text or "")


def _read_text(path: Path, text: str) -> RPCFile:
    values: dict[str, object] = {}
    numbered: dict[str, dict[int, float]] = {k: {} for k in _POLYNOMIALS}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise FileFormatError(f"expected 'KEY: value', found {line!r}", path, number)
        key, _, rest = line.partition(":")
        key = key.strip().upper()
        token = rest.split()[0] if rest.split() else ""
        try:
            value = float(token)
        except ValueError:
            raise FileFormatError(f"{key}: not a number {token!r}", path, number) from None
        match = re.fullmatch(r"(LINE|SAMP)_(NUM|DEN)_COEFF_(\d+)", key)
        target, name = (numbered[f"{match[1]}_{match[2]}_COEFF"], int(match[3])) if match else (values, key)
        if name in target:
            raise FileFormatError(f"{key} is given twice", path, number)
        target[name] = value
    for name, terms in numbered.items():
        if sorted(terms) != list(range(1, 21)):
            raise FileFormatError(f"{name}_1..20 incomplete (found {len(terms)})", path)
        values[name] = [terms[k] for k in range(1, 21)]
    errors = (accuracy_field(values.get(k), k, path) for k in ("ERR_BIAS", "ERR_RAND"))
    coefficients = _coefficients(values, path, *errors)
    return RPCFile(RPCModel(coefficients, name=path.name), "rpc_text", None, None, str(path))


def _read_dimap(path: Path, root: ET.Element) -> RPCFile:
    inverse = root.find(".//Rational_Function_Model/Global_RFM/Inverse_Model")
    validity = root.find(".//Rational_Function_Model/Global_RFM/RFM_Validity")
    if inverse is None or validity is None:
        raise FileFormatError("DIMAP file without Global_RFM/Inverse_Model and RFM_Validity", path)
    values: dict[str, object] = {}
    for name in _POLYNOMIALS:
        try:
            values[name] = [float(_unique_text(inverse, f"{name}_{k}", path)) for k in range(1, 21)]  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise FileFormatError(f"Inverse_Model {name}_1..20 missing or not numeric", path) from None
    for key in _KEYS:
        values[key] = _unique_text(validity, key, path)
    domain = validity.find("Direct_Model_Validity_Domain")
    size = None
    if domain is not None:
        bounds = {k: _unique_text(domain, k, path) for k in ("FIRST_COL", "FIRST_ROW", "LAST_COL", "LAST_ROW")}
        if all(v is not None for v in bounds.values()):
            first = [_integer_field(bounds[k], k, path, positive=False) for k in ("FIRST_COL", "FIRST_ROW")]
            last = [_integer_field(bounds[k], k, path, positive=False) for k in ("LAST_COL", "LAST_ROW")]
            size = (last[0] - first[0] + 1, last[1] - first[1] + 1)
            if min(size) <= 0:
                raise FileFormatError(f"the validity domain is empty: FIRST/LAST_COL/ROW {bounds}", path)
    # ERR_BIAS_* of DIMAP are fit residuals, not accuracies: the error is unknown
    coefficients = _coefficients(values, path, None, None, pixel_origin=1.0)
    return RPCFile(RPCModel(coefficients, name=path.name), "dimap", size, None, str(path))


def _read_isd(path: Path, root: ET.Element) -> RPCFile:
    image = root.find("RPB/IMAGE")
    if image is None:
        raise FileFormatError("ISD file without an RPB/IMAGE section", path)
    values: dict[str, object] = {}
    for key in _KEYS:  # LINE_OFF -> LINEOFFSET, LONG_SCALE -> LONGSCALE
        values[key] = _unique_text(image, key.replace("_OFF", "OFFSET").replace("_SCALE", "SCALE"), path)
    for name in _POLYNOMIALS:
        tag = name.replace("_", "")[:-1]  # LINE_NUM_COEFF -> LINENUMCOEF
        text = _unique_text(image, f"{tag}List/{tag}", path)
        if text is None:
            raise FileFormatError(f"missing <{tag}List>", path)
        values[name] = text.split()
    errors = (accuracy_field(_unique_text(image, k, path), k, path) for k in ("ERRBIAS", "ERRRAND"))
    coefficients = _coefficients(values, path, *errors)
    rows, cols = _unique_text(root, "IMD/NUMROWS", path), _unique_text(root, "IMD/NUMCOLUMNS", path)
    size = None
    if rows is not None and cols is not None:
        size = (_integer_field(cols, "IMD/NUMCOLUMNS", path), _integer_field(rows, "IMD/NUMROWS", path))
    corners = None
    imd = root.find("IMD")
    bands = [] if imd is None else [b for b in imd if b.tag.startswith("BAND_") and b.find("ULLON") is not None]
    band = bands[0] if bands else None
    if band is not None and size is not None:
        try:
            ground = np.array([[float(band.findtext(f"{c}{k}")) for k in ("LON", "LAT", "HAE")] for c in ("UL", "UR", "LR", "LL")])  # type: ignore[arg-type]
        except (TypeError, ValueError):
            ground = None
        if ground is not None:
            w, h = size[0] - 1, size[1] - 1
            corners = (np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]), ground)
    return RPCFile(RPCModel(coefficients, name=path.name), "digitalglobe_isd", size, corners, str(path))


def _read_vrt(path: Path, root: ET.Element) -> RPCFile:
    domain = next((m for m in root.iter("Metadata") if m.get("domain") == "RPC"), None)
    if domain is None:
        raise FileFormatError("GDAL VRT without a Metadata domain=\"RPC\"", path)
    values: dict[str, object] = {}
    for mdi in domain.iter("MDI"):
        key = mdi.get("key", "")
        if key in values:
            raise FileFormatError(f'<MDI key="{key}"> is given twice', path)
        values[key] = (mdi.text or "").strip()
    for name in _POLYNOMIALS:
        if name in values:
            values[name] = str(values[name]).split()
    size = None
    if root.get("rasterXSize") is not None and root.get("rasterYSize") is not None:
        size = (_integer_field(root.get("rasterXSize"), "rasterXSize", path), _integer_field(root.get("rasterYSize"), "rasterYSize", path))
    errors = (accuracy_field(values.get(k), k, path) for k in ("ERR_BIAS", "ERR_RAND"))
    coefficients = _coefficients(values, path, *errors)
    return RPCFile(RPCModel(coefficients, name=path.name), "gdal_vrt", size, None, str(path))


def _read_json(path: Path, text: str) -> RPCFile:
    document = strict_json.loads(text, path)
    try:
        rpc = document["rpc"]  # type: ignore[index]
        values: dict[str, object] = {
            "LINE_OFF": rpc["row_offset"], "SAMP_OFF": rpc["col_offset"], "LAT_OFF": rpc["lat_offset"],
            "LONG_OFF": rpc["lon_offset"], "HEIGHT_OFF": rpc["alt_offset"], "LINE_SCALE": rpc["row_scale"],
            "SAMP_SCALE": rpc["col_scale"], "LAT_SCALE": rpc["lat_scale"], "LONG_SCALE": rpc["lon_scale"],
            "HEIGHT_SCALE": rpc["alt_scale"], "LINE_NUM_COEFF": rpc["row_num"], "LINE_DEN_COEFF": rpc["row_den"],
            "SAMP_NUM_COEFF": rpc["col_num"], "SAMP_DEN_COEFF": rpc["col_den"],
        }
    except (KeyError, TypeError) as exc:
        raise FileFormatError(f"JSON RPC without the field {exc}", path) from exc
    size = None
    if "width" in document and "height" in document:  # type: ignore[operator]
        size = (_integer_field(document["width"], "width", path), _integer_field(document["height"], "height", path))  # type: ignore[index]
    # the crops' "geojson" footprints are not the exact image corners (they miss them by ~20 px)
    return RPCFile(RPCModel(_coefficients(values, path, None, None), name=path.name), "json", size, None, str(path))


def _read_enmap(path: Path, root: ET.Element, band: int) -> RPCFile:
    entry = next((b for b in root.iter("bandID") if b.get("number") == str(band) and b.find("ROW_NUM_01") is not None), None)
    if entry is None:
        raise FileFormatError(f"EnMAP metadata without an RPC for band {band}", path)
    names = {"LINE_OFF": "ROW_OFF", "SAMP_OFF": "COL_OFF", "LINE_SCALE": "ROW_SCALE", "SAMP_SCALE": "COL_SCALE"}
    values: dict[str, object] = {key: _unique_text(entry, names.get(key, key), path) for key in _KEYS}
    for name, tag in zip(_POLYNOMIALS, ("ROW_NUM", "ROW_DEN", "COL_NUM", "COL_DEN")):
        values[name] = [_unique_text(entry, f"{tag}_{k:02d}", path) for k in range(1, 21)]
    coefficients = _coefficients(values, path, None, None)
    corners = None
    polygon = root.find("base/spatialCoverage/boundingPolygon")
    if polygon is not None:
        try:
            where = {p.findtext("frame"): (float(p.findtext("longitude")), float(p.findtext("latitude"))) for p in polygon.iter("point")}  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise FileFormatError("spatialCoverage/boundingPolygon: a point without numeric longitude and latitude", path) from None
        if {"upper_left", "upper_right", "lower_right", "lower_left"} <= set(where):
            # the scene is 2 COL_OFF x 2 ROW_OFF pixels; its corners are the corner pixels' centres
            w, h = 2 * coefficients.samp_offset - 1, 2 * coefficients.line_offset - 1
            image = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
            ground = np.array([[*where[c], coefficients.height_offset] for c in ("upper_left", "upper_right", "lower_right", "lower_left")])
            corners = (image, ground)
    return RPCFile(RPCModel(coefficients, name=f"{path.name} band {band}"), "enmap", None, corners, str(path))


def read_rpc(path: str | Path, band: int = 1) -> RPCFile:
    """Read an RPC00B model from any of the supported formats (module docstring).

    Parameters
    ----------
    band : int
        The spectral band, for formats with one RPC per band (EnMAP).

    Raises
    ------
    FileFormatError
        Unreadable, unknown format, missing or malformed fields.
    """
    path = Path(path)
    try:
        if path.suffix == ".xz":
            with lzma.open(path, "rt", encoding="utf-8-sig", errors="replace") as handle:
                text = handle.read()
        else:
            text = path.read_text(encoding="utf-8-sig", errors="replace")
    except (OSError, EOFError, lzma.LZMAError) as exc:
        raise FileFormatError(f"cannot read the file: {exc}", path) from exc
    stripped = text.lstrip()
    if stripped.startswith("{"):
        return _read_json(path, text)
    if stripped.startswith("<"):
        try:
            root = ET.fromstring(text)
        except ET.ParseError as exc:
            raise FileFormatError(f"malformed or truncated XML: {exc}", path, exc.position[0]) from exc
        tag = root.tag.split("}")[-1]
        if tag == "level_X":
            return _read_enmap(path, root, band)
        readers = {"isd": _read_isd, "Dimap_Document": _read_dimap, "VRTDataset": _read_vrt}
        if tag not in readers:
            raise FileFormatError(f"unknown RPC XML format <{tag}>", path)
        return readers[tag](path, root)
    if re.search(r"^\s*LINE_NUM_COEFF_1\s*:", text, re.MULTILINE):
        return _read_text(path, text)
    raise FileFormatError("unknown RPC format (not ISD, DIMAP, GDAL VRT, JSON or KEY: value text)", path)
