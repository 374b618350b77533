"""Batch geopositioning results as files: CSV, NumPy ``.npz`` or Parquet (chosen by suffix).

One row per ground point (CSV, Parquet) with the columns of :func:`point_table`:

* ``point_id``, ``status`` ("ok" or the error class), ``message`` (the error, empty when ok);
* ``x, y, z``: the point in the result CRS (named in the ``crs`` column: an EPSG code such as
  EPSG:4979 for longitude, latitude in degrees and ellipsoidal height);
* ``lon, lat, h``: geodetic on the result CRS's body (longitude east, degrees, m above its
  ellipsoid: WGS84 on Earth, e.g. Mars (2015) for a Mars CRS; the package's one order);
* ``sigma_e, sigma_n, sigma_u`` (m) and the six distinct entries of the ENU covariance
  ``cov_ee, cov_en, cov_eu, cov_nn, cov_nu, cov_uu`` (m^2);
* ``ce90, ce90_circular, le90`` (m), ``reference_variance``, its ``dof`` and ``p_value``;
* ``n_images, iterations, converged``; ``worst_image`` (the image id of the largest
  data-snooping statistic), ``worst_p_value``, ``identifiable`` and ``suspect`` (worst p-value
  below the test level);
* with the reliability given (:func:`~gtsam_mig.estimation.reliability.batch_reliability`):
  ``max_undetectable_shift_m`` (the largest shift a blunder below its images' MDB can cause;
  empty where some direction is untestable) and ``testable`` (false for a point seen twice).

The ``.npz`` holds the full structured arrays (``points``, ``observations``, with every 3x3
covariance) plus ``point_ids``, ``image_ids``, ``crs`` and ``messages``.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from gtsam_mig.geodesy.frames import crs_label
from gtsam_mig.plumbing.errors import FileFormatError, MigError

SUFFIXES = (".csv", ".npz", ".parquet")


def point_table(result: Any, reliability: Any = None) -> dict[str, np.ndarray]:
    """The per-point columns (module docstring) of a :class:`~gtsam_mig.estimation.batch.BatchResult`,
    with the reliability columns when `reliability` (a ``BatchReliability``) is given."""
    p = result.points
    n = len(p)
    cov = p["covariance_enu"]
    worst = p["worst_observation"]
    images = np.array(result.image_ids + [""], dtype=object)
    worst_image = images[np.where(worst >= 0, result.observations["image"][np.maximum(worst, 0)], len(result.image_ids))] if n else np.array([], dtype=object)
    messages = np.array([result.errors.get(k, "") for k in range(n)], dtype=object)
    columns: dict[str, np.ndarray] = {
        "point_id": np.array(result.point_ids, dtype=object),
        "status": p["status"].astype(object),
        "crs": np.full(n, crs_label(result.crs), dtype=object),
        "x": p["point"][:, 0], "y": p["point"][:, 1], "z": p["point"][:, 2],
        "lon": p["point_geodetic"][:, 0], "lat": p["point_geodetic"][:, 1], "h": p["point_geodetic"][:, 2],
        "sigma_e": p["sigmas_enu"][:, 0], "sigma_n": p["sigmas_enu"][:, 1], "sigma_u": p["sigmas_enu"][:, 2],
        "cov_ee": cov[:, 0, 0], "cov_en": cov[:, 0, 1], "cov_eu": cov[:, 0, 2],
        "cov_nn": cov[:, 1, 1], "cov_nu": cov[:, 1, 2], "cov_uu": cov[:, 2, 2],
        "ce90": p["ce90"], "ce90_circular": p["ce90_circular"], "le90": p["le90"],
        "reference_variance": p["reference_variance"], "dof": p["dof"], "p_value": p["reference_variance_p_value"],
        "n_images": p["n_images"], "iterations": p["iterations"], "converged": p["converged"],
        "worst_image": worst_image, "worst_p_value": p["worst_p_value"], "identifiable": p["identifiable"],
        "suspect": result.suspect,
    }
    if reliability is not None:
        shift = reliability.max_shift
        columns["max_undetectable_shift_m"] = np.where(np.isfinite(shift), shift, np.nan)
        columns["testable"] = reliability.testable
    columns["message"] = messages
    return columns


def write_batch_results(path: str | Path, result: Any, reliability: Any = None) -> Path:
    """Write `result` as CSV, ``.npz`` or Parquet, by the suffix of `path` (with `reliability`,
    a ``BatchReliability``, its columns too; the ``.npz`` then adds ``max_undetectable_shift``,
    ``testable`` and the rows' ``mdb``).

    Raises
    ------
    FileFormatError
        An unknown suffix, or the file cannot be written.
    MigError
        Parquet without pyarrow installed.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise FileFormatError(f"unknown result format {path.suffix!r}: use one of {', '.join(SUFFIXES)}", path)
    try:
        if suffix == ".npz":
            np.savez_compressed(
                path, points=result.points, observations=result.observations,
                point_ids=np.array(result.point_ids), image_ids=np.array(result.image_ids),
                crs=np.array(crs_label(result.crs)),
                messages=np.array([result.errors.get(k, "") for k in range(len(result.points))]),
                **({} if reliability is None else {"max_undetectable_shift": reliability.max_shift,
                                                   "testable": reliability.testable, "mdb": reliability.rows.mdb}),
            )
            return path
        columns = point_table(result, reliability)
        if suffix == ".parquet":
            try:
                import pyarrow as pa
                import pyarrow.parquet as pq
            except ImportError as exc:
                raise MigError("writing Parquet needs pyarrow: pip install pyarrow (or write .csv / .npz)") from exc
            pq.write_table(pa.table({k: list(v) if v.dtype == object else v for k, v in columns.items()}), path)
            return path
        with path.open("w", newline="", encoding="utf-8") as out:
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(columns)
            for row in zip(*(_text(v) for v in columns.values())):
                writer.writerow(row)
    except OSError as exc:
        raise FileFormatError(f"cannot write the results: {exc}", path) from exc
    return path


def _text(values: np.ndarray) -> list[str]:
    """CSV text of a column: repr of floats (round-trips), empty for NaN."""
    if values.dtype.kind == "f":
        return ["" if np.isnan(v) else repr(float(v)) for v in values]
    if values.dtype.kind == "b":
        return ["true" if v else "false" for v in values]
    return [str(v) for v in values]


def read_batch_npz(path: str | Path) -> dict[str, Any]:
    """The arrays of a ``.npz`` written by :func:`write_batch_results`."""
    try:
        with np.load(Path(path), allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"cannot read the batch results: {exc}", path) from exc
