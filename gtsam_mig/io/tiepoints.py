"""The gtsam-mig tie-point file: image measurements of ground points across a stack of images.

A CSV file with a header row; ``#`` starts a comment line::

    # gtsam-mig tie points v1
    point_id,image_id,col,row,sigma_col,sigma_row
    t0001,img_01,512.25,300.75,0.3,0.3
    t0001,img_02,498.10,301.02,0.3,0.3

* ``col``, ``row``: the measurement in pixels, ``col`` = sample (x, across the image), ``row`` =
  line (y, down); **0-based with (0, 0) the centre of the first pixel** (GDAL's RPC convention
  and the package's; DIMAP's 1-based pixels are shifted when read). These are the sensor models'
  measurement order, ``[sample, line]``.
* ``sigma_col``, ``sigma_row``: optional columns (both or neither), the measurement's standard
  deviations in pixels; a row may leave them empty to use the caller's default.
* ``image_id`` names an image of the stack by the id the caller gives it (the CLI uses the file
  name without its extension); ``point_id`` is any string.

A (point, image) pair may appear once. Points seen in one image only are kept (the estimators
decide what to do with them) and counted in :attr:`TiePoints.views`.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.plumbing.errors import FileFormatError

HEADER = ("point_id", "image_id", "col", "row")
SIGMA_COLUMNS = ("sigma_col", "sigma_row")
MAGIC = "# gtsam-mig tie points v1"


def read_tiepoints(path: str | Path) -> TiePoints:
    """Read a tie-point file (module docstring).

    Raises
    ------
    FileFormatError
        Missing columns or a column named twice, a non-numeric or non-finite pixel, a
        non-positive sigma, a duplicated (point, image) pair; the message names the file and line.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"cannot read the tie-point file: {exc}", path) from exc
    numbered = [(k + 1, line) for k, line in enumerate(lines) if line.strip() and not line.lstrip().startswith("#")]
    if not numbered:
        raise FileFormatError("no header row and no tie points", path)
    header_line, header = numbered[0]
    columns = [c.strip() for c in next(csv.reader([header]))]
    missing = [c for c in HEADER if c not in columns]
    if missing:
        raise FileFormatError(f"the header lacks column(s) {', '.join(missing)} (need {','.join(HEADER)})", path, header_line)
    twice = sorted({c for c in columns if c and columns.count(c) > 1})
    if twice:
        raise FileFormatError(f"the header names column(s) {', '.join(twice)} more than once", path, header_line)
    has_sigma = [c in columns for c in SIGMA_COLUMNS]
    if any(has_sigma) and not all(has_sigma):
        raise FileFormatError("give both sigma_col and sigma_row, or neither", path, header_line)
    at = {c: columns.index(c) for c in columns}
    point_ids, image_ids, pixels, sigmas = [], [], [], []
    seen: dict[tuple[str, str], int] = {}
    for number, line in numbered[1:]:
        fields = [f.strip() for f in next(csv.reader([line]))]
        if len(fields) != len(columns):
            raise FileFormatError(f"{len(fields)} fields where the header has {len(columns)}", path, number)
        point, image = fields[at["point_id"]], fields[at["image_id"]]
        if not point or not image:
            raise FileFormatError("empty point_id or image_id", path, number)
        if (point, image) in seen:
            raise FileFormatError(f"point {point!r} is measured again in image {image!r} (first on line {seen[point, image]})", path, number)
        seen[point, image] = number
        try:
            pixel = [float(fields[at["col"]]), float(fields[at["row"]])]
            sigma = [float(fields[at[c]]) if fields[at[c]] else np.nan for c in SIGMA_COLUMNS] if all(has_sigma) else [np.nan, np.nan]
        except ValueError as exc:
            raise FileFormatError(f"not a number: {exc}", path, number) from exc
        if not np.all(np.isfinite(pixel)):
            raise FileFormatError(f"pixel ({fields[at['col']]}, {fields[at['row']]}) is not finite", path, number)
        if any(not np.isnan(s) and not (np.isfinite(s) and s > 0) for s in sigma):
            raise FileFormatError(f"sigmas must be positive pixels, got {sigma}", path, number)
        point_ids.append(point)
        image_ids.append(image)
        pixels.append(pixel)
        sigmas.append(sigma)
    if not point_ids:
        raise FileFormatError("the file holds no tie points", path)
    return TiePoints.from_rows(point_ids, image_ids, pixels, sigmas)


def write_tiepoints(path: str | Path, ties: TiePoints, comment: str | None = None) -> Path:
    """Write `ties` in the tie-point format (sigma columns only where some are known); a row whose
    point id starts with ``#`` is quoted, so that it is not read as a comment."""
    path = Path(path)
    with_sigma = not np.all(np.isnan(ties.sigmas))
    try:
        with path.open("w", newline="", encoding="utf-8") as out:
            out.write(MAGIC + "\n")
            for line in (comment or "").splitlines():
                out.write(f"# {line}\n")
            writer = csv.writer(out, lineterminator="\n")
            quoted = csv.writer(out, lineterminator="\n", quoting=csv.QUOTE_ALL)
            writer.writerow(HEADER + (SIGMA_COLUMNS if with_sigma else ()))
            for k in range(ties.n_measurements):
                row = [ties.point_ids[ties.point_index[k]], ties.image_ids[ties.image_index[k]],
                       repr(float(ties.pixels[k, 0])), repr(float(ties.pixels[k, 1]))]
                if with_sigma:
                    row += ["" if np.isnan(s) else repr(float(s)) for s in ties.sigmas[k]]
                (quoted if row[0].lstrip().startswith("#") else writer).writerow(row)
    except OSError as exc:
        raise FileFormatError(f"cannot write the tie-point file: {exc}", path) from exc
    return path
