"""The gtsam-mig JSON correlation document (``gtsam-mig locate FILE --correlation SPEC.json``).

It says how the images of an observation set correlate; their own C_p stay the sensors'. One of
three models (:mod:`gtsam_mig.geometry.correlation`)::

    {
      "format": "gtsam-mig-correlation",
      "version": 1,
      "model": "same_pass",                 # or "temporal" or "blocks"
      "images": {                           # optional: what the image files do not carry
        "07DEC19182720_ERROR00": {"sensor": "WV01", "time": "2007-12-19T18:27:20Z", "pass": "p1"}
      },

      # "same_pass": images of one pass share a fraction rho of each parameter's error
      "rho": 0.5,
      "max_gap_seconds": 600,               # optional: a sensor's images closer in time are one pass

      # "temporal": CSM 3.0.3 four-parameter model per correlation group of parameter indices
      "parameter_groups": [{"parameters": [0, 1, 2], "a": 1.0, "alpha": 0.3, "beta": 0.5, "tau": 60.0}],

      # "blocks": explicit C_p,ij (k_i x k_j) by image id or index
      "cross_covariances": [{"images": ["id_i", "id_j"], "matrix": [[...]]}],
      "shared_fraction": 0.3                # optional: for the covariance floor
    }

Image keys are the observations' image ids. An image's sensor, time and pass come from
``"images"`` where given, else from what the caller read from the image files
(:class:`~gtsam_mig.geometry.correlation.ImageAcquisition`, e.g. an ISD's SATID and line times).
Times are ISO 8601 UTC strings or seconds (all of one kind).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.geometry.correlation import (
    PASS_GAP,
    FourParameterCorrelation,
    ImageAcquisition,
    JointParameterCovariance,
    ParameterGroup,
    pass_labels,
)
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.plumbing.strict_json import check_keys
from gtsam_mig.plumbing.strict_json import load as load_json

if TYPE_CHECKING:
    from gtsam_mig.imagery.stack import StackImage
    from gtsam_mig.sensors.base import SensorModel

FORMAT_NAME = "gtsam-mig-correlation"
FORMAT_VERSION = 1
MODELS = ("same_pass", "temporal", "blocks")
_COMMON = ("format", "version", "model", "images")
_KEYS = {
    "same_pass": _COMMON + ("rho", "max_gap_seconds"),
    "temporal": _COMMON + ("parameter_groups",),
    "blocks": _COMMON + ("cross_covariances", "shared_fraction", "covariances"),
}


def read_correlation_spec(
    path: str | Path,
    observations: Sequence[ImageObservation],
    acquisitions: Sequence[ImageAcquisition] | None = None,
) -> JointParameterCovariance:
    """The joint C_p of `observations` that the document at `path` describes.

    Raises
    ------
    FileFormatError
        Not such a document, unknown keys, a model's field missing or of the wrong type, an
        image id the observations do not have.
    InputError, CovarianceError
        What :class:`~gtsam_mig.geometry.correlation.JointParameterCovariance` refuses (a missing
        time, parameters outside their domain, a joint that is not PSD), with the file named.
    """
    return read_image_correlation_spec(path, [o.image_id for o in observations],
                                       [o.sensor.parameter_covariance for o in observations], acquisitions)


def read_image_correlation_spec(
    path: str | Path,
    image_ids: Sequence[str],
    covariances: Sequence[NDArray[np.float64]],
    acquisitions: Sequence[ImageAcquisition] | None = None,
) -> JointParameterCovariance:
    """:func:`read_correlation_spec` over images given by their ids and own C_p,i (a bundle's
    images, ``gtsam-mig bundle --correlation``); raises as it does."""
    document = load_json(path)
    try:
        return _correlation(document, list(image_ids), list(covariances), acquisitions)
    except FileFormatError as exc:
        if exc.path is not None:
            raise
        raise FileFormatError(str(exc), path) from exc
    except InputError as exc:
        raise type(exc)(f"{path}: {exc}") from exc


def declared_correlation(
    ids: Sequence[str],
    covariances: Sequence[NDArray[np.float64]],
    acquisitions: Sequence[ImageAcquisition],
    spec: str | Path | None,
    same_pass_rho: float | None,
    where: str,
) -> JointParameterCovariance:
    """The joint C_p of images `ids` (own C_p,i `covariances`, `acquisitions` as their files state
    them) from the document at `spec` (:func:`read_image_correlation_spec`) or, without one, images
    of one pass sharing the fraction `same_pass_rho` of their error (the passes from the
    acquisitions; `where` names their source in the error when they cannot be told)."""
    if spec is not None:
        return read_image_correlation_spec(spec, ids, covariances, acquisitions)
    try:
        passes = pass_labels(acquisitions)
    except InputError as exc:
        raise InputError(f"{where}: {exc} (or declare the passes in a --correlation document)") from exc
    return JointParameterCovariance.same_pass(covariances, passes, same_pass_rho, list(ids))


def correlation_from_document(
    document: Any, observations: Sequence[ImageObservation], acquisitions: Sequence[ImageAcquisition] | None = None
) -> JointParameterCovariance:
    """:func:`read_correlation_spec` of a parsed document."""
    return _correlation(document, [o.image_id for o in observations], [o.sensor.parameter_covariance for o in observations],
                        acquisitions)


def _correlation(
    document: Any, ids: list[str], covariances: list[NDArray[np.float64]], acquisitions: Sequence[ImageAcquisition] | None
) -> JointParameterCovariance:
    if not isinstance(document, dict) or document.get("format") != FORMAT_NAME:
        raise FileFormatError(f'not a gtsam-mig correlation document (need "format": "{FORMAT_NAME}")')
    if document.get("version") != FORMAT_VERSION:
        raise FileFormatError(f"unsupported version {document.get('version')!r} (this reader: {FORMAT_VERSION})")
    model = document.get("model")
    if model not in MODELS:
        raise FileFormatError(f'"model" must be one of {", ".join(MODELS)}, got {model!r}')
    check_keys(document, _KEYS[model], f"{model} correlation document")
    acquired = _acquisitions(document.get("images", {}), ids, acquisitions)
    try:
        if model == "same_pass":
            rho = _number(document, "rho")
            gap = _number(document, "max_gap_seconds") if "max_gap_seconds" in document else PASS_GAP
            return JointParameterCovariance.same_pass(covariances, pass_labels(acquired, gap), rho, ids)
        if model == "temporal":
            groups = document.get("parameter_groups")
            if not isinstance(groups, list) or not groups:
                raise FileFormatError('"parameter_groups" must be a non-empty list')
            return JointParameterCovariance.temporal(
                covariances, [a.sensor_id for a in acquired], [a.time for a in acquired],
                [_parameter_group(g, k) for k, g in enumerate(groups)], ids,
            )
        cross = {}
        for where, entry in _entries(document, "cross_covariances", ("images", "matrix"), required=True):
            pair = entry.get("images")
            if not isinstance(pair, list) or len(pair) != 2 or not all(isinstance(p, (str, int)) for p in pair):
                raise FileFormatError(f'{where}: "images" must be two image ids or indices')
            if not isinstance(entry.get("matrix"), list):
                raise FileFormatError(f'{where}: "matrix" must be a list of rows')
            cross[(pair[0], pair[1])] = entry["matrix"]
        shared = _number(document, "shared_fraction") if "shared_fraction" in document else None
        for name, own in _replaced(document).items():  # they must be in the sensors already
            given = covariances[ids.index(name)] if name in ids else None
            if given is None or np.shape(given) != own.shape or not np.allclose(given, own, rtol=1e-9, atol=0.0):
                raise InputError(f"the document replaces the own C_p of image {name!r} (an adjustment's posterior, which "
                                 "the image's file cannot carry), and the sensor here does not have it: give the "
                                 "images to a reader that applies them first (gtsam-mig locate-many --correlation, or "
                                 "gtsam_mig.io.correlation_spec.replaced_covariances)")
        return JointParameterCovariance.from_blocks(covariances, cross, ids, shared_fraction=shared)
    except (ValueError, TypeError) as exc:
        if isinstance(exc, (InputError, FileFormatError)):
            raise
        raise FileFormatError(f"{model} correlation document: {exc}") from exc


def replaced_covariances(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """The images' own C_p,i that a ``blocks`` document replaces (its ``"covariances"``: a bundle
    adjustment's posterior, :mod:`gtsam_mig.io.posterior_correlation`), by image id; empty when it
    replaces none. A reader applies them to its sensors before building the joint
    (:meth:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel.with_parameter_covariance`)."""
    document = load_json(path)
    try:
        return _replaced(document) if isinstance(document, dict) else {}
    except FileFormatError as exc:
        raise FileFormatError(str(exc), path) from exc


def with_replaced_covariances(sensors: Mapping[str, SensorModel], path: str | Path) -> dict[str, SensorModel]:
    """`sensors` (by image id) with the C_p,i that the document at `path` replaces
    (:func:`replaced_covariances`) put in, through each sensor's ``with_parameter_covariance``.

    Raises
    ------
    InputError
        The document replaces the C_p of an image not in `sensors`, or of one whose sensor model
        cannot take another (only an RPC's bias model can: what a bundle's posterior is in).
    """
    out = dict(sensors)
    for image_id, covariance in replaced_covariances(path).items():
        if image_id not in out:
            raise InputError(f"{path}: it replaces the C_p of image {image_id!r}, which is not among the images "
                             f"(have {sorted(out)})")
        replace = getattr(out[image_id], "with_parameter_covariance", None)
        if replace is None:
            raise InputError(f"{path}: it replaces the C_p of image {image_id!r}, whose sensor model "
                             f"({type(out[image_id]).__name__}) cannot take another")
        out[image_id] = replace(covariance, str(path))
    return out


def _entries(document: dict[str, Any], key: str, keys: tuple[str, ...], required: bool = False
             ) -> Iterator[tuple[str, dict[str, Any]]]:
    """The objects of the document's list `key` (each with only `keys`), with where each stands
    for messages; an absent list is an error when `required`, else empty."""
    entries = document.get(key) if required else document.get(key, [])
    if not isinstance(entries, list):
        raise FileFormatError(f'"{key}" must be a list')
    for k, entry in enumerate(entries):
        where = f"{key}[{k}]"
        if not isinstance(entry, dict):
            raise FileFormatError(f"{where} must be an object")
        check_keys(entry, keys, where)
        yield where, entry


def _replaced(document: dict[str, Any]) -> dict[str, NDArray[np.float64]]:
    out = {}
    for where, entry in _entries(document, "covariances", ("image", "matrix")):
        if not isinstance(entry.get("image"), str) or not isinstance(entry.get("matrix"), list):
            raise FileFormatError(f'{where}: "image" must be an image id and "matrix" a list of rows')
        if entry["image"] in out:
            raise FileFormatError(f"{where}: image {entry['image']!r} is given twice")
        try:
            out[entry["image"]] = np.asarray(entry["matrix"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise FileFormatError(f"{where}: the matrix is not numbers: {exc}") from exc
    return out


def _number(document: dict[str, Any], key: str) -> float:
    value = document.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FileFormatError(f'"{key}" must be a number, got {value!r}')
    return float(value)


def _parameter_group(entry: Any, k: int) -> ParameterGroup:
    where = f"parameter_groups[{k}]"
    if not isinstance(entry, dict):
        raise FileFormatError(f"{where} must be an object")
    check_keys(entry, ("parameters", "a", "alpha", "beta", "tau"), where)
    parameters = entry.get("parameters")
    if not isinstance(parameters, list) or not all(isinstance(p, int) and not isinstance(p, bool) and p >= 0 for p in parameters):
        raise FileFormatError(f'{where}: "parameters" must be a list of parameter indices')
    values = {name: _number(entry, name) for name in ("a", "alpha", "beta", "tau")}
    return ParameterGroup(tuple(parameters), FourParameterCorrelation(**values))


def _acquisitions(
    images: Any, ids: Sequence[str], known: Sequence[ImageAcquisition] | None
) -> list[ImageAcquisition]:
    """Per observation: the document's "images" entry over what the files said."""
    if not isinstance(images, dict):
        raise FileFormatError('"images" must be an object keyed by image id')
    unknown = sorted(set(images) - set(ids))
    if unknown:
        raise FileFormatError(f'"images" names {unknown[0]!r}, which is not an image of the observations')
    if known is not None and len(known) != len(ids):
        raise InputError(f"{len(known)} acquisitions for {len(ids)} observations")
    out = []
    for i, name in enumerate(ids):
        base = known[i] if known is not None else ImageAcquisition(name)
        entry = images.get(name, {})
        if not isinstance(entry, dict):
            raise FileFormatError(f'images[{name!r}] must be an object')
        check_keys(entry, ("sensor", "time", "pass"), f"images[{name!r}]")
        time = entry.get("time", base.time)
        if isinstance(time, bool) or not (time is None or isinstance(time, (str, int, float)) or hasattr(time, "dtype")):
            raise FileFormatError(f'images[{name!r}]: "time" must be an ISO 8601 string or seconds, got {time!r}')
        for key in ("sensor", "pass"):
            if key in entry and not isinstance(entry[key], str):
                raise FileFormatError(f'images[{name!r}]: "{key}" must be a string')
        out.append(ImageAcquisition(name, entry.get("sensor", base.sensor_id), time, entry.get("pass", base.pass_id)))
    return out


def observation_file_acquisitions(path: str | Path) -> list[ImageAcquisition]:
    """Sensor id and acquisition time of each image of a JSON observation document, where its
    sensor file carries them (``digitalglobe_isd``: SATID and the middle line's time; an RPC file:
    :func:`file_acquisition`); other images get their id only. The document must be valid (:func:`~gtsam_mig.io.observation_file.read_observation_file`)."""
    from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd

    path = Path(path)
    document = load_json(path)
    out = []
    for index, entry in enumerate(document["images"]):
        name = str(entry.get("id", index))
        sensor = entry["sensor"]
        file = Path(sensor["path"]) if isinstance(sensor.get("path"), str) else None
        file = None if file is None else (file if file.is_absolute() else path.parent / file)
        if sensor.get("type") == "digitalglobe_isd" and file is not None:
            out.append(ImageAcquisition.from_digitalglobe(read_digitalglobe_isd(file), name))
        elif file is not None and file.exists():
            out.append(file_acquisition(file, name))
        else:
            out.append(ImageAcquisition(name))
    return out


#: Where RPC and image metadata files state the sensor and the acquisition time (first match wins):
#: DigitalGlobe RPC/IMD XML (SATID; FIRSTLINETIME, EARLIESTACQTIME), Airbus DIMAP (MISSION and
#: MISSION_INDEX; IMAGING_DATE + IMAGING_TIME), JSON RPC documents (``sensor``/``acquisition_date``),
#: GDAL metadata of NITF and GeoTIFF files (NITF_ISORCE / NITF_IDATIM).
_XML_TIMES = ("FIRSTLINETIME", "EARLIESTACQTIME", "IMAGING_TIME")
_XML_SENSORS = ("SATID", "MISSION")


def image_acquisition(image: StackImage) -> ImageAcquisition:
    """The sensor id and acquisition time of a loaded image: from its DigitalGlobe ISD where one
    was read (physical models), else what its file states (:func:`file_acquisition`)."""
    if image.isd is not None:
        return ImageAcquisition.from_digitalglobe(image.isd, image.image_id)
    return file_acquisition(image.path, image.image_id)


def file_acquisition(path: str | Path, image_id: str) -> ImageAcquisition:
    """The sensor id and acquisition time an image's RPC or metadata file states (see
    :data:`_XML_TIMES`), else the id alone: a time the file does not carry is never invented, and a
    temporal model then refuses the image (:meth:`JointParameterCovariance.temporal`)."""
    path = Path(path)
    suffix = path.suffix.lower()
    sensor: str | None = None
    time: str | None = None
    if suffix in (".xml", ".dim"):
        text = path.read_text(encoding="utf-8-sig", errors="replace")
        for tag in _XML_SENSORS:
            found = re.search(rf"<{tag}>\s*([^<\s]+)\s*</{tag}>", text)
            if found:
                index = re.search(r"<MISSION_INDEX>\s*([^<\s]+)\s*</MISSION_INDEX>", text) if tag == "MISSION" else None
                sensor = found.group(1) + (index.group(1) if index else "")
                break
        for tag in _XML_TIMES:
            found = re.search(rf"<{tag}>\s*([^<\s]+)\s*</{tag}>", text)
            if found:
                time = found.group(1)
                if tag == "IMAGING_TIME":
                    date = re.search(r"<IMAGING_DATE>\s*([^<\s]+)\s*</IMAGING_DATE>", text)
                    time = f"{date.group(1)}T{time}" if date else None
                break
    elif suffix == ".json":
        document = load_json(path)
        if isinstance(document, dict):
            time = _compact_time(str(document.get("acquisition_date", "") or ""))  # as JAX/IARPA RPC documents give it
            sensor = document.get("sensor") if isinstance(document.get("sensor"), str) else None
    elif suffix in (".ntf", ".nitf", ".tif", ".tiff"):
        from gtsam_mig.plumbing.extras import require_rasterio

        with require_rasterio().open(path) as dataset:
            tags = dataset.tags()
        time = _compact_time(tags.get("NITF_IDATIM", ""))
        sensor = tags.get("NITF_ISORCE") or None
    return ImageAcquisition(image_id, sensor, np.datetime64(time.rstrip("Z")) if time else None)


def _compact_time(stamp: str) -> str | None:
    """yyyymmddhhmmss as ISO 8601, or None for anything else."""
    if not re.fullmatch(r"\d{14}", stamp):
        return None
    return f"{stamp[:4]}-{stamp[4:6]}-{stamp[6:8]}T{stamp[8:10]}:{stamp[10:12]}:{stamp[12:14]}"
