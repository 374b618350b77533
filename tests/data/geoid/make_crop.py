"""Crop the EGM96 15' geoid grid (NOAA GTX) to the box the tests need.

    python tests/data/geoid/make_crop.py /work/shared/data/geoid/egm96_15.gtx

writes ``egm96_15.gtx`` here (the full grid's name, so that PROJ finds it in a data directory):
the posts of latitudes 38..45 N and longitudes 1 W..7 E, unchanged float32 values, covering the
Pleiades triplet (Marseille, 43.26 N 5.44 E) and NGA's EGM96 test point at 38.625473 N 0.0005 W. GTX: a big-endian header (lat0, lon0, dlat, dlon as
float64, rows, cols as int32), then rows of float32 from the southern one up.
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np

BOX = (38.0, 45.0, -1.0, 7.0)  # lat_min, lat_max, lon_min, lon_max (degrees, on posts of the 0.25 deg grid)


def crop(source: Path, target: Path) -> None:
    data = source.read_bytes()
    lat0, lon0, dlat, dlon, rows, cols = struct.unpack(">4d2i", data[:40])
    grid = np.frombuffer(data, ">f4", rows * cols, 40).reshape(rows, cols)
    r0, r1 = (round((lat - lat0) / dlat) for lat in BOX[:2])
    c0, c1 = (round((lon - lon0) / dlon) for lon in BOX[2:])
    part = grid[r0 : r1 + 1, c0 : c1 + 1]
    header = struct.pack(">4d2i", lat0 + r0 * dlat, lon0 + c0 * dlon, dlat, dlon, *part.shape)
    target.write_bytes(header + part.astype(">f4").tobytes())


if __name__ == "__main__":
    crop(Path(sys.argv[1]), Path(__file__).parent / "egm96_15.gtx")
