"""Reader for usgscsm image support data (ISD, JSON, the format ALE writes) of linescan cameras.

:func:`read_csm_isd` turns an ISD of ``name_model`` ``USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL`` into a
:class:`~gtsam_mig.sensors.csm_linescan.CsmLinescanModel`, building the sensor state as usgscsm's
``constructStateFromIsd`` does:

* **Positions**: ``instrument_position`` (km, km/s) resampled on max(25, n) equally spaced times
  from its first to its last time by cubic Hermite interpolation of the positions and velocities
  (ALE's "spline" for states with velocities), then rotated into the body frame with
  ``body_rotation`` (quaternions SLERP-interpolated; velocity R (v - w x r) with the linearly
  interpolated angular velocity w, as ALE rotates states) and converted to metres. The model
  interpolates that grid by Lagrange polynomials (usgscsm's linescan model does so whatever the
  ISD's ``interpolation_method``; an ISD asking another method is refused rather than silently
  read differently). Positions whose ``reference_frame`` is the body frame
  (``body_rotation.time_dependent_frames[0]``) are taken as body-fixed; any other frame than the
  body rotation's inertial one (1, J2000) is refused.
* **Attitude**: camera-to-body rotations R_body(t) R_sensor(t)^T at the merged times of
  ``instrument_pointing`` (J2000 -> camera: quaternions [w, x, y, z], then ``constant_rotation``)
  and ``body_rotation``, resampled by SLERP on as many equally spaced times, stored with a
  continuous sign so that the per-component Lagrange interpolation is meaningful.
* Camera: ``focal_length_model.focal_length``, ``focal2pixel_lines/samples``, ``detector_center``,
  ``starting_detector_line/sample``, ``detector_line/sample_summing``, ``optical_distortion``
  (radial or transverse); time: ``line_scan_rate``, ``center_ephemeris_time``; body: ``radii``.

Quaternion convention (checked against usgscsm on the CTX ISDs, SOURCE.txt of the data): the ISD
quaternions are scalar-first and R(q), the usual active matrix, maps J2000 components to the target
frame's.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from gtsam_mig.geodesy.bodies import body_from_radii
from gtsam_mig.plumbing.errors import FileFormatError, MigError
from gtsam_mig.sensors.csm_distortion import distortion_from_isd
from gtsam_mig.sensors.csm_linescan import CsmLinescanModel, LinescanGeometry

LINESCAN_MODEL_NAME = "USGS_ASTRO_LINE_SCANNER_SENSOR_MODEL"
#: usgscsm resamples the positions on at least this many nodes ("to help with lagrange interpolation").
MIN_POSITION_NODES = 25
#: The inertial frame code of NAIF (J2000).
J2000 = 1
#: How far (s) the body rotation may stop short of the times it must rotate (clock rounding).
TIME_SLACK = 1e-6

_UNITS = {"km": 1000.0, "m": 1.0}


class _Isd:
    """Typed access to the ISD's fields, raising FileFormatError that names the field."""

    def __init__(self, data: Mapping[str, Any], source: str | None):
        if not isinstance(data, Mapping):
            raise FileFormatError("an ISD must be a JSON object", source)
        self.data, self.source = data, source

    def get(self, *keys: str) -> Any:
        node: Any = self.data
        for depth, key in enumerate(keys):
            if not isinstance(node, Mapping) or key not in node:
                raise FileFormatError(f"the ISD has no {'.'.join(keys[: depth + 1])!r}", self.source)
            node = node[key]
        return node

    def has(self, *keys: str) -> bool:
        node: Any = self.data
        for key in keys:
            if not isinstance(node, Mapping) or key not in node:
                return False
            node = node[key]
        return True

    def array(self, *keys: str, shape: tuple[int | None, ...]) -> NDArray[np.float64]:
        name = ".".join(keys)
        value = self.get(*keys)
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise FileFormatError(f"{name} must be numbers", self.source) from exc
        if array.ndim != len(shape) or any(w is not None and h != w for h, w in zip(array.shape, shape)):
            want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
            raise FileFormatError(f"{name} must have shape {want}, got {array.shape}", self.source)
        if not np.all(np.isfinite(array)):
            raise FileFormatError(f"{name} holds NaN or infinite values", self.source)
        return array

    def number(self, *keys: str) -> float:
        value = self.get(*keys)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise FileFormatError(f"{'.'.join(keys)} must be a finite number, got {value!r}", self.source)
        return float(value)

    def count(self, *keys: str) -> int:
        value = self.number(*keys)
        if value != round(value) or value < 1:
            raise FileFormatError(f"{'.'.join(keys)} must be a positive whole number, got {value!r}", self.source)
        return int(value)

    def times(self, *keys: str) -> NDArray[np.float64]:
        times = self.array(*keys, shape=(None,))
        if len(times) < 2 or np.any(np.diff(times) <= 0):
            raise FileFormatError(f"{'.'.join(keys)} must be at least two strictly increasing times", self.source)
        return times

    def unit(self, *keys: str, default: str) -> float:
        name = self.get(*keys) if self.has(*keys) else default
        if name not in _UNITS:
            raise FileFormatError(f"{'.'.join(keys)} must be 'km' or 'm', got {name!r}", self.source)
        return _UNITS[name]


def _hermite(
    times: NDArray[np.float64], values: NDArray[np.float64], rates: NDArray[np.float64], t: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cubic Hermite interpolation (ALE's states "spline") of values and their rates at t: values, rates."""
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    h = (times[i + 1] - times[i])[:, None]
    s = (t[:, None] - times[i][:, None]) / h
    p0, p1, m0, m1 = values[i], values[i + 1], rates[i] * h, rates[i + 1] * h
    s2, s3 = s * s, s * s * s
    value = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
    rate = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h
    return value, rate


def _rotations(isd: _Isd, key: str) -> tuple[NDArray[np.float64], Rotation]:
    """Times and rotations of an orientation block (quaternions [w, x, y, z], any constant rotation after them)."""
    times = isd.times(key, "ephemeris_times")
    wxyz = isd.array(key, "quaternions", shape=(len(times), 4))
    norm = np.linalg.norm(wxyz, axis=1)
    if np.any(np.abs(norm - 1.0) > 1e-6):
        k = int(np.argmax(np.abs(norm - 1.0)))
        raise FileFormatError(f"{key}.quaternions[{k}] is not a unit quaternion (norm {norm[k]:.9f})", isd.source)
    rotation = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]])
    if isd.has(key, "constant_rotation"):
        constant = isd.array(key, "constant_rotation", shape=(9,)).reshape(3, 3)
        if not np.allclose(constant @ constant.T, np.eye(3), atol=1e-6) or np.linalg.det(constant) < 0:
            raise FileFormatError(f"{key}.constant_rotation is not a rotation matrix", isd.source)
        rotation = Rotation.from_matrix(constant) * rotation
    return times, rotation


def _covering(times: NDArray[np.float64], t: NDArray[np.float64], what: str, isd: _Isd) -> NDArray[np.float64]:
    """t clipped into `times`' span, refusing times farther outside than TIME_SLACK."""
    if t[0] < times[0] - TIME_SLACK or t[-1] > times[-1] + TIME_SLACK:
        raise FileFormatError(
            f"{what} covers {times[0]:.6f}..{times[-1]:.6f} s, not the times {t[0]:.6f}..{t[-1]:.6f} s it must rotate",
            isd.source,
        )
    return np.clip(t, times[0], times[-1])


def _frame_kind(isd: _Isd, key: str, body_frame: int, inertial: int) -> str:
    frame = isd.get(key, "reference_frame") if isd.has(key, "reference_frame") else inertial
    if frame == inertial:
        return "inertial"
    if frame == body_frame:
        return "body"
    raise FileFormatError(
        f"{key}.reference_frame {frame!r} is neither the body rotation's inertial frame ({inertial}) nor the body "
        f"frame ({body_frame})",
        isd.source,
    )


def _states(isd: _Isd, body_rotation: Slerp, body_times: NDArray[np.float64], body_frame: int, inertial: int):
    """usgscsm's position grid: (t0, dt, positions m, velocities m/s) in the body frame, absolute times."""
    times = isd.times("instrument_position", "ephemeris_times")
    scale = isd.unit("instrument_position", "unit", default="km")
    positions = isd.array("instrument_position", "positions", shape=(len(times), 3)) * scale
    if not isd.has("instrument_position", "velocities"):
        raise FileFormatError("instrument_position has no 'velocities' (usgscsm interpolates with them)", isd.source)
    velocities = isd.array("instrument_position", "velocities", shape=(len(times), 3)) * scale
    n = max(MIN_POSITION_NODES, len(times))
    step = (times[-1] - times[0]) / (n - 1)
    grid = times[0] + step * np.arange(n)
    grid[-1] = min(grid[-1], times[-1])
    position, velocity = _hermite(times, positions, velocities, grid)
    if _frame_kind(isd, "instrument_position", body_frame, inertial) == "inertial":
        at = _covering(body_times, grid, "body_rotation", isd)
        rotation = body_rotation(at)
        if isd.has("body_rotation", "angular_velocities"):
            rates = isd.array("body_rotation", "angular_velocities", shape=(len(body_times), 3))
            omega = np.column_stack([np.interp(at, body_times, rates[:, k]) for k in range(3)])
        else:  # the SLERP's own rate, in the inertial frame
            i = np.clip(np.searchsorted(body_times, at, side="right") - 1, 0, len(body_times) - 2)
            relative = (body_rotation(body_times[i]).inv() * body_rotation(body_times[i + 1])).as_rotvec()
            omega = -relative / (body_times[i + 1] - body_times[i])[:, None]
        velocity = rotation.apply(velocity - np.cross(omega, position))
        position = rotation.apply(position)
    return grid, step, position, velocity


def _attitude(isd: _Isd, body_rotation: Slerp, body_times: NDArray[np.float64], body_frame: int, inertial: int):
    """usgscsm's quaternion grid: (t0, dt, camera-to-body quaternions (x, y, z, w)), absolute times."""
    times, sensor = _rotations(isd, "instrument_pointing")
    sensor_slerp = Slerp(times, sensor)
    if _frame_kind(isd, "instrument_pointing", body_frame, inertial) == "inertial":
        merged = np.union1d(times, body_times)
        merged = merged[(merged >= times[0]) & (merged <= times[-1])]
        to_body = body_rotation(_covering(body_times, merged, "body_rotation", isd)) * sensor_slerp(merged).inv()
    else:
        merged, to_body = times, sensor.inv()
    n = len(merged)
    step = (merged[-1] - merged[0]) / (n - 1)
    grid = np.minimum(merged[0] + step * np.arange(n), merged[-1])
    q = Slerp(merged, to_body)(grid).as_quat()
    # a continuous sign: neighbouring quaternions in the same hemisphere (Lagrange per component)
    flips = np.cumsum(np.concatenate([[0], np.einsum("ij,ij->i", q[1:], q[:-1]) < 0])) % 2 == 1
    q[flips] *= -1
    return grid, step, q


def read_csm_isd(
    source: str | Path | Mapping[str, Any],
    parameter_covariance: NDArray[np.float64] | None = None,
    reference_height: float | None = None,
) -> CsmLinescanModel:
    """The CSM linescan model of a usgscsm ISD (a JSON file, or its content as a dict).

    Parameters
    ----------
    source : path or mapping
    parameter_covariance : (16, 16), optional
        Overrides usgscsm's default a-priori covariance of the 16 parameters.
    reference_height : float, optional
        Overrides the middle of the ISD's ``reference_height`` range.

    Raises
    ------
    FileFormatError
        Unreadable JSON, another ``name_model``, missing or malformed fields, an unsupported
        distortion model or interpolation method, reference frames it cannot place.
    """
    path: str | None = None
    if isinstance(source, Mapping):
        data = source
    else:
        path = str(source)
        try:
            data = json.loads(Path(source).read_text())
        except json.JSONDecodeError as exc:
            raise FileFormatError(f"malformed JSON: {exc.msg}", path, exc.lineno) from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise FileFormatError(f"cannot read the file: {exc}", path) from exc
    isd = _Isd(data, path)
    model_name = isd.get("name_model")
    if model_name != LINESCAN_MODEL_NAME:
        raise FileFormatError(f"name_model is {model_name!r}, not {LINESCAN_MODEL_NAME!r}", path)
    method = isd.get("interpolation_method") if isd.has("interpolation_method") else "lagrange"
    if not isinstance(method, str) or method.lower() != "lagrange":
        raise FileFormatError(
            f"interpolation_method {method!r}: usgscsm's linescan model interpolates by Lagrange polynomials only",
            path,
        )

    radius = isd.unit("radii", "unit", default="km")
    body = body_from_radii(isd.number("radii", "semimajor") * radius, isd.number("radii", "semiminor") * radius)
    center = isd.number("center_ephemeris_time")
    rates = isd.array("line_scan_rate", shape=(None, 3))
    if len(rates) == 0:
        raise FileFormatError("line_scan_rate has no blocks", path)

    body_times, body_rot = _rotations(isd, "body_rotation")
    frames = (
        isd.get("body_rotation", "time_dependent_frames")
        if isd.has("body_rotation", "time_dependent_frames")
        else [None]
    )
    body_frame = frames[0] if isinstance(frames, list) and frames else None
    inertial = isd.get("body_rotation", "reference_frame") if isd.has("body_rotation", "reference_frame") else J2000
    body_slerp = Slerp(body_times, body_rot)
    eph_grid, eph_step, positions, velocities = _states(isd, body_slerp, body_times, body_frame, inertial)
    quat_grid, quat_step, quaternions = _attitude(isd, body_slerp, body_times, body_frame, inertial)

    heights = (
        (isd.number("reference_height", "minheight"), isd.number("reference_height", "maxheight"))
        if isd.has("reference_height")
        else (0.0, 0.0)
    )
    detector_center = isd.get("detector_center")
    if not isinstance(detector_center, Mapping):
        raise FileFormatError("detector_center must be an object with 'line' and 'sample'", path)
    try:
        geometry = LinescanGeometry(
            name=Path(path).name if path else str(data.get("image_identifier", "")),
            platform=str(data.get("name_platform", "")),
            sensor=str(data.get("name_sensor", "")),
            n_lines=isd.count("image_lines"),
            n_samples=isd.count("image_samples"),
            scan_lines=rates[:, 0],
            scan_times=rates[:, 1],
            scan_periods=rates[:, 2],
            center_time=center,
            ephemeris_t0=float(eph_grid[0] - center),
            ephemeris_dt=float(eph_step),
            positions=positions,
            velocities=velocities,
            quaternion_t0=float(quat_grid[0] - center),
            quaternion_dt=float(quat_step),
            quaternions=quaternions,
            focal_length=isd.number("focal_length_model", "focal_length"),
            focal2pixel_lines=isd.array("focal2pixel_lines", shape=(3,)),
            focal2pixel_samples=isd.array("focal2pixel_samples", shape=(3,)),
            detector_line_origin=isd.number("detector_center", "line"),
            detector_sample_origin=isd.number("detector_center", "sample"),
            starting_detector_line=isd.number("starting_detector_line"),
            starting_detector_sample=isd.number("starting_detector_sample"),
            line_summing=isd.number("detector_line_summing"),
            sample_summing=isd.number("detector_sample_summing"),
            distortion=distortion_from_isd(isd.get("optical_distortion"), path),
            body=body,
            height_range=heights,
        )
    except FileFormatError:
        raise
    except MigError as exc:  # a model the ISD's values cannot make (no intersection, singular camera)
        raise FileFormatError(f"the ISD does not describe a usable linescan camera: {exc}", path) from exc
    return CsmLinescanModel(geometry, parameter_covariance=parameter_covariance, reference_height=reference_height)
