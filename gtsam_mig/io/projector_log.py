"""Reader for the projector-log format of the reference MIG testbed (``HOURMIG`` lines).

The files are the logs published with Settergren & Merickel (2017) (``hourmig10.txt``, 10
images, and ``hourmig.txt``, 1000 images; see ``gtsam_mig/data/SOURCE.md``). Lines not starting
with ``HOURMIG`` (and not inside a matrix block) are the producing program's noise and skipped.

Component order (a correction to the data README)
------------------------------------------------
The measurement ``IPXY``, the projections ``HOURMIG_G2IXY`` and the residuals ``RES`` list
(sample, line) = (a, b), but the rows of ``ground partials (2x3)``, the columns of
``sensor partials (18x2)`` and the 2x2 ``W`` / ``Winv`` blocks are in (line, sample) = (b, a)
order: the data README's "rows a then b" is the wrong way round. The evidence, checked in the
tests: the change of ``G2IXY`` between passes equals B times the logged correction only with
the rows swapped (to 1e-4 px), and the logged ``bwwf_i`` equals B' Winv f only with f's components
swapped. The reader permutes every block into (a, b) order, the order of the measurement.
"""

from __future__ import annotations

import lzma
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.geodesy.frames import utm_crs
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.plumbing.validation import index_array, positive_sigmas
from gtsam_mig.sensors.linearized import LinearizedSensorModel

#: Ground frame of the testbed: WGS84 / UTM zone 11N easting, northing, ellipsoidal height.
REFERENCE_CRS = utm_crs(11, north=True)

#: The testbed's a priori sigmas of the 18 adjustable parameters (data README): position (m),
#: velocity (m/s), acceleration (m/s^2), attitude (rad), rate (rad/s), acceleration (rad/s^2),
#: three of each. They reproduce the logged combined covariances W = A' C_p A.
REFERENCE_PARAMETER_SIGMAS = np.repeat([1.0, 0.1, 0.01, 4.24e-6, 0.424e-6, 0.0424e-6], 3)

_SWAP = [1, 0]  # (b, a) -> (a, b)
#: Relative agreement required of RES and IPXY - G2IXY (the shipped logs: 1e-10 px at 3e4 px).
RES_TOLERANCE = 1e-9


@dataclass(frozen=True)
class LoggedEvaluation:
    """One image evaluated by the producing program at one ground point (one block)."""

    image_point: NDArray[np.float64]          # (2,) G2IXY, (a, b)
    ground_partials: NDArray[np.float64]      # (2, 3) B, rows (a, b)
    sensor_partials: NDArray[np.float64]      # (2, 18) A, rows (a, b)
    covariance: NDArray[np.float64]           # (2, 2) printed "W" = A C_p A', (a, b)
    residual: NDArray[np.float64]             # (2,) RES = IPXY - G2IXY
    chi_square: float                         # RES' Winv RES (the RES line's third number)


@dataclass(frozen=True)
class LoggedImage:
    """An image of the log: its measurement, its ray, and its evaluations (one per pass)."""

    index: int
    name: str
    measurement: NDArray[np.float64]          # (2,) IPXY, (a, b)
    ray: NDArray[np.float64]                  # (3, 3) GPHI, GPMD, GPLO in UTM 11N
    evaluations: tuple[LoggedEvaluation, ...]

    @property
    def base_name(self) -> str:
        """The real image the model was perturbed from (name without ``_ERRORnn``)."""
        return self.name.rsplit("_ERROR", 1)[0]


@dataclass(frozen=True)
class LoggedSolution:
    """The producing program's own MIG result (only in the 10-image log)."""

    point: NDArray[np.float64]                # (3,) FINAL
    covariance: NDArray[np.float64]           # (3, 3) COV, m^2
    reference_variance: float                 # REFVAR


@dataclass(frozen=True)
class ProjectorLog:
    """A parsed projector log.

    Attributes
    ----------
    images : tuple of LoggedImage
    start_point : (3,)
        G0, the program's starting ground point.
    corrections : (passes - 1, 3)
        The logged iteration corrections (``iter k delta``).
    solution : LoggedSolution or None
    path : str
    """

    images: tuple[LoggedImage, ...]
    start_point: NDArray[np.float64]
    corrections: NDArray[np.float64]
    solution: LoggedSolution | None
    path: str

    crs = REFERENCE_CRS

    def __len__(self) -> int:
        return len(self.images)

    @property
    def n_evaluations(self) -> int:
        """Number of passes every image was evaluated in."""
        return len(self.images[0].evaluations)

    def sensor_model(
        self,
        index: int,
        evaluation: int = 0,
        parameter_sigmas: ArrayLike = REFERENCE_PARAMETER_SIGMAS,
    ) -> LinearizedSensorModel:
        """The linearized model of image `index`: IPXY + B (X - GPMD) + A p (data README).

        Parameters
        ----------
        evaluation : int
            Which pass's partials to use (0: at G0).
        parameter_sigmas : (18,)
            The a priori sigmas of the parameter corrections.
        """
        image = self.images[int(index_array([index], len(self.images), "image index")[0])]
        if isinstance(evaluation, (bool, np.bool_)) or not isinstance(evaluation, (int, np.integer)) or not 0 <= evaluation < len(image.evaluations):
            raise InputError(
                f"evaluation {evaluation!r} does not exist: the log has {len(image.evaluations)} passes, "
                f"numbered 0..{len(image.evaluations) - 1}"
            )
        logged = image.evaluations[int(evaluation)]
        sigmas = positive_sigmas(parameter_sigmas, logged.sensor_partials.shape[1], "parameter_sigmas")
        return LinearizedSensorModel(
            image_point=image.measurement,
            ground_point=image.ray[1],
            ground_partials=logged.ground_partials,
            sensor_partials=logged.sensor_partials,
            parameter_covariance=np.diag(sigmas**2),
            crs=REFERENCE_CRS,
        )

    def ray_bundle(self, indices: ArrayLike | None = None) -> RayBundle:
        """The logged rays (GPHI at truth + 10 m, GPLO at truth - 10 m) of the chosen images."""
        chosen = slice(None) if indices is None else index_array(indices, len(self.images), "image indices")
        rays = np.array([image.ray for image in self.images])[chosen]
        return RayBundle(rays[:, 0], rays[:, 2], REFERENCE_CRS)

    def observations(
        self,
        indices: ArrayLike | None = None,
        evaluation: int = 0,
        parameter_sigmas: ArrayLike = REFERENCE_PARAMETER_SIGMAS,
    ) -> list[ImageObservation]:
        """Image observations (zero measurement covariance, as in the log) of the chosen images."""
        chosen = range(len(self.images)) if indices is None else index_array(indices, len(self.images), "image indices")
        return [
            ImageObservation(
                sensor=self.sensor_model(int(i), evaluation, parameter_sigmas),
                measurement=self.images[int(i)].measurement,
                image_id=self.images[int(i)].name,
            )
            for i in chosen
        ]


class _Lines:
    """Line cursor that turns every parse problem into a FileFormatError with a line number."""

    def __init__(self, lines: list[str], path: str):
        self.lines = lines
        self.path = path
        self.pos = 0

    def error(self, message: str, line: int | None = None) -> FileFormatError:
        return FileFormatError(message, self.path, self.pos if line is None else line)

    def __iter__(self) -> Iterator[str]:
        while self.pos < len(self.lines):
            self.pos += 1
            yield self.lines[self.pos - 1]

    def numbers(self, tokens: list[str], count: int, what: str) -> NDArray[np.float64]:
        if len(tokens) != count:
            raise self.error(f"{what}: expected {count} numbers, found {len(tokens)}")
        try:
            values = np.array([float(t) for t in tokens])
        except ValueError:
            raise self.error(f"{what}: not a number in {' '.join(tokens)!r}") from None
        if not np.all(np.isfinite(values)):
            raise self.error(f"{what}: NaN or infinite value")
        return values

    def matrix(self, header: str, rows: int, cols: int) -> NDArray[np.float64]:
        """Read the `rows` lines ``row   k: v1 v2 ...`` following a block header."""
        out = np.empty((rows, cols))
        for k in range(rows):
            if self.pos >= len(self.lines):
                raise self.error(f"file ends inside the {header!r} block")
            self.pos += 1
            tokens = self.lines[self.pos - 1].split()
            if len(tokens) < 2 or tokens[0] != "row" or tokens[1] != f"{k}:":
                raise self.error(f"{header!r} block: expected 'row {k}:', found {self.lines[self.pos - 1]!r}")
            out[k] = self.numbers(tokens[2:], cols, f"{header!r} row {k}")
        return out

    def expect_header(self, header: str) -> None:
        if self.pos >= len(self.lines) or self.lines[self.pos].strip() != header:
            found = self.lines[self.pos] if self.pos < len(self.lines) else "end of file"
            raise self.error(f"expected block {header!r}, found {found!r}", self.pos + 1)
        self.pos += 1


def _read_block(
    cursor: _Lines, tokens: list[str], n_images: int, measurements: dict[int, NDArray[np.float64]]
) -> tuple[int, LoggedEvaluation]:
    """One ``HOURMIG_G2IXY`` block: projection, partials, W, Winv, RES and (optional) bwwb/bwwf.

    RES must equal the image's IPXY minus this G2IXY (the logs agree to 1e-10 px): a corrupt
    number in either (1e300, say) would otherwise be taken as a measurement and move the point.
    """
    values = cursor.numbers(tokens[1:], 3, "HOURMIG_G2IXY")
    index = int(values[0])
    if index != values[0] or not 0 <= index < n_images:
        raise cursor.error(f"HOURMIG_G2IXY names image {values[0]:g}, but the log has {n_images} images")
    measurement = measurements.get(index)
    cursor.expect_header("ground partials (2x3)")
    b = cursor.matrix("ground partials (2x3)", 2, 3)
    cursor.expect_header("sensor partials (18x2)")
    a = cursor.matrix("sensor partials (18x2)", 18, 2)
    cursor.expect_header("W (2x2)")
    w = cursor.matrix("W (2x2)", 2, 2)
    cursor.expect_header("Winv (2x2)")
    cursor.matrix("Winv (2x2)", 2, 2)
    if cursor.pos >= len(cursor.lines):
        raise cursor.error("file ends before the RES line of a block")
    cursor.pos += 1
    res_tokens = cursor.lines[cursor.pos - 1].split()
    if res_tokens[:2] != ["HOURMIG", "RES"]:
        raise cursor.error(f"expected 'HOURMIG RES', found {cursor.lines[cursor.pos - 1]!r}")
    res = cursor.numbers(res_tokens[2:], 4, "HOURMIG RES")
    if int(res[0]) != index:
        raise cursor.error(f"RES line names image {res[0]:g} inside the block of image {index}")
    if measurement is not None and np.any(np.abs(measurement - values[1:3] - res[1:3]) > RES_TOLERANCE * (1.0 + np.abs(measurement))):
        raise cursor.error(
            f"image {index}: RES {res[1:3].tolist()} is not IPXY {measurement.tolist()} minus G2IXY "
            f"{values[1:3].tolist()}: the measurement, the projection or the residual is corrupt"
        )
    # bwwb_i / bwwf_i (only in the passes before a correction) are derived numbers: skip them.
    for header, cols in (("bwwb_i (3x3)", 3), ("bwwf_i (3x1)", 1)):
        if cursor.pos < len(cursor.lines) and cursor.lines[cursor.pos].strip() == header:
            cursor.pos += 1
            cursor.matrix(header, 3, cols)
    evaluation = LoggedEvaluation(
        image_point=values[1:3],
        ground_partials=b[_SWAP],
        sensor_partials=a.T[_SWAP],
        covariance=w[np.ix_(_SWAP, _SWAP)],
        residual=res[1:3],
        chi_square=float(res[3]),
    )
    return index, evaluation


def _read_text(path: Path) -> str:
    try:
        if path.suffix == ".xz":
            with lzma.open(path, "rt", encoding="utf-8-sig", errors="replace") as handle:
                return handle.read()
        return path.read_text(encoding="utf-8-sig", errors="replace")
    except (OSError, EOFError, lzma.LZMAError) as exc:
        raise FileFormatError(f"cannot read the file: {exc}", path) from exc


def read_projector_log(path: str | Path) -> ProjectorLog:
    """Parse a projector log (plain text, or ``.xz``-compressed).

    Raises
    ------
    FileFormatError
        On any malformed, missing, repeated or inconsistent record, with its line number: no images, an
        image name listed twice,
        an image without IPXY or without its three ray points, a count ``NIMG`` that differs
        from the images listed, a truncated or misnumbered matrix block, a block for an
        unknown image, passes of unequal length, FINAL without COV and REFVAR.
    """
    path = Path(path)
    cursor = _Lines(_read_text(path).splitlines(), str(path))
    names: list[str] = []
    measurements: dict[int, NDArray[np.float64]] = {}
    rays: dict[int, dict[str, NDArray[np.float64]]] = {}
    passes: list[dict[int, LoggedEvaluation]] = [{}]
    corrections: list[NDArray[np.float64]] = []
    start = None
    declared = None
    final: dict[str, object] = {}
    once: dict[str, int] = {}  # records that appear once per log -> their line

    for line in cursor:
        if not line.startswith("HOURMIG"):
            continue
        tokens = line.split()
        tag = tokens[0] if tokens[0] == "HOURMIG_G2IXY" else (tokens[1] if len(tokens) > 1 else "")
        if tag == "IMG":
            if len(tokens) != 4 or tokens[2] != str(len(names)):
                raise cursor.error(f"expected 'HOURMIG IMG {len(names)} NAME', found {line!r}")
            if tokens[3] in names:  # one image measured twice would count its measurement twice
                raise cursor.error(f"image {tokens[3]!r} is listed twice (as image {names.index(tokens[3])} and {len(names)})")
            names.append(tokens[3])
        elif tag in ("IPXY", "GPHI", "GPMD", "GPLO"):
            if not names:
                raise cursor.error(f"{tag} before any IMG line")
            current = len(names) - 1
            if tag in rays.get(current, {}) or (tag == "IPXY" and current in measurements):
                raise cursor.error(f"image {current} has a second {tag} line (the last would silently win)")
            if tag == "IPXY":
                measurements[current] = cursor.numbers(tokens[2:], 2, tag)
            else:
                rays.setdefault(current, {})[tag] = cursor.numbers(tokens[2:], 3, tag)
        elif tag in ("NIMG", "G0", "FINAL", "COV", "REFVAR") and tag in once:
            raise cursor.error(f"a second HOURMIG {tag} line (first on line {once[tag]})")
        elif tag == "NIMG":
            once[tag] = cursor.pos
            declared = int(cursor.numbers(tokens[2:], 1, tag)[0])
        elif tag == "G0":
            once[tag] = cursor.pos
            start = cursor.numbers(tokens[2:], 3, tag)
        elif tag == "HOURMIG_G2IXY":
            if declared is None:
                raise cursor.error("an evaluation block before the NIMG line")
            index, evaluation = _read_block(cursor, tokens, len(names), measurements)
            if index in passes[-1]:
                raise cursor.error(f"image {index} evaluated twice in one pass")
            passes[-1][index] = evaluation
        elif tag == "iter":
            if len(tokens) != 7 or tokens[3] != "delta":
                raise cursor.error(f"malformed iteration line {line!r}")
            corrections.append(cursor.numbers(tokens[4:], 3, "iter delta"))
            passes.append({})
        elif tag == "FINAL":
            once[tag] = cursor.pos
            final["point"] = cursor.numbers(tokens[2:], 3, tag)
        elif tag == "COV":
            once[tag] = cursor.pos
            xx, xy, xz, yy, yz, zz = cursor.numbers(tokens[2:], 6, tag)
            final["covariance"] = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        elif tag == "REFVAR":
            once[tag] = cursor.pos
            final["reference_variance"] = float(cursor.numbers(tokens[2:], 1, tag)[0])

    if not names:
        raise FileFormatError("no 'HOURMIG IMG' lines: not a projector log", path)
    for i, name in enumerate(names):
        if i not in measurements:
            raise FileFormatError(f"image {i} ({name}) has no IPXY measurement", path)
        if set(rays.get(i, {})) != {"GPHI", "GPMD", "GPLO"}:
            raise FileFormatError(f"image {i} ({name}) lacks one of GPHI, GPMD, GPLO", path)
    if declared is not None and declared != len(names):
        raise FileFormatError(f"NIMG says {declared} images, the log lists {len(names)}", path)
    if start is None:
        raise FileFormatError("no 'HOURMIG G0' starting point", path)
    complete = [p for p in passes if p]
    if not complete:
        raise FileFormatError("no evaluation blocks (HOURMIG_G2IXY)", path)
    for k, evaluated in enumerate(complete):
        if len(evaluated) != len(names):
            missing = sorted(set(range(len(names))) - set(evaluated))[:5]
            raise FileFormatError(f"pass {k} evaluates {len(evaluated)} of {len(names)} images (missing {missing})", path)
    solution = None
    if final:
        if set(final) != {"point", "covariance", "reference_variance"}:
            raise FileFormatError("a result needs all of FINAL, COV and REFVAR", path)
        solution = LoggedSolution(final["point"], final["covariance"], final["reference_variance"])  # type: ignore[arg-type]

    images = tuple(
        LoggedImage(
            index=i,
            name=name,
            measurement=measurements[i],
            ray=np.array([rays[i]["GPHI"], rays[i]["GPMD"], rays[i]["GPLO"]]),
            evaluations=tuple(p[i] for p in complete),
        )
        for i, name in enumerate(names)
    )
    return ProjectorLog(
        images=images,
        start_point=start,
        corrections=np.array(corrections).reshape(-1, 3),
        solution=solution,
        path=str(path),
    )
