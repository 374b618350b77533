"""Ground control point files in the format NASA Ames Stereo Pipeline's ``bundle_adjust`` reads.

One GCP per line, fields separated by spaces or commas, a line starting with ``#`` is a comment
(``#`` elsewhere is part of a field, as in an image path)::

    id lat lon height sigma_x sigma_y sigma_z  image col row sigma_col sigma_row  [image col row ...]

* ``lat``, ``lon`` in degrees, ``height`` in metres above the datum -- here the WGS84 ellipsoid
  (ASP's ``--datum WGS_1984``);
* ``sigma_x sigma_y sigma_z``: standard deviations in metres. ASP applies them to the
  Earth-centred x, y, z (ECEF) by default, and to latitude, longitude and height (in that
  order, metres) with ``--use-lon-lat-height-gcp-error``; :meth:`GroundControlPoint.covariance_enu`
  does either (``sigma_frame="ecef"`` or ``"lat_lon_height"``);
* per image: the image file (matched to the stack by its exact path, or by file name when it
  has no folder, as ASP does; a stem-only match is taken with a warning:
  :func:`gtsam_mig.imagery.stack.gcp_image_lookup`), the column and row (0-based, pixel
  centres: the package's convention and ASP's "starting from 0"), and their standard deviations
  in pixels.

ASP expects integer ids; this reader accepts any token and the writer writes them as given.
Reference: ASP documentation, "Ground control points" (docs/bundle_adjustment.rst, ``bagcp``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gtsam_mig.geometry.control import GroundControlPoint
from gtsam_mig.io.fields import finite_number
from gtsam_mig.plumbing.errors import FileFormatError, InputError


def read_gcp_file(path: str | Path) -> list[GroundControlPoint]:
    """Read an ASP GCP file (module docstring).

    Raises
    ------
    FileFormatError
        A line with fewer than 7 fields or a partial image group, a non-numeric or non-finite
        number, a non-positive sigma, a latitude outside [-90, 90] or a longitude outside
        [-180, 180], a repeated id; the message names the file and line.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"cannot read the GCP file: {exc}", path) from exc
    gcps: list[GroundControlPoint] = []
    seen: dict[str, int] = {}
    for number, raw in enumerate(lines, 1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f for f in re.split(r"[\s,]+", text) if f]
        if len(fields) < 7 or (len(fields) - 7) % 5:
            raise FileFormatError(
                f"{len(fields)} fields: need id lat lon height sigma_x sigma_y sigma_z, then groups of "
                "image col row sigma_col sigma_row", path, number)
        gcp_id = fields[0]
        if gcp_id in seen:
            raise FileFormatError(f"GCP id {gcp_id!r} repeated (first on line {seen[gcp_id]})", path, number)
        seen[gcp_id] = number
        lat, lon, height = (finite_number(fields[k], name, path, number) for k, name in ((1, "latitude"), (2, "longitude"), (3, "height")))
        if abs(lat) > 90:
            raise FileFormatError(f"latitude {lat} is outside [-90, 90] (the order is id lat lon height)", path, number)
        if abs(lon) > 180:
            raise FileFormatError(f"longitude {lon} is outside [-180, 180] (the order is id lat lon height)", path, number)
        sigmas = np.array([finite_number(f, "ground sigma", path, number) for f in fields[4:7]])
        groups = [fields[k:k + 5] for k in range(7, len(fields), 5)]
        pixels = np.array([[finite_number(g[1], "column", path, number), finite_number(g[2], "row", path, number)] for g in groups]).reshape(-1, 2)
        pixel_sigmas = np.array([[finite_number(g[3], "column sigma", path, number), finite_number(g[4], "row sigma", path, number)] for g in groups]).reshape(-1, 2)
        if np.any(sigmas <= 0) or np.any(pixel_sigmas <= 0):
            raise FileFormatError(f"GCP {gcp_id!r}: sigmas must be positive", path, number)
        gcps.append(GroundControlPoint(gcp_id, lat, lon, height, sigmas, tuple(g[0] for g in groups), pixels, pixel_sigmas))
    if not gcps:
        raise FileFormatError("the file holds no ground control points", path)
    return gcps


def read_gcp_files(paths: Sequence[str | Path]) -> list[GroundControlPoint]:
    """The GCPs of several files (``--gcp`` repeated), an id in two files refused.

    Raises
    ------
    FileFormatError
        As :func:`read_gcp_file`; a GCP id of an earlier file repeated (both files named).
    """
    gcps: list[GroundControlPoint] = []
    first: dict[str, Path] = {}
    for path in map(Path, paths):
        for gcp in read_gcp_file(path):
            if gcp.gcp_id in first:
                raise FileFormatError(f"GCP id {gcp.gcp_id!r} is also in {first[gcp.gcp_id]}: ids must be unique across "
                                      "files", path)
            first[gcp.gcp_id] = path
            gcps.append(gcp)
    return gcps


def write_gcp_file(path: str | Path, gcps: Sequence[GroundControlPoint]) -> Path:
    """Write GCPs in the ASP format (one line each; numbers with full precision)."""
    path = Path(path)
    lines = ["# id lat lon height sigma_x sigma_y sigma_z [image col row sigma_col sigma_row]... (ASP bundle_adjust; WGS84)"]
    for g in gcps:
        if re.search(r"[\s,]", g.gcp_id) or g.gcp_id.startswith("#") or not g.gcp_id:
            raise InputError(f"GCP id {g.gcp_id!r} holds a separator, is empty or starts with '#' (a comment line)")
        fields = [g.gcp_id, repr(float(g.lat)), repr(float(g.lon)), repr(float(g.height)), *(repr(float(s)) for s in g.sigmas)]
        for name, pixel, sigma in zip(g.images, g.pixels, g.pixel_sigmas):
            if re.search(r"[\s,]", name):
                raise InputError(f"image name {name!r} holds a separator")
            fields += [name, repr(float(pixel[0])), repr(float(pixel[1])), repr(float(sigma[0])), repr(float(sigma[1]))]
        lines.append(" ".join(fields))
    try:
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"cannot write the GCP file: {exc}", path) from exc
    return path
