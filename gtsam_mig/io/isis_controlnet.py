"""ISIS control networks: the binary (protobuf) ``.net`` file of version 5, read and written.

An ISIS control network ties images by control points, each measured (a *control measure*) in
two or more images named by their ISIS serial numbers. The version-5 file is laid out as

* a PVL text label at byte 0 (``Object = ProtoBuffer`` / ``Object = Core`` with
  ``HeaderStartByte``, ``HeaderBytes``, ``PointsStartByte``, ``PointsBytes``; ``Group =
  ControlNetworkInfo`` with ``Version = 5`` and informational counts), NUL-padded to byte 65536;
* at ``HeaderStartByte`` one ``ControlNetFileHeaderV0005`` message of ``HeaderBytes`` bytes;
* at ``PointsStartByte``, ``PointsBytes`` bytes of ``ControlPointFileEntryV0002`` messages, each
  preceded by its length as a 4-byte little-endian unsigned integer.

The messages are protocol buffers (proto2). They are decoded here by a small wire-format reader
(varints, 64-bit little-endian doubles, length-delimited strings, packed doubles and nested
messages) driven by a table of the fields of ISIS's ``.proto`` files, so no protobuf library is
needed; the writer encodes fields in field-number order, as protobuf serialisers do, so a file
ISIS wrote is written back byte for byte (``tests/test_isis_controlnet.py`` holds this).

The dataclasses keep ISIS's vocabulary in snake case (``apriori_x``, ``jigsaw_rejected``,
``reference_index``, ...) and its units: body-fixed rectangular coordinates in metres,
covariances in m^2 as the six upper-triangle values ``xx, xy, xz, yy, yz, zz``, pixels in ISIS's
convention. An optional field the file does not hold is ``None`` (a repeated one is ``()``), so
what is absent stays absent when written again. Fields this reader does not know are kept as
their raw bytes and written back unchanged.

**Pixels.** ISIS puts the centre of the upper-left pixel at (sample, line) = (1, 1), CSM (and
usgscsm) at (0.5, 0.5): ``csm = isis - 0.5`` in both (:func:`isis_to_csm`). Residuals are
differences of pixels and need no shift.

**Serial numbers.** A measure names its image by the ISIS serial number, for MRO CTX
``MRO/CTX/<spacecraft clock count>`` (e.g. ``MRO/CTX/0884541979:200``). An ALE/usgscsm ISD
carries the same count in its NAIF keyword ``CLOCK_ET_<spacecraft code>_<count>_COMPUTED``;
:func:`images_for_serials` pairs serial numbers with ISD files by it.
"""

from __future__ import annotations

import dataclasses
import json
import re
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array

#: Byte where ISIS puts the header message: the label is written into the NUL-filled space before.
LABEL_BYTES = 65536
#: The only file version read and written (ISIS's current binary format).
VERSION = 5
#: CSM pixel = ISIS pixel - ISIS_TO_CSM_SHIFT, in sample and in line.
ISIS_TO_CSM_SHIFT = 0.5


class PointType(IntEnum):
    """``ControlPointFileEntryV0002.PointType``; ISIS reads the obsolete Tie as Free, Ground as Fixed."""

    OBSOLETE_TIE = 0
    OBSOLETE_GROUND = 1
    FREE = 2
    CONSTRAINED = 3
    FIXED = 4


class AprioriSource(IntEnum):
    """``ControlPointFileEntryV0002.AprioriSource`` (of the a-priori surface point and radius)."""

    NONE = 0
    USER = 1
    AVERAGE_OF_MEASURES = 2
    REFERENCE = 3
    ELLIPSOID = 4
    DEM = 5
    BASEMAP = 6
    BUNDLE_SOLUTION = 7


class MeasureType(IntEnum):
    """``ControlPointFileEntryV0002.Measure.MeasureType``."""

    CANDIDATE = 0
    MANUAL = 1
    REGISTERED_PIXEL = 2
    REGISTERED_SUBPIXEL = 3


#: ISIS ``ControlMeasureLogData::NumericLogDataType``: the ``double_data_type`` of a log entry.
LOG_DATA_TYPES = {
    "Obsolete_Eccentricity": 1,
    "GoodnessOfFit": 2,
    "MinimumPixelZScore": 3,
    "MaximumPixelZScore": 4,
    "PixelShift": 5,
    "WholePixelCorrelation": 6,
    "SubPixelCorrelation": 7,
}


@dataclass(frozen=True)
class LogData:
    """One log entry of a point or measure (``PointLogData`` / ``MeasureLogData``)."""

    double_data_type: int | None = None
    double_data_value: float | None = None
    bool_data_type: int | None = None
    bool_data_value: bool | None = None
    unknown_fields: tuple[bytes, ...] = ()


@dataclass(frozen=True)
class ControlMeasure:
    """A point's measurement in one image (``ControlPointFileEntryV0002.Measure``), ISIS pixels."""

    serial_number: str
    type: MeasureType
    sample: float | None = None
    line: float | None = None
    sample_residual: float | None = None
    line_residual: float | None = None
    chooser_name: str | None = None
    datetime: str | None = None
    edit_lock: bool | None = None
    ignore: bool | None = None
    jigsaw_rejected: bool | None = None
    diameter: float | None = None
    apriori_sample: float | None = None
    apriori_line: float | None = None
    sample_sigma: float | None = None
    line_sigma: float | None = None
    log: tuple[LogData, ...] = ()
    unknown_fields: tuple[bytes, ...] = ()

    @property
    def csm_pixel(self) -> NDArray[np.float64]:
        """[sample, line] in CSM pixels (ISIS minus 0.5)."""
        if self.sample is None or self.line is None:
            raise InputError(f"the measure in {self.serial_number} has no sample/line")
        return isis_to_csm([self.sample, self.line])

    def log_value(self, name: str) -> float | None:
        """The value of the log entry `name` (a key of :data:`LOG_DATA_TYPES`), ``None`` if absent."""
        if name not in LOG_DATA_TYPES:
            raise InputError(f"unknown measure log type {name!r}; known: {', '.join(LOG_DATA_TYPES)}")
        code = LOG_DATA_TYPES[name]
        return next((entry.double_data_value for entry in self.log if entry.double_data_type == code), None)


@dataclass(frozen=True)
class ControlPoint:
    """A control point (``ControlPointFileEntryV0002``): body-fixed metres, covariances in m^2."""

    id: str
    type: PointType
    chooser_name: str | None = None
    datetime: str | None = None
    edit_lock: bool | None = None
    ignore: bool | None = None
    jigsaw_rejected: bool | None = None
    reference_index: int | None = None
    apriori_surf_point_source: AprioriSource | None = None
    apriori_surf_point_source_file: str | None = None
    apriori_radius_source: AprioriSource | None = None
    apriori_radius_source_file: str | None = None
    latitude_constrained: bool | None = None
    longitude_constrained: bool | None = None
    radius_constrained: bool | None = None
    apriori_x: float | None = None
    apriori_y: float | None = None
    apriori_z: float | None = None
    apriori_covar: tuple[float, ...] = ()
    adjusted_x: float | None = None
    adjusted_y: float | None = None
    adjusted_z: float | None = None
    adjusted_covar: tuple[float, ...] = ()
    log: tuple[LogData, ...] = ()
    measures: tuple[ControlMeasure, ...] = ()
    unknown_fields: tuple[bytes, ...] = ()

    @property
    def apriori_point(self) -> NDArray[np.float64] | None:
        """(3,) a-priori surface point, or ``None`` when the file has none."""
        return _xyz(self.apriori_x, self.apriori_y, self.apriori_z)

    @property
    def adjusted_point(self) -> NDArray[np.float64] | None:
        """(3,) adjusted surface point, or ``None``."""
        return _xyz(self.adjusted_x, self.adjusted_y, self.adjusted_z)

    @property
    def apriori_covariance(self) -> NDArray[np.float64] | None:
        """(3, 3) a-priori covariance (m^2), or ``None``."""
        return upper_to_matrix(self.apriori_covar) if self.apriori_covar else None

    @property
    def adjusted_covariance(self) -> NDArray[np.float64] | None:
        """(3, 3) adjusted covariance (m^2), or ``None``."""
        return upper_to_matrix(self.adjusted_covar) if self.adjusted_covar else None


@dataclass(frozen=True)
class ControlNetHeader:
    """The network's header message (``ControlNetFileHeaderV0005``)."""

    network_id: str
    target_name: str
    created: str | None = None
    last_modified: str | None = None
    description: str | None = None
    user_name: str | None = None
    num_points: int | None = None
    serial_numbers: tuple[str, ...] = ()
    target_radii: tuple[float, ...] = ()
    unknown_fields: tuple[bytes, ...] = ()


@dataclass(frozen=True)
class ImageMeasures:
    """The measures of one image, as arrays.

    Attributes
    ----------
    serial_number : str
    point_index : (k,) int
        Index of each measure's point in :attr:`ControlNetwork.points`.
    measure_index : (k,) int
        Index of the measure within its point.
    pixels : (k, 2)
        [sample, line] in **CSM** pixels (ISIS minus 0.5).
    sigmas : (k, 2)
        [sample_sigma, line_sigma] in pixels; NaN where the file gives none.
    """

    serial_number: str
    point_index: NDArray[np.intp]
    measure_index: NDArray[np.intp]
    pixels: NDArray[np.float64]
    sigmas: NDArray[np.float64]


@dataclass(frozen=True)
class ControlNetwork:
    """An ISIS control network: its header and its points, in the file's order."""

    header: ControlNetHeader
    points: tuple[ControlPoint, ...]

    @property
    def point_ids(self) -> list[str]:
        return [point.id for point in self.points]

    @property
    def n_measures(self) -> int:
        return sum(len(point.measures) for point in self.points)

    def serial_numbers(self) -> list[str]:
        """The images' serial numbers in the order they first appear."""
        return list(dict.fromkeys(m.serial_number for point in self.points for m in point.measures))

    def measures_by_image(self, include_ignored: bool = False) -> dict[str, ImageMeasures]:
        """Each image's measures in CSM pixels, keyed by serial number.

        Measures flagged ``ignore``, or of points flagged ``ignore``, are left out unless
        `include_ignored` (ISIS's jigsaw leaves them out too); jigsaw-rejected ones are kept,
        since a new adjustment judges them afresh.
        """
        rows: dict[str, list[tuple[int, int, ControlMeasure]]] = {}
        for p, point in enumerate(self.points):
            for k, measure in enumerate(point.measures):
                if include_ignored or not (point.ignore or measure.ignore):
                    rows.setdefault(measure.serial_number, []).append((p, k, measure))
        result = {}
        for serial, items in rows.items():
            sigmas = [[np.nan if s is None else s for s in (m.sample_sigma, m.line_sigma)] for _, _, m in items]
            result[serial] = ImageMeasures(
                serial_number=serial,
                point_index=np.array([p for p, _, _ in items], dtype=np.intp),
                measure_index=np.array([k for _, k, _ in items], dtype=np.intp),
                pixels=np.array([m.csm_pixel for _, _, m in items]).reshape(-1, 2),
                sigmas=np.array(sigmas, dtype=float).reshape(-1, 2),
            )
        return result

    def apriori_points(self) -> NDArray[np.float64]:
        """(n, 3) a-priori surface points (body-fixed m); InputError names a point without one."""
        return np.array(
            [_required(point, point.apriori_point, "a-priori point (fields 16-18)") for point in self.points]
        )

    def adjusted_points(self) -> NDArray[np.float64]:
        """(n, 3) adjusted surface points (body-fixed m)."""
        return np.array(
            [_required(point, point.adjusted_point, "adjusted point (fields 20-22)") for point in self.points]
        )

    def apriori_covariances(self) -> NDArray[np.float64]:
        """(n, 3, 3) a-priori covariances (m^2)."""
        return np.array([_required(p, p.apriori_covariance, "a-priori covariance (field 19)") for p in self.points])

    def adjusted_covariances(self) -> NDArray[np.float64]:
        """(n, 3, 3) adjusted covariances (m^2)."""
        return np.array([_required(p, p.adjusted_covariance, "adjusted covariance (field 23)") for p in self.points])

    def with_adjustment(
        self,
        points: ArrayLike,
        covariances: ArrayLike | None = None,
        residuals: ArrayLike | None = None,
        rejected: ArrayLike | None = None,
    ) -> ControlNetwork:
        """A copy carrying an adjustment's results, as jigsaw stores them.

        Parameters
        ----------
        points : (n, 3)
            Adjusted surface points (body-fixed m), in the order of :attr:`points`.
        covariances : (n, 3, 3), optional
            Their covariances (m^2), stored as the upper triangle; without them any old adjusted
            covariance is dropped, since it would describe other points.
        residuals : (m, 2), optional
            [sample, line] residuals in pixels (measured minus computed), one row per measure in
            the network's order (point by point, measure by measure).
        rejected : (m,) bool, optional
            Measures the adjustment rejected (``jigsaw_rejected``); ``False`` rows clear the flag.
        """
        n, m = len(self.points), self.n_measures
        xyz = finite_array(points, (n, 3), "adjusted points")
        covar = None
        if covariances is not None:
            matrices = finite_array(covariances, (n, 3, 3), "adjusted covariances")
            covar = [
                matrix_to_upper(covariance_matrix(c, 3, f"adjusted covariance of point {k}"))
                for k, c in enumerate(matrices)
            ]
        res = None if residuals is None else finite_array(residuals, (m, 2), "residuals")
        if rejected is not None:
            rejected = np.asarray(rejected)
            if rejected.shape != (m,) or rejected.dtype != bool:
                raise InputError(
                    f"rejected must be a boolean array of shape ({m},), got {rejected.dtype} {rejected.shape}"
                )
        new_points, row = [], 0
        for k, point in enumerate(self.points):
            measures = []
            for measure in point.measures:
                changes: dict[str, Any] = {}
                if res is not None:
                    changes.update(sample_residual=float(res[row, 0]), line_residual=float(res[row, 1]))
                if rejected is not None:
                    changes["jigsaw_rejected"] = True if rejected[row] else None
                measures.append(dataclasses.replace(measure, **changes))
                row += 1
            new_points.append(
                dataclasses.replace(
                    point,
                    adjusted_x=float(xyz[k, 0]),
                    adjusted_y=float(xyz[k, 1]),
                    adjusted_z=float(xyz[k, 2]),
                    adjusted_covar=() if covar is None else covar[k],
                    measures=tuple(measures),
                )
            )
        return ControlNetwork(self.header, tuple(new_points))


def isis_to_csm(pixels: ArrayLike) -> NDArray[np.float64]:
    """ISIS pixels ([sample, line], centre of the first pixel at 1) to CSM pixels (centre at 0.5)."""
    return np.asarray(pixels, dtype=float) - ISIS_TO_CSM_SHIFT


def csm_to_isis(pixels: ArrayLike) -> NDArray[np.float64]:
    """The inverse of :func:`isis_to_csm`."""
    return np.asarray(pixels, dtype=float) + ISIS_TO_CSM_SHIFT


def upper_to_matrix(upper: Sequence[float]) -> NDArray[np.float64]:
    """ISIS's stored covariance (xx, xy, xz, yy, yz, zz) as a symmetric 3x3 matrix."""
    xx, xy, xz, yy, yz, zz = upper
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], dtype=float)


def matrix_to_upper(matrix: ArrayLike) -> tuple[float, ...]:
    """A 3x3 covariance as ISIS stores it, (xx, xy, xz, yy, yz, zz)."""
    c = np.asarray(matrix, dtype=float)
    return tuple(float(v) for v in (c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]))


def _xyz(x: float | None, y: float | None, z: float | None) -> NDArray[np.float64] | None:
    # ISIS takes a surface point only when all three coordinates are present
    return None if x is None or y is None or z is None else np.array([x, y, z])


def _required(point: ControlPoint, value: NDArray[np.float64] | None, what: str) -> NDArray[np.float64]:
    if value is None:
        raise InputError(f"control point {point.id!r} has no {what}")
    return value


# --- the protobuf wire format ---------------------------------------------------------------

VARINT, FIXED64, LENGTH_DELIMITED, FIXED32 = 0, 1, 2, 5
WIRE_TYPE_NAMES = {0: "varint", 1: "64-bit", 2: "length-delimited", 3: "start group", 4: "end group", 5: "32-bit"}


class _WireError(Exception):
    """A decoding failure at an absolute byte offset; turned into a FileFormatError with context."""

    def __init__(self, message: str, offset: int):
        super().__init__(message)
        self.offset = offset


@dataclass(frozen=True)
class _Field:
    name: str  # the dataclass attribute
    proto_name: str  # the .proto name, for error messages
    kind: str  # string, double, bool, int32, enum, message, packed_double
    repeated: bool = False
    required: bool = False
    enum: type[IntEnum] | None = None
    message: type | None = None


_LOG_SCHEMA = {
    1: _Field("double_data_type", "doubleDataType", "int32"),
    2: _Field("double_data_value", "doubleDataValue", "double"),
    3: _Field("bool_data_type", "boolDataType", "int32"),
    4: _Field("bool_data_value", "boolDataValue", "bool"),
}
_MEASURE_SCHEMA = {
    1: _Field("serial_number", "serialnumber", "string", required=True),
    2: _Field("type", "type", "enum", required=True, enum=MeasureType),
    3: _Field("sample", "sample", "double"),
    4: _Field("line", "line", "double"),
    5: _Field("sample_residual", "sampleResidual", "double"),
    6: _Field("line_residual", "lineResidual", "double"),
    7: _Field("chooser_name", "choosername", "string"),
    8: _Field("datetime", "datetime", "string"),
    9: _Field("edit_lock", "editLock", "bool"),
    10: _Field("ignore", "ignore", "bool"),
    11: _Field("jigsaw_rejected", "jigsawRejected", "bool"),
    12: _Field("diameter", "diameter", "double"),
    13: _Field("apriori_sample", "apriorisample", "double"),
    14: _Field("apriori_line", "aprioriline", "double"),
    15: _Field("sample_sigma", "samplesigma", "double"),
    16: _Field("line_sigma", "linesigma", "double"),
    17: _Field("log", "log", "message", repeated=True, message=LogData),
}
_POINT_SCHEMA = {
    1: _Field("id", "id", "string", required=True),
    2: _Field("type", "type", "enum", required=True, enum=PointType),
    3: _Field("chooser_name", "chooserName", "string"),
    4: _Field("datetime", "datetime", "string"),
    5: _Field("edit_lock", "editLock", "bool"),
    6: _Field("ignore", "ignore", "bool"),
    7: _Field("jigsaw_rejected", "jigsawRejected", "bool"),
    8: _Field("reference_index", "referenceIndex", "int32"),
    9: _Field("apriori_surf_point_source", "aprioriSurfPointSource", "enum", enum=AprioriSource),
    10: _Field("apriori_surf_point_source_file", "aprioriSurfPointSourceFile", "string"),
    11: _Field("apriori_radius_source", "aprioriRadiusSource", "enum", enum=AprioriSource),
    12: _Field("apriori_radius_source_file", "aprioriRadiusSourceFile", "string"),
    13: _Field("latitude_constrained", "latitudeConstrained", "bool"),
    14: _Field("longitude_constrained", "longitudeConstrained", "bool"),
    15: _Field("radius_constrained", "radiusConstrained", "bool"),
    16: _Field("apriori_x", "aprioriX", "double"),
    17: _Field("apriori_y", "aprioriY", "double"),
    18: _Field("apriori_z", "aprioriZ", "double"),
    19: _Field("apriori_covar", "aprioriCovar", "packed_double", repeated=True),
    20: _Field("adjusted_x", "adjustedX", "double"),
    21: _Field("adjusted_y", "adjustedY", "double"),
    22: _Field("adjusted_z", "adjustedZ", "double"),
    23: _Field("adjusted_covar", "adjustedCovar", "packed_double", repeated=True),
    24: _Field("log", "log", "message", repeated=True, message=LogData),
    25: _Field("measures", "measures", "message", repeated=True, message=ControlMeasure),
}
_HEADER_SCHEMA = {
    1: _Field("network_id", "networkId", "string", required=True),
    2: _Field("target_name", "targetName", "string", required=True),
    3: _Field("created", "created", "string"),
    4: _Field("last_modified", "lastModified", "string"),
    5: _Field("description", "description", "string"),
    6: _Field("user_name", "userName", "string"),
    7: _Field("num_points", "numPoints", "int32"),
    8: _Field("serial_numbers", "serialNumbers", "string", repeated=True),  # older ISIS 3.x writers
    10: _Field("target_radii", "targetRadii", "double", repeated=True),  # newer writers, metres
}
_SCHEMAS: dict[type, dict[int, _Field]] = {
    LogData: _LOG_SCHEMA,
    ControlMeasure: _MEASURE_SCHEMA,
    ControlPoint: _POINT_SCHEMA,
    ControlNetHeader: _HEADER_SCHEMA,
}
_WIRE_TYPE = {
    "string": LENGTH_DELIMITED,
    "message": LENGTH_DELIMITED,
    "double": FIXED64,
    "bool": VARINT,
    "int32": VARINT,
    "enum": VARINT,
    "packed_double": LENGTH_DELIMITED,
}
#: ISIS stores a covariance as 6 upper-triangle values
_COVARIANCE_LENGTH = 6


def _read_varint(data: bytes, at: int, end: int) -> tuple[int, int]:
    """(value, next offset) of the base-128 varint at `at` (at most 10 bytes, within `end`)."""
    value, shift, start = 0, 0, at
    while True:
        if at >= end:
            raise _WireError("a varint runs past the end of its message", start)
        byte = data[at]
        at += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, at
        shift += 7
        if shift >= 70:
            raise _WireError("a varint is longer than 10 bytes", start)


def _iter_fields(data: bytes, start: int, end: int) -> Iterator[tuple[int, int, int, Any, int]]:
    """Yield (field number, wire type, tag offset, raw value, next offset) over data[start:end].

    The raw value of a varint is the int, of the others the (begin, end) of their bytes.
    """
    at = start
    while at < end:
        tag_at = at
        tag, at = _read_varint(data, at, end)
        number, wire = tag >> 3, tag & 7
        if number == 0:
            raise _WireError("a field tag has field number 0", tag_at)
        if wire == VARINT:
            value, at = _read_varint(data, at, end)
        elif wire in (FIXED64, FIXED32):
            size = 8 if wire == FIXED64 else 4
            if at + size > end:
                raise _WireError(f"field {number}: {size}-byte value runs past the end of its message", tag_at)
            value, at = (at, at + size), at + size
        elif wire == LENGTH_DELIMITED:
            length, at = _read_varint(data, at, end)
            if at + length > end:
                raise _WireError(
                    f"field {number}: length {length} runs past the end of its message "
                    f"(byte {end}) by {at + length - end} bytes",
                    tag_at,
                )
            value, at = (at, at + length), at + length
        else:
            raise _WireError(
                f"field {number} has wire type {wire} ({WIRE_TYPE_NAMES.get(wire, 'invalid')}), "
                "which these messages never use",
                tag_at,
            )
        yield number, wire, tag_at, value, at


def _decode(cls: type, data: bytes, start: int, end: int) -> Any:
    """Decode the message data[start:end] into the dataclass `cls` by its schema."""
    schema = _SCHEMAS[cls]
    values: dict[str, Any] = {}
    unknown: list[bytes] = []
    for number, wire, tag_at, raw, next_at in _iter_fields(data, start, end):
        field = schema.get(number)
        if field is None:
            unknown.append(bytes(data[tag_at:next_at]))
            continue
        try:
            value = _decode_value(field, number, wire, tag_at, raw, data)
        except _WireError as exc:
            if field.kind != "message" or wire != LENGTH_DELIMITED:
                raise
            # name the nested message (e.g. measures[1]) in which the fault lies
            raise _WireError(f"{field.proto_name}[{len(values.get(field.name, []))}]: {exc}", exc.offset) from None
        if field.repeated:
            values.setdefault(field.name, []).extend(value if isinstance(value, list) else [value])
        else:
            values[field.name] = value  # proto2: the last occurrence of a singular field wins
    for number, field in schema.items():
        if field.required and field.name not in values:
            raise _WireError(
                f"required field {number} ({field.proto_name}) is missing from the message at bytes {start}-{end}",
                start,
            )
        if field.repeated and field.name in values:
            values[field.name] = tuple(values[field.name])
    for name in ("apriori_covar", "adjusted_covar"):
        if name in values and len(values[name]) != _COVARIANCE_LENGTH:
            raise _WireError(f"{name} holds {len(values[name])} values, not the 6 of a 3x3 covariance", start)
    return cls(**values, unknown_fields=tuple(unknown))


def _decode_value(field: _Field, number: int, wire: int, tag_at: int, raw: Any, data: bytes) -> Any:
    expected = _WIRE_TYPE[field.kind]
    # protobuf readers take repeated doubles packed or one by one, whichever way they were declared
    packable = field.repeated and field.kind in ("double", "packed_double")
    if packable and wire in (FIXED64, LENGTH_DELIMITED):
        expected = wire
    if wire != expected:
        raise _WireError(
            f"field {number} ({field.proto_name}) has wire type {wire} ({WIRE_TYPE_NAMES[wire]}), "
            f"expected {expected} ({WIRE_TYPE_NAMES[expected]})",
            tag_at,
        )
    if field.kind in ("int32", "enum"):
        value = raw - (1 << 64) if raw >= 1 << 63 else raw  # negative int32 travel as 64-bit two's complement
        if not -(1 << 31) <= value < 1 << 31:
            raise _WireError(f"field {number} ({field.proto_name}) = {value} is not a 32-bit integer", tag_at)
        if field.enum is None:
            return value
        try:
            return field.enum(value)
        except ValueError:
            known = ", ".join(f"{e.value} {e.name}" for e in field.enum)
            raise _WireError(
                f"field {number} ({field.proto_name}) = {value} is not a {field.enum.__name__} ({known})", tag_at
            ) from None
    if field.kind == "bool":
        return bool(raw)
    begin, stop = raw
    if wire == FIXED64:
        return struct.unpack_from("<d", data, begin)[0]
    if packable:
        if (stop - begin) % 8:
            raise _WireError(
                f"field {number} ({field.proto_name}): packed doubles of {stop - begin} bytes, not a multiple of 8",
                tag_at,
            )
        return list(struct.unpack_from(f"<{(stop - begin) // 8}d", data, begin))
    if field.kind == "string":
        try:
            return bytes(data[begin:stop]).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _WireError(f"field {number} ({field.proto_name}) is not UTF-8 text: {exc}", tag_at) from None
    return _decode(field.message, data, begin, stop)


def _encode_varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative int32 as 10-byte two's complement, as protobuf writes them
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _encode(message: Any) -> bytes:
    """Serialise a message dataclass: known fields in field-number order, then the unknown ones."""
    out = bytearray()
    for number, field in sorted(_SCHEMAS[type(message)].items()):
        value = getattr(message, field.name)
        if value is None or (field.repeated and not value):
            continue
        wire = _WIRE_TYPE[field.kind]
        if field.kind == "packed_double":
            payload = struct.pack(f"<{len(value)}d", *value)
            out += _encode_varint(number << 3 | wire) + _encode_varint(len(payload)) + payload
            continue
        for item in value if field.repeated else (value,):
            out += _encode_varint(number << 3 | wire)
            if field.kind == "double":
                out += struct.pack("<d", item)
            elif field.kind in ("int32", "enum", "bool"):
                out += _encode_varint(int(item))
            else:
                payload = item.encode("utf-8") if field.kind == "string" else _encode(item)
                out += _encode_varint(len(payload)) + payload
    for raw in message.unknown_fields:
        out += raw
    return bytes(out)


# --- the file: label, header, points --------------------------------------------------------


def _parse_label(text: str, path: Path) -> dict[str, str]:
    """The keywords of a PVL label as ``"Object/Group/Keyword" -> value`` (the subset ISIS writes here)."""
    keywords: dict[str, str] = {}
    stack: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.lower() == "end":
            break
        name, equals, value = (part.strip() for part in line.partition("="))
        lowered = name.lower()
        if lowered in ("end_object", "end_group"):
            if not stack:
                raise FileFormatError(f"label: {name} without an open Object or Group", path, number)
            stack.pop()
        elif not equals:
            raise FileFormatError(f"label: expected 'Keyword = Value', got {line!r}", path, number)
        elif lowered in ("object", "group"):
            stack.append(value)
        else:
            keywords["/".join([*stack, name])] = value.strip('"')
    return keywords


def _label_int(keywords: dict[str, str], key: str, path: Path) -> int:
    if key not in keywords:
        raise FileFormatError(f"the label lacks {key.replace('/', ' > ')}", path)
    try:
        value = int(keywords[key])
    except ValueError:
        raise FileFormatError(
            f"the label's {key.rsplit('/', 1)[-1]} = {keywords[key]!r} is not an integer", path
        ) from None
    if value < 0:
        raise FileFormatError(f"the label's {key.rsplit('/', 1)[-1]} = {value} is negative", path)
    return value


def _point_context(data: bytes, start: int, end: int, index: int) -> str:
    """'point N (id ...)' for error messages: the id is read if the message begins with it, as ISIS writes."""
    try:
        number, wire, _, raw, _ = next(_iter_fields(data, start, end))
        if number == 1 and wire == LENGTH_DELIMITED:
            return f"point {index} (id {bytes(data[raw[0] : raw[1]]).decode('utf-8', 'replace')!r})"
    except (_WireError, StopIteration):
        pass
    return f"point {index}"


def read_control_network(path: str | Path) -> ControlNetwork:
    """Read an ISIS binary control network of version 5 (module docstring).

    Raises
    ------
    FileFormatError
        Not an ISIS binary network (label), a version other than 5, byte ranges of the label that
        point outside the file, a truncated or malformed message (a varint or length running past
        its end, a wire type the field does not have, a missing required field, an unknown enum
        value); the message names the byte offset and, inside the points, the point.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"cannot read the control network: {exc}", path) from exc
    label_end = data.find(b"\0", 0, LABEL_BYTES)
    text = data[: LABEL_BYTES if label_end < 0 else label_end].decode("latin-1")
    first = next((line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")), "")
    if re.fullmatch(r"Object\s*=\s*ControlNetwork", first, re.IGNORECASE):
        raise FileFormatError("this is a PVL (text) control network; only binary networks (version 5) are read", path)
    if not re.fullmatch(r"Object\s*=\s*ProtoBuffer", first, re.IGNORECASE):
        raise FileFormatError(
            f"not an ISIS binary control network: the label begins {first[:60]!r}, not 'Object = ProtoBuffer'", path
        )
    keywords = _parse_label(text, path)
    version = keywords.get("ProtoBuffer/ControlNetworkInfo/Version")
    if version != str(VERSION):
        raise FileFormatError(
            f"control network version {version!r}: only version {VERSION} is read "
            "(an older network can be written as version 5 by any current ISIS)",
            path,
        )
    core = {
        k: _label_int(keywords, f"ProtoBuffer/Core/{k}", path)
        for k in ("HeaderStartByte", "HeaderBytes", "PointsStartByte", "PointsBytes")
    }
    header_end = core["HeaderStartByte"] + core["HeaderBytes"]
    points_start, points_end = core["PointsStartByte"], core["PointsStartByte"] + core["PointsBytes"]
    if points_start != header_end:
        raise FileFormatError(
            f"the label's PointsStartByte {points_start} is not HeaderStartByte + HeaderBytes = {header_end}", path
        )
    if points_end > len(data):
        raise FileFormatError(
            f"the file is truncated: the label puts the points at bytes {points_start}-{points_end}, "
            f"the file has {len(data)} bytes",
            path,
        )
    try:
        header = _decode(ControlNetHeader, data, core["HeaderStartByte"], header_end)
    except _WireError as exc:
        raise FileFormatError(
            f"header message (bytes {core['HeaderStartByte']}-{header_end}), byte {exc.offset}: {exc}", path
        ) from None
    points: list[ControlPoint] = []
    at = points_start
    while at < points_end:
        index = len(points)
        if at + 4 > points_end:
            raise FileFormatError(
                f"point {index} at byte {at}: {points_end - at} bytes left where its 4-byte length belongs", path
            )
        (size,) = struct.unpack_from("<I", data, at)
        start, end = at + 4, at + 4 + size
        if end > points_end:
            raise FileFormatError(
                f"point {index} at byte {at}: its length {size} runs past the end of the points "
                f"(byte {points_end}, PointsBytes) by {end - points_end} bytes",
                path,
            )
        try:
            points.append(_decode(ControlPoint, data, start, end))
        except _WireError as exc:
            raise FileFormatError(
                f"{_point_context(data, start, end, index)}, message at byte {start}, byte {exc.offset}: {exc}", path
            ) from None
        at = end
    network = ControlNetwork(header, tuple(points))
    _check_counts(network, keywords, path)
    return network


def _check_counts(network: ControlNetwork, keywords: dict[str, str], path: Path) -> None:
    """The label's informational counts, when present, must match what was read (a cheap corruption test)."""
    for key, count in (("NumberOfPoints", len(network.points)), ("NumberOfMeasures", network.n_measures)):
        stated = keywords.get(f"ProtoBuffer/ControlNetworkInfo/{key}")
        if stated is not None and stated != str(count):
            raise FileFormatError(f"the label says {key} = {stated}, the file holds {count}", path)
    for index, point in enumerate(network.points):
        if point.reference_index is not None and not 0 <= point.reference_index < len(point.measures):
            raise FileFormatError(
                f"point {index} (id {point.id!r}): referenceIndex {point.reference_index} is not "
                f"one of its {len(point.measures)} measures",
                path,
            )


def _pvl_value(value: str) -> str:
    # PVL needs quotes around text with blanks or its special characters
    return f'"{value}"' if not value or re.search(r'[\s"\'=,(){}\[\]<>#&;]', value) else value


def _pvl_block(keyword: str, name: str, entries: Sequence[tuple[str, str]], indent: str) -> list[str]:
    width = max(len(k) for k, _ in entries)
    body = [f"{indent}  {k.ljust(width)} = {v}" for k, v in entries]
    return [f"{indent}{keyword} = {name}", *body, f"{indent}End_{keyword}"]


def _label(network: ControlNetwork, header_bytes: int, points_bytes: int) -> bytes:
    """The PVL label as ISIS writes it (its layout, keyword order and alignment)."""
    header = network.header
    core = [
        ("HeaderStartByte", str(LABEL_BYTES)),
        ("HeaderBytes", str(header_bytes)),
        ("PointsStartByte", str(LABEL_BYTES + header_bytes)),
        ("PointsBytes", str(points_bytes)),
    ]
    info = [("NetworkId", header.network_id), ("TargetName", header.target_name)]
    if header.target_radii:
        info.append(("TargetRadii", "(" + ", ".join(repr(r) for r in header.target_radii) + ")"))
    info += [
        ("UserName", header.user_name or ""),
        ("Created", header.created or ""),
        ("LastModified", header.last_modified or ""),
        ("Description", header.description or ""),
        ("NumberOfPoints", str(len(network.points))),
        ("NumberOfMeasures", str(network.n_measures)),
        ("Version", str(VERSION)),
    ]
    info = [(k, v if k == "TargetRadii" else _pvl_value(v)) for k, v in info]
    lines = [
        "Object = ProtoBuffer",
        *_pvl_block("Object", "Core", core, "  "),
        "",
        "  # This group is for informational purposes only",
        *_pvl_block("Group", "ControlNetworkInfo", info, "  "),
        "End_Object",
        "End",
    ]
    return ("\n".join(lines) + "\n").encode("latin-1")


def write_control_network(path: str | Path, network: ControlNetwork) -> Path:
    """Write `network` as an ISIS binary control network of version 5 (module docstring).

    The label is NUL-padded to byte 65536, the header message follows and then each point's
    message behind its 4-byte little-endian length, as ISIS writes them.

    Raises
    ------
    InputError
        A point with a covariance of other than 6 values, or a referenceIndex outside its measures.
    FileFormatError
        The file cannot be written.
    """
    path = Path(path)
    for point in network.points:
        for name in ("apriori_covar", "adjusted_covar"):
            if getattr(point, name) and len(getattr(point, name)) != _COVARIANCE_LENGTH:
                raise InputError(f"point {point.id!r}: {name} must hold 6 values (xx, xy, xz, yy, yz, zz)")
        if point.reference_index is not None and not 0 <= point.reference_index < len(point.measures):
            raise InputError(
                f"point {point.id!r}: referenceIndex {point.reference_index} is not one of its "
                f"{len(point.measures)} measures"
            )
    header = _encode(network.header)
    points = b"".join(struct.pack("<I", len(m)) + m for m in (_encode(p) for p in network.points))
    label = _label(network, len(header), len(points))
    if len(label) > LABEL_BYTES:
        raise InputError(f"the label takes {len(label)} bytes, more than the {LABEL_BYTES} before the header")
    try:
        path.write_bytes(label.ljust(LABEL_BYTES, b"\0") + header + points)
    except OSError as exc:
        raise FileFormatError(f"cannot write the control network: {exc}", path) from exc
    return path


# --- serial numbers and images ---------------------------------------------------------------

_CLOCK_KEY = re.compile(r"CLOCK_ET_(-?\d+)_(.+)_COMPUTED")


def isd_clock_count(isd: str | Path | dict[str, Any]) -> str:
    """The spacecraft clock count of an ALE/usgscsm ISD (its ``CLOCK_ET_<code>_<count>_COMPUTED`` keyword).

    Raises
    ------
    FileFormatError
        The ISD cannot be read, or names no clock count or more than one.
    """
    where = None if isinstance(isd, dict) else Path(isd)
    if where is not None:
        try:
            isd = json.loads(where.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FileFormatError(f"cannot read the ISD: {exc}", where) from exc
    keywords = isd.get("naif_keywords") if isinstance(isd, dict) else None
    if not isinstance(keywords, dict):
        raise FileFormatError("the ISD has no naif_keywords", where)
    counts = {match.group(2) for key in keywords if (match := _CLOCK_KEY.fullmatch(key))}
    if len(counts) != 1:
        raise FileFormatError(
            f"the ISD's naif_keywords name {len(counts)} clock counts (CLOCK_ET_<code>_<count>_COMPUTED)"
            f"{': ' + ', '.join(sorted(counts)) if counts else ''}; need exactly one",
            where,
        )
    return counts.pop()


def images_for_serials(serial_numbers: Iterable[str], isd_paths: Iterable[str | Path]) -> dict[str, Path]:
    """Map ISIS serial numbers (``.../<clock count>``) to the ISD files carrying that clock count.

    Raises
    ------
    InputError
        A serial number matching no ISD, or two ISDs with the same clock count.
    FileFormatError
        As :func:`isd_clock_count`.
    """
    by_count: dict[str, Path] = {}
    for isd_path in map(Path, isd_paths):
        count = isd_clock_count(isd_path)
        if count in by_count:
            raise InputError(f"{by_count[count].name} and {isd_path.name} carry the same clock count {count}")
        by_count[count] = isd_path
    result = {}
    for serial in serial_numbers:
        count = serial.rsplit("/", 1)[-1]
        if count not in by_count:
            raise InputError(
                f"serial number {serial!r}: no ISD has clock count {count!r} "
                f"(they have {', '.join(sorted(by_count)) or 'none'})"
            )
        result[serial] = by_count[count]
    return result
