"""Report files of a bundle adjustment: per-image and per-point CSV, GeoJSON error ellipses.

* per-image CSV: observations, inliers, mean and RMS residual (col, row; px) before and after,
  the estimated bias (px) with its standard deviations and correlation;
* per-point CSV: ``point_id, kind, lon, lat, height, sigma_e, sigma_n, sigma_u, ce90, le90,
  n_views, residual_rms_px, inlier`` (+ ``dem_dh`` with a DEM; + the reliability columns
  ``mdb_max_px, max_undetectable_shift_m, testable`` where the caller has them: the largest
  minimal detectable bias of the point's observations, the largest shift a blunder below it
  can cause, and 0 when some direction of the point cannot be tested by any residual -- both
  figures then empty); longitude east and geodetic latitude on the frame's body, heights above
  its ellipsoid (m), sigmas and CE90/LE90 in metres;
* GeoJSON (RFC 7946, WGS84 lon/lat, on Earth): for every point a ``Point`` feature with the CSV's fields
  and (when it has a covariance) a ``Polygon`` feature tracing its 90% horizontal error ellipse -- the contour
  x' C^-1 x = chi^2_2(0.90) = -2 ln 0.1 of the East/North covariance (an ellipse holding 90% of
  the probability; CE90 is the radius of the *circle* that does);
* per-GCP CSV: ground offsets (adjusted - surveyed, E N U m), CE90/LE90, image residuals.

RFC 7946 allows only WGS84 longitude/latitude. On another body (a Mars frame) the GeoJSON's
coordinates are the body's longitude east, geodetic latitude and ellipsoidal height, and the file
names that CRS in a top-level ``crs`` member, the GeoJSON 2008 convention GDAL/OGR still reads:
``{"type": "name", "properties": {"name": <the CRS's WKT2>}}``. Such a file is not RFC 7946
GeoJSON; tools that assume WGS84 would misplace it on Earth, which is why the member is there.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.geodesy.bodies import Body
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.plumbing.errors import FileFormatError

#: sqrt(chi^2_2(0.90)): the 90% ellipse's semi-axes per standard deviation along them.
ELLIPSE90_SCALE = float(np.sqrt(-2.0 * np.log(0.1)))


def ellipse90(frame: LocalFrame, enu: NDArray[np.float64], covariance_en: NDArray[np.float64], vertices: int = 36) -> NDArray[np.float64]:
    """(vertices + 1, 2) lon/lat ring (on the frame's body) of the 90% ellipse of `covariance_en`
    about `enu` (closed)."""
    values, vectors = np.linalg.eigh(0.5 * (covariance_en + covariance_en.T))
    if np.linalg.det(vectors) < 0:  # a rotation, so the ring runs counter-clockwise (RFC 7946)
        vectors[:, 1] *= -1
    angle = np.linspace(0.0, 2 * np.pi, vertices + 1)
    unit = np.column_stack([np.cos(angle), np.sin(angle)]) * (ELLIPSE90_SCALE * np.sqrt(np.maximum(values, 0.0)))
    offsets = unit @ vectors.T
    ring = np.column_stack([enu[0] + offsets[:, 0], enu[1] + offsets[:, 1], np.full(len(angle), enu[2])])
    lonlat = frame.to_crs(ring, frame.body.geodetic)[:, :2]
    lonlat[-1] = lonlat[0]
    return lonlat


def geojson_crs_member(body: Body) -> dict[str, object]:
    """The GeoJSON 2008 ``crs`` member naming `body`'s geodetic CRS by its WKT2 (module docstring)."""
    return {"type": "name", "properties": {"name": body.geodetic.to_wkt()}}


def _open(path: Path):
    try:
        return path.open("w", newline="", encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"cannot write the report: {exc}", path) from exc


def write_csv(path: str | Path, header: Sequence[str], rows: Sequence[Sequence[object]]) -> Path:
    """A CSV with a header row (floats with full precision)."""
    path = Path(path)
    with _open(path) as out:
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(header)
        for row in rows:
            writer.writerow(["" if isinstance(v, float) and np.isnan(v) else (repr(float(v)) if isinstance(v, float) else v) for v in row])
    return path


POINT_HEADER = ("point_id", "kind", "lon", "lat", "height", "sigma_e", "sigma_n", "sigma_u", "ce90", "le90",
                "n_views", "residual_rms_px", "inlier")


#: The per-point reliability columns (module docstring).
RELIABILITY_HEADER = ("mdb_max_px", "max_undetectable_shift_m", "testable")


def point_rows(ids, kinds, lonlath, covariances, ce90, le90, views, residual_rms, inlier, dem_dh=None,
               reliability=None) -> list[list[object]]:
    """The per-point CSV rows (module docstring); an outlier's residual is left empty (NaN), not 0:
    with its observations rejected it has none. `reliability` is (largest MDB px, largest
    undetectable shift m, testable) per point, infinite figures written empty."""
    sigmas = np.sqrt(np.maximum(np.diagonal(covariances, axis1=1, axis2=2), 0.0))
    rows = []
    for j in range(len(ids)):
        row = [ids[j], kinds[j], float(lonlath[j, 0]), float(lonlath[j, 1]), float(lonlath[j, 2]),
               *(float(s) for s in sigmas[j]), float(ce90[j]), float(le90[j]), int(views[j]),
               float(residual_rms[j]) if inlier[j] else float("nan"), int(bool(inlier[j]))]
        if dem_dh is not None:
            row.append(float(dem_dh[j]))
        if reliability is not None:
            mdb, shift, testable = (r[j] for r in reliability)
            row += [float(mdb) if np.isfinite(mdb) else float("nan"), float(shift) if np.isfinite(shift) else float("nan"),
                    int(bool(testable))]
        rows.append(row)
    return rows


def write_points_geojson(path: str | Path, frame: LocalFrame, enu: NDArray[np.float64], header: Sequence[str],
                         rows: Sequence[Sequence[object]], covariances: NDArray[np.float64]) -> Path:
    """Point features (properties: the CSV row, whose lon/lat/height are on the frame's body) and
    their 90% ellipses; off Earth with the body's CRS as a ``crs`` member (module docstring)."""
    path = Path(path)
    features = []
    for j, row in enumerate(rows):
        properties = dict(zip(header, row))
        properties = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in properties.items()}
        lon, lat, height = properties["lon"], properties["lat"], properties["height"]
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat, height]}, "properties": properties})
        if not np.all(np.isfinite(covariances[j][:2, :2])):
            continue  # a point without a covariance (not estimated) has no ellipse
        ring = ellipse90(frame, enu[j], covariances[j][:2, :2])
        features.append({
            "type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring.tolist()]},
            "properties": {"point_id": properties["point_id"], "kind": "ellipse90", "probability": 0.9},
        })
    try:
        collection: dict[str, object] = {"type": "FeatureCollection", "features": features}
        if not frame.body.is_earth:
            collection["crs"] = geojson_crs_member(frame.body)
        path.write_text(json.dumps(collection), encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"cannot write the GeoJSON: {exc}", path) from exc
    return path
