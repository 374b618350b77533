"""The gtsam-mig JSON observation format (``gtsam-mig locate FILE.json``).

One document lists the images of one ground point::

    {
      "format": "gtsam-mig-observations",
      "version": 1,
      "crs": "EPSG:32611",                  # ground frame (pyproj user input; 3rd axis: ellipsoidal height)
      "initial_point": [455000, 3984000, 1700],            # optional, in "crs"
      "images": [
        {
          "id": "07DEC19182720_ERROR00",                   # optional
          "measurement": [30511.245, 7271.582],            # image coordinates
          "measurement_covariance": [[0, 0], [0, 0]],      # optional, default zero (image units^2)
          "sensor": {
            "type": "linearized",                          # g = x0 + B (X - X0) + A p
            "image_point": [30511.245, 7271.582],          # x0
            "ground_point": [455002.59, 3984002.32, 1699.998],  # X0, in "crs" unless "crs" is given here
            "ground_partials": [[...3...], [...3...]],     # B (2 x 3)
            "sensor_partials": [[...k...], [...k...]],     # A (2 x k)
            "parameter_sigmas": [...k...]                  # or "parameter_covariance": k x k
          }
        }
      ]
    }

Other sensor types:

* ``{"type": "digitalglobe_isd", "path": "image.xml"}``: the physical pushbroom model of a
  DigitalGlobe ISD file (measurement = (sample, line) in that image); optional
  ``"parameters"`` (18 values, the model's nominal corrections), ``"parameter_sigmas"`` or
  ``"parameter_covariance"`` (default: the file's own EPH/ATT covariance), ``"corrections"``
  (``{"aberration": true, "light_time": true, "refraction": true}``).

* ``{"type": "rpc", "path": "image_rpc.xml"}``: an RPC00B in any format
  :func:`~gtsam_mig.sensors.rpc_readers.read_rpc` reads, with image-space bias parameters whose
  prior is the file's ERR_BIAS (:class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel`); optional
  ``"affine"``, ``"assumed_bias_m"`` and ``"assumed_rand_m"`` (used only where the file's values
  are unknown), ``"parameters"``. Without a ``"measurement_covariance"`` the measurement gets the
  file's ERR_RAND in pixels.

Sensor types are registered in :data:`SENSOR_READERS`; relative paths inside a sensor entry are
resolved against the document's folder.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS

from gtsam_mig.geodesy.frames import as_3d_crs, crs_label
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.plumbing.errors import FileFormatError, MigError
from gtsam_mig.plumbing.strict_json import boolean, check_keys
from gtsam_mig.plumbing.strict_json import load as load_json
from gtsam_mig.plumbing.validation import finite_array, positive_sigmas
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.linearized import LinearizedSensorModel

FORMAT_NAME = "gtsam-mig-observations"
FORMAT_VERSION = 1

SensorReader = Callable[[dict[str, Any], Path, CRS], SensorModel]


#: The keys of each part of a document; anything else (a misspelling) is an error.
DOCUMENT_KEYS = ("format", "version", "crs", "initial_point", "images")
IMAGE_KEYS = ("id", "measurement", "measurement_covariance", "sensor")
_PRIOR_KEYS = ("parameter_sigmas", "parameter_covariance")


def _linearized(spec: dict[str, Any], base: Path, crs: CRS) -> SensorModel:
    check_keys(spec, ("type", "image_point", "ground_point", "ground_partials", "sensor_partials", "crs") + _PRIOR_KEYS, "linearized sensor")
    partials = finite_array(spec["sensor_partials"], (2, None), "sensor_partials")
    k = partials.shape[1]
    if "parameter_covariance" not in spec and "parameter_sigmas" not in spec:
        raise KeyError("parameter_sigmas")
    covariance = _parameter_covariance(spec, k, np.zeros((k, k)))
    return LinearizedSensorModel(
        image_point=spec["image_point"],
        ground_point=spec["ground_point"],
        ground_partials=spec["ground_partials"],
        sensor_partials=partials,
        parameter_covariance=covariance,
        crs=spec.get("crs", crs),
    )


def _parameter_covariance(spec: dict[str, Any], k: int, default: NDArray[np.float64]) -> NDArray[np.float64]:
    if "parameter_covariance" in spec and "parameter_sigmas" in spec:
        raise FileFormatError("give parameter_sigmas or parameter_covariance, not both")
    if "parameter_covariance" in spec:
        return np.asarray(spec["parameter_covariance"], dtype=float)
    if "parameter_sigmas" in spec:
        return np.diag(positive_sigmas(spec["parameter_sigmas"], k, "parameter_sigmas") ** 2)
    return default


def _digitalglobe_isd(spec: dict[str, Any], base: Path, crs: CRS) -> SensorModel:
    from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
    from gtsam_mig.sensors.pushbroom import N_PARAMETERS, Corrections, PushbroomModel

    check_keys(spec, ("type", "path", "parameters", "corrections") + _PRIOR_KEYS, "digitalglobe_isd sensor")
    corrections = spec.get("corrections", {})
    if not isinstance(corrections, dict):
        raise FileFormatError(f'"corrections" must be an object, got {corrections!r}')
    check_keys(corrections, ("aberration", "light_time", "refraction"), "corrections")
    path = _path(spec)
    image = read_digitalglobe_isd(
        path if path.is_absolute() else base / path,
        Corrections(**{k: boolean(v, f"corrections.{k}") for k, v in corrections.items()}),
    )
    model = image.model()
    return PushbroomModel(
        model.geometry, spec.get("parameters"),
        _parameter_covariance(spec, N_PARAMETERS, image.parameter_covariance), model.reference_height,
    )


def _rpc(spec: dict[str, Any], base: Path, crs: CRS) -> SensorModel:
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel
    from gtsam_mig.sensors.rpc_readers import read_rpc

    check_keys(spec, ("type", "path", "affine", "assumed_bias_m", "assumed_rand_m", "parameters"), "rpc sensor")
    path = _path(spec)
    rpc = read_rpc(path if path.is_absolute() else base / path).model
    return BiasedRPCModel(
        rpc, affine=boolean(spec.get("affine", False), "affine"), assumed_bias_m=spec.get("assumed_bias_m"),
        assumed_rand_m=spec.get("assumed_rand_m"), parameters=spec.get("parameters"),
    )


def _path(spec: dict[str, Any]) -> Path:
    if not isinstance(spec["path"], str) or not spec["path"]:
        raise FileFormatError(f'"path" must be a file name, got {spec["path"]!r}')
    return Path(spec["path"])


#: Builders of sensor models from their JSON entry, by ``"type"``. Each refuses keys it does not
#: know (:func:`~gtsam_mig.plumbing.strict_json.check_keys`).
SENSOR_READERS: dict[str, SensorReader] = {"linearized": _linearized, "digitalglobe_isd": _digitalglobe_isd, "rpc": _rpc}


@dataclass(frozen=True)
class ObservationFile:
    """A parsed observation document."""

    observations: list[ImageObservation]
    crs: CRS
    initial_point: NDArray[np.float64] | None
    path: str


def read_observation_file(path: str | Path) -> ObservationFile:
    """Read a gtsam-mig JSON observation document.

    Raises
    ------
    FileFormatError
        Not JSON, wrong format name or version, a missing or malformed entry (the message names
        the image and the key), an unknown sensor type, an image id listed twice.
    """
    path = Path(path)
    document = load_json(path)
    if not isinstance(document, dict) or document.get("format") != FORMAT_NAME:
        raise FileFormatError(f'not a gtsam-mig observation document (need "format": "{FORMAT_NAME}")', path)
    if type(document.get("version")) is not int or document.get("version") != FORMAT_VERSION:  # true == 1
        raise FileFormatError(f"unsupported version {document.get('version')!r} (this reader: {FORMAT_VERSION})", path)
    try:
        check_keys(document, DOCUMENT_KEYS, "document")
        crs = as_3d_crs(document["crs"])
        images = document["images"]
        if not isinstance(images, list) or not images:
            raise FileFormatError('"images" must be a non-empty list', path)
        observations = [_observation(entry, i, path.parent, crs) for i, entry in enumerate(images)]
        _refuse_repeated_ids([o.image_id for o in observations])
        initial = document.get("initial_point")
        initial = None if initial is None else finite_array(initial, (3,), "initial_point")
    except FileFormatError as exc:
        if exc.path is not None:
            raise
        raise FileFormatError(str(exc), path) from exc
    except KeyError as exc:
        raise FileFormatError(f"missing key {exc.args[0]!r}", path) from exc
    except (MigError, TypeError, ValueError) as exc:
        raise FileFormatError(str(exc), path) from exc
    return ObservationFile(observations, crs, initial, str(path))


def _refuse_repeated_ids(ids: list[str]) -> None:
    """One image measured twice would count its measurement twice (``bundle`` refuses it alike)."""
    seen: dict[str, int] = {}
    for k, image_id in enumerate(ids):
        if image_id in seen:
            raise FileFormatError(f"image id {image_id!r} appears twice (images {seen[image_id]} and {k}): "
                                  "each image may be listed once")
        seen[image_id] = k


def _observation(entry: Any, index: int, base: Path, crs: CRS) -> ImageObservation:
    if not isinstance(entry, dict):
        raise FileFormatError(f"image {index}: an entry must be an object")
    name = str(entry.get("id", index))
    try:
        check_keys(entry, IMAGE_KEYS, f"image {name}")
        spec = entry["sensor"]
        if not isinstance(spec, dict):
            raise FileFormatError(f"image {name}: \"sensor\" must be an object")
        reader = SENSOR_READERS.get(spec.get("type"))
        if reader is None:
            raise FileFormatError(
                f"image {name}: unknown sensor type {spec.get('type')!r} (known: {sorted(SENSOR_READERS)})"
            )
        sensor = reader(spec, base, crs)
        default = getattr(sensor, "random_covariance", np.zeros((2, 2)))  # RPC: ERR_RAND in pixels
        return ImageObservation(
            sensor=sensor,
            measurement=entry["measurement"],
            measurement_covariance=entry.get("measurement_covariance", default),
            image_id=name,
        )
    except FileFormatError as exc:
        if exc.path is not None or str(exc).startswith(f"image {name}"):
            raise
        raise FileFormatError(f"image {name}: {exc}") from exc
    except KeyError as exc:
        raise FileFormatError(f"image {name}: missing key {exc.args[0]!r}") from exc
    except (MigError, TypeError, ValueError, AttributeError) as exc:
        raise FileFormatError(f"image {name}: {exc}") from exc


def observation_document(
    observations: Sequence[ImageObservation], crs: CRS, initial_point: Sequence[float] | None = None
) -> dict[str, Any]:
    """The JSON document of observations with :class:`LinearizedSensorModel` sensors."""
    images = []
    for obs in observations:
        sensor = obs.sensor
        if not isinstance(sensor, LinearizedSensorModel):
            raise FileFormatError(f"image {obs.image_id}: only linearized sensors can be written")
        images.append(
            {
                "id": obs.image_id,
                "measurement": obs.measurement.tolist(),
                "measurement_covariance": obs.measurement_covariance.tolist(),
                "sensor": {
                    "type": "linearized",
                    "image_point": sensor.image_point.tolist(),
                    "ground_point": sensor.ground_point.tolist(),
                    "ground_partials": sensor.ground_partials.tolist(),
                    "sensor_partials": sensor.sensor_partials.tolist(),
                    "parameter_covariance": sensor.parameter_covariance.tolist(),
                    "crs": crs_label(sensor.crs),
                },
            }
        )
    document: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "crs": crs_label(as_3d_crs(crs)),
        "images": images,
    }
    if initial_point is not None:
        document["initial_point"] = [float(v) for v in initial_point]
    return document
