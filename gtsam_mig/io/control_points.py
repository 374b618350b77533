"""The gtsam-mig control-point file of one Landsat MSS scene, and the filter's results out.

A CSV file with a header row; ``#`` starts a comment line, and two comment lines carry
``key=value`` metadata::

    # gtsam-mig control points v1
    # scene: lsat=5 path=44 row=34
    # image: pixel_size=57 centre_line=1491.5 centre_sample=1623.5
    id,x,y,lat,lon,height,sigma_x,sigma_y
    CP01,-40123.5,22012.0,37.70612,-122.40110,120.0,20,24

Columns:

* ``id`` -- any non-empty string, unique in the file.
* Where the systematically corrected image shows the point, **either** ``x,y``: local SOM
  metres of the scene (x = X1 cross-track, positive to the right of the motion; y = X2 along the
  motion; origin the scene centre, :class:`~gtsam_mig.landsat.som.SceneFrame`), **or**
  ``line,sample``: 0-based pixel centres of that image, with the ``# image:`` line giving the
  pixel size (m) and the pixel of the scene centre. Lines follow the flight (y = (line -
  centre_line) x pixel_size); the MSS scans west to east, so on the descending daytime pass
  samples run to the *left* of the motion (x = -(sample - centre_sample) x pixel_size).
* ``lat,lon`` -- the reference (map) position, degrees (WGS84).
* ``height`` -- optional: its ellipsoidal height (m); empty: the filter's DEM or 0.
* ``sigma`` (both axes) or ``sigma_x,sigma_y`` -- optional: measurement sigmas (m); empty: the
  filter's.

``# scene:`` names the WRS-2 scene (Landsat 4 or 5, path, row) the CLI needs; a caller may give
it instead. Every problem raises :class:`~gtsam_mig.plumbing.errors.FileFormatError` naming file and
line.

Out: :func:`write_residuals` (CSV, one row per control point, rejected ones included) and
:func:`filter_document` / :func:`write_document` (the JSON of ``gtsam-mig landsat-filter --json``).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.io.fields import finite_number
from gtsam_mig.plumbing.errors import FileFormatError, InputError

if TYPE_CHECKING:  # the landsat package imports nothing from here; keep the import one-way at run time
    from gtsam_mig.landsat.filter import ControlPoint, FilterSolution, OutlierResult
    from gtsam_mig.landsat.report import SceneReport
    from gtsam_mig.landsat.som import SceneFrame

MAGIC = "# gtsam-mig control points v1"
REQUIRED = ("id", "lat", "lon")
POSITION = {"xy": ("x", "y"), "pixel": ("line", "sample")}
OPTIONAL = ("height", "sigma", "sigma_x", "sigma_y")
METADATA = {"scene": ("lsat", "path", "row"), "image": ("pixel_size", "centre_line", "centre_sample")}


@dataclass(frozen=True)
class ImageGrid:
    """The pixel grid of a systematically corrected image in local SOM metres (module docstring)."""

    pixel_size: float
    centre_line: float
    centre_sample: float

    def to_local(self, line: NDArray[np.float64], sample: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.column_stack([-(sample - self.centre_sample), line - self.centre_line]) * self.pixel_size

    def to_pixel(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """(line, sample) of local points."""
        return np.column_stack([self.centre_line + xy[:, 1] / self.pixel_size, self.centre_sample - xy[:, 0] / self.pixel_size])


@dataclass(frozen=True)
class ControlPointTable:
    """The records of a control-point file.

    Attributes
    ----------
    ids : list of str
    image_xy : (N, 2)
        Where the image shows each point, local SOM metres.
    lonlat : (N, 2)
        Reference longitude, latitude (degrees).
    heights : (N,)
        Ellipsoidal heights (m), NaN where none is given.
    sigmas : (N, 2)
        (sigma_x, sigma_y) in metres, NaN where none is given.
    scene : dict or None
        ``lsat``, ``path``, ``row`` from the ``# scene:`` line.
    image : ImageGrid or None
    path : str
        The file read ("" if built in memory).
    lines : tuple of int
        Each record's line in it (empty if built in memory).
    """

    ids: list[str]
    image_xy: NDArray[np.float64]
    lonlat: NDArray[np.float64]
    heights: NDArray[np.float64]
    sigmas: NDArray[np.float64]
    scene: dict[str, int] | None = None
    image: ImageGrid | None = None
    path: str = ""
    lines: tuple[int, ...] = ()

    def control_points(self, scene: SceneFrame) -> list[ControlPoint]:
        """:class:`~gtsam_mig.landsat.filter.ControlPoint` s in `scene` (a SceneFrame):
        location = the reference point in local SOM, displacement = image - reference.

        Raises
        ------
        FileFormatError
            A record the filter refuses (e.g. a displacement beyond the scene's), naming the
            control point and, for a table read from a file, its file and line.
        """
        from gtsam_mig.landsat.filter import ControlPoint

        reference = scene.to_local(self.lonlat[:, 0], self.lonlat[:, 1])
        points = []
        for k, (name, loc, xy, h, s) in enumerate(zip(self.ids, reference, self.image_xy, self.heights, self.sigmas)):
            try:
                height, sigmas = None if np.isnan(h) else float(h), None if np.isnan(s).any() else s
                points.append(ControlPoint(loc, xy - loc, name, height, sigmas))
            except InputError as exc:
                raise FileFormatError(str(exc), self.path or None, self.lines[k] if self.lines else None) from exc
        return points


def _metadata(line: str, path: Path, number: int) -> tuple[str, dict[str, str]] | None:
    body = line.lstrip()[1:].strip()
    key, colon, rest = body.partition(":")
    if not colon or key.strip() not in METADATA:
        return None
    pairs: dict[str, str] = {}
    for item in rest.split():
        name, equals, value = item.partition("=")
        if not equals or name not in METADATA[key.strip()]:
            raise FileFormatError(f"# {key.strip()}: expects {', '.join(k + '=' for k in METADATA[key.strip()])}, got {item!r}", path, number)
        pairs[name] = value
    missing = [k for k in METADATA[key.strip()] if k not in pairs]
    if missing:
        raise FileFormatError(f"# {key.strip()}: lacks {', '.join(missing)}", path, number)
    return key.strip(), pairs


def read_control_points(path: str | Path) -> ControlPointTable:
    """Read a control-point file (module docstring).

    Raises
    ------
    FileFormatError
        Unreadable file; missing or contradictory columns; pixel positions without ``# image:``;
        a bad metadata line; a non-numeric, non-finite or out-of-range value; a non-positive
        sigma; a repeated id; no rows. The message names the file and line.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"cannot read the control-point file: {exc}", path) from exc
    meta: dict[str, tuple[dict[str, str], int]] = {}
    numbered = []
    for k, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if line.lstrip().startswith("#"):
            found = _metadata(line, path, k)
            if found:
                meta[found[0]] = (found[1], k)
            continue
        numbered.append((k, line))
    if not numbered:
        raise FileFormatError("no header row and no control points", path)
    header_line, header = numbered[0]
    columns = [c.strip() for c in next(csv.reader([header]))]
    unknown = [c for c in columns if c not in REQUIRED + POSITION["xy"] + POSITION["pixel"] + OPTIONAL]
    if unknown:
        raise FileFormatError(f"unknown column(s) {', '.join(unknown)}", path, header_line)
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise FileFormatError(f"the header lacks column(s) {', '.join(missing)}", path, header_line)
    kinds = [kind for kind, cols in POSITION.items() if all(c in columns for c in cols)]
    partial = [c for cols in POSITION.values() for c in cols if c in columns]
    if len(kinds) != 1 or len(partial) != 2:
        raise FileFormatError("give the image position as x,y (local SOM m) or as line,sample, exactly one of them", path, header_line)
    kind = kinds[0]
    if "sigma" in columns and ("sigma_x" in columns or "sigma_y" in columns):
        raise FileFormatError("give sigma or sigma_x,sigma_y, not both", path, header_line)
    if ("sigma_x" in columns) != ("sigma_y" in columns):
        raise FileFormatError("give both sigma_x and sigma_y, or neither", path, header_line)
    grid = None
    if kind == "pixel":
        if "image" not in meta:
            raise FileFormatError("line,sample positions need a '# image: pixel_size= centre_line= centre_sample=' line", path, header_line)
        values, number = meta["image"]
        try:
            grid = ImageGrid(*(float(values[k]) for k in METADATA["image"]))
        except ValueError as exc:
            raise FileFormatError(f"# image: not a number: {exc}", path, number) from exc
        if not (np.isfinite(grid.pixel_size) and grid.pixel_size > 0 and np.isfinite(grid.centre_line + grid.centre_sample)):
            raise FileFormatError("# image: the pixel size must be positive and the centre finite", path, number)
    scene = None
    if "scene" in meta:
        values, number = meta["scene"]
        try:
            scene = {k: int(values[k]) for k in METADATA["scene"]}
        except ValueError as exc:
            raise FileFormatError(f"# scene: lsat, path and row must be integers: {exc}", path, number) from exc
    at = {c: columns.index(c) for c in columns}
    ids, position, lonlat, heights, sigmas, record_lines = [], [], [], [], [], []
    seen: dict[str, int] = {}
    for number, line in numbered[1:]:
        fields = [f.strip() for f in next(csv.reader([line]))]
        if len(fields) != len(columns):
            raise FileFormatError(f"{len(fields)} fields where the header has {len(columns)}", path, number)
        name = fields[at["id"]]
        if not name:
            raise FileFormatError("empty id", path, number)
        if name in seen:
            raise FileFormatError(f"id {name!r} again (first on line {seen[name]})", path, number)
        seen[name] = number

        def number_in(column: str, optional: bool = False) -> float:
            text = fields[at[column]]
            return np.nan if optional and not text else finite_number(text, f"control point {name!r}: {column}", path, number)

        pos = [number_in(c) for c in POSITION[kind]]
        lat, lon = number_in("lat"), number_in("lon")
        if not (-90 <= lat <= 90 and -180 <= lon <= 360):
            raise FileFormatError(f"control point {name!r}: lat, lon = {lat}, {lon} out of range (degrees)", path, number)
        h = number_in("height", optional=True) if "height" in at else np.nan
        if "sigma" in at:
            s = [number_in("sigma", optional=True)] * 2
        elif "sigma_x" in at:
            s = [number_in("sigma_x", optional=True), number_in("sigma_y", optional=True)]
        else:
            s = [np.nan, np.nan]
        if np.isnan(s).sum() == 1 or any(v <= 0 for v in s if not np.isnan(v)):
            raise FileFormatError(f"control point {name!r}: sigmas must be positive metres, both or neither, got {s}",
                                  path, number)
        ids.append(name)
        record_lines.append(number)
        position.append(pos)
        lonlat.append([lon, lat])
        heights.append(h)
        sigmas.append(s)
    if not ids:
        raise FileFormatError("the file holds no control points", path)
    p = np.array(position)
    xy = p if grid is None else grid.to_local(p[:, 0], p[:, 1])
    return ControlPointTable(ids, xy, np.array(lonlat), np.array(heights), np.array(sigmas), scene, grid, str(path),
                             tuple(record_lines))


def write_control_points(path: str | Path, table: ControlPointTable, comment: str | None = None) -> Path:
    """Write `table` in the control-point format (x,y positions, or line,sample with its grid)."""
    path = Path(path)
    rows = table.image_xy if table.image is None else table.image.to_pixel(table.image_xy)
    try:
        with path.open("w", newline="", encoding="utf-8") as out:
            out.write(MAGIC + "\n")
            for line in (comment or "").splitlines():
                out.write(f"# {line}\n")
            if table.scene:
                out.write("# scene: " + " ".join(f"{k}={table.scene[k]}" for k in METADATA["scene"]) + "\n")
            if table.image:
                out.write("# image: " + " ".join(f"{k}={getattr(table.image, k)!r}" for k in METADATA["image"]) + "\n")
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(("id",) + (POSITION["xy"] if table.image is None else POSITION["pixel"]) + ("lat", "lon", "height", "sigma_x", "sigma_y"))
            for k, name in enumerate(table.ids):
                writer.writerow([name, repr(float(rows[k, 0])), repr(float(rows[k, 1])), repr(float(table.lonlat[k, 1])),
                                 repr(float(table.lonlat[k, 0]))]
                                + ["" if np.isnan(v) else repr(float(v)) for v in (table.heights[k], *table.sigmas[k])])
    except OSError as exc:
        raise FileFormatError(f"cannot write the control-point file: {exc}", path) from exc
    return path


RESIDUAL_COLUMNS = ("id", "x", "y", "height", "dx", "dy", "relief_x", "relief_y", "residual_x", "residual_y",
                    "statistic", "p_value", "redundancy", "inlier")


def write_residuals(path: str | Path, result: OutlierResult | FilterSolution) -> Path:
    """One CSV row per control point of an :class:`~gtsam_mig.landsat.filter.OutlierResult` (or a
    FilterSolution): reference position (local SOM m), height, measured displacement, relief,
    residual against the final fit, the outlier statistic (in-fit for inliers, withheld for the
    rejected), p-value, redundancy number, inlier flag."""
    from gtsam_mig.landsat.filter import FilterSolution

    if isinstance(result, FilterSolution):
        design, names, residuals = result.design, result.point_names, result.residuals
        statistics, inlier = result.statistics(), np.ones(len(names), dtype=bool)
    else:
        design, names, residuals = result.design, result.point_names, result.residuals
        statistics, inlier = result.report.statistics, result.report.inlier
    path = Path(path)
    try:
        with path.open("w", newline="", encoding="utf-8") as out:
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(RESIDUAL_COLUMNS)
            for k, name in enumerate(names):
                displacement = design.observed[k] + design.relief[k]
                writer.writerow([name, *(f"{v:.3f}" for v in design.locations[k]), f"{design.heights[k]:.2f}",
                                 *(f"{v:.3f}" for v in displacement), *(f"{v:.3f}" for v in design.relief[k]),
                                 *(f"{v:.3f}" for v in residuals[k]), f"{statistics.statistic[k]:.4f}",
                                 f"{statistics.p_value[k]:.6g}", f"{statistics.redundancy[k]:.4f}", int(inlier[k])])
    except OSError as exc:
        raise FileFormatError(f"cannot write the residual file: {exc}", path) from exc
    return path


def filter_document(result: OutlierResult | FilterSolution, report: SceneReport | None = None) -> dict:
    """The JSON document of one filter run: the solution, its global test and selection, the
    outlier report with every point's residual, and the scene report if given."""
    from gtsam_mig.landsat.filter import FilterSolution

    solution = result if isinstance(result, FilterSolution) else result.solution
    out = {"solution": solution.to_dict()}
    if not isinstance(result, FilterSolution):
        out["outliers"] = result.report.to_dict() | {
            "threshold": result.threshold,
            "rejected_ids": [result.point_names[i] for i in result.report.rejected_indices],
            "points": [{"id": name, "residual": r.tolist()} for name, r in zip(result.point_names, result.residuals)],
        }
    if report is not None:
        out["scene_report"] = report.to_dict()
    return out


def write_document(path: str | Path, document: dict) -> Path:
    path = Path(path)
    try:
        path.write_text(json.dumps(document, indent=2, default=float) + "\n", encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"cannot write the JSON document: {exc}", path) from exc
    return path
