"""The output of batch geopositioning: structured numpy arrays, one record per point and per row.

:data:`POINT_DTYPE` holds each point's estimate in three frames with its covariance, CE90/LE90,
reference variance, convergence and worst image; :data:`OBSERVATION_DTYPE` each row's residual
and data-snooping statistic. A :class:`BatchResult` carries both, with the per-point errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS

from gtsam_mig.estimation import snooping
from gtsam_mig.geodesy.frames import crs_label

#: How each point's iteration was started (the ``initial_method`` field), GeopositionResult's names (the
#: batch's own start is "ray intersection"; "hourglass" is geoposition's, kept so the codes stay put).
INITIAL_METHODS = ("", "hourglass", "ray intersection", "given")


POINT_DTYPE = np.dtype([
    ("status", "U24"),                 # "ok", or the MigError class that stopped this point
    ("n_images", "i4"),
    ("point", "f8", (3,)),              # in the result's CRS
    ("point_geodetic", "f8", (3,)),     # longitude, latitude (deg), ellipsoidal height (m)
    ("point_ecef", "f8", (3,)),
    ("covariance", "f8", (3, 3)),       # C^g in the result's CRS units
    ("covariance_enu", "f8", (3, 3)),   # C^g in the ENU frame at the point (m^2)
    ("sigmas_enu", "f8", (3,)),
    ("ce90", "f8"),
    ("ce90_circular", "f8"),
    ("le90", "f8"),
    ("chi_square", "f8"),
    ("dof", "i4"),
    ("reference_variance", "f8"),
    ("reference_variance_p_value", "f8"),
    ("iterations", "i4"),
    ("converged", "?"),
    ("stalled", "?"),                  # no step along the Gauss-Newton direction decreased the error
    ("remaining_correction", "f8"),    # |Delta| (m) of one more Gauss-Newton step at the solution
    ("initial_point", "f8", (3,)),
    ("initial_method", "U16"),
    ("worst_observation", "i8"),       # row (input order) with the largest snooping statistic
    ("worst_statistic", "f8"),
    ("worst_p_value", "f8"),
    ("identifiable", "?"),             # redundancy 2n - 3 > 2: a single blunder can be located
    ("n_rejected", "i4"),              # images removed by data snooping (max_rejections > 0)
])


OBSERVATION_DTYPE = np.dtype([
    ("point", "i8"),
    ("image", "i4"),
    ("residual", "f8", (2,)),                  # x_i - g_i(X), measured minus predicted
    ("standardized_residual", "f8", (2,)),
    ("statistic", "f8"),                       # T_i = v' Q_v^+ v, Q_v = W^-1 - B C^g B'
    ("statistic_dof", "i4"),
    ("p_value", "f8"),
    ("redundancy", "f8"),
    ("rejected", "?"),                         # removed by data snooping; statistics from the fit that removed it
])


@dataclass(frozen=True)
class BatchResult:
    """Geopositions of N ground points with covariances and diagnostics, as structured arrays.

    Attributes
    ----------
    points : (N,) structured array of :data:`POINT_DTYPE`
        Fields of failed points (status other than "ok") are NaN / zero except n_images.
    observations : (M,) structured array of :data:`OBSERVATION_DTYPE`, in input row order
    crs : CRS
        The frame of ``points["point"]`` and ``points["covariance"]``.
    point_ids, image_ids : list of str
    errors : dict
        Point index -> the message of the error that stopped it.
    alpha : float
        The significance level of the blunder tests.
    """

    points: NDArray[np.void]
    observations: NDArray[np.void]
    crs: CRS
    point_ids: list[str]
    image_ids: list[str]
    errors: dict[int, str] = field(default_factory=dict)
    alpha: float = snooping.DEFAULT_ALPHA

    def __len__(self) -> int:
        return len(self.points)

    @property
    def ok(self) -> NDArray[np.bool_]:
        """Points that were geopositioned (converged or not: see the ``converged`` field)."""
        return self.points["status"] == "ok"

    @property
    def suspect(self) -> NDArray[np.bool_]:
        """Points whose worst image fails its data-snooping test at :attr:`alpha` (a blunder is
        likely; when not ``identifiable`` the test cannot say which image)."""
        return self.ok & (self.points["worst_p_value"] < self.alpha)

    def summary(self) -> dict[str, Any]:
        """Counts and medians for reports."""
        ok = self.ok
        statuses, counts = np.unique(self.points["status"], return_counts=True)
        good = self.points[ok]
        return {
            "points": len(self),
            "observations": len(self.observations),
            "status": dict(zip(statuses.tolist(), counts.tolist())),
            "converged": int(np.sum(good["converged"])),
            "suspect": int(np.sum(self.suspect)),
            "median_ce90": float(np.median(good["ce90"])) if len(good) else float("nan"),
            "median_le90": float(np.median(good["le90"])) if len(good) else float("nan"),
            "crs": crs_label(self.crs),
        }


def _raw(array: NDArray[np.void]) -> NDArray[np.void]:
    """A structured array's records as opaque bytes: numpy copies these ~6x faster than the
    same records field by field, which it does for a structured dtype."""
    return array.view(np.dtype((np.void, array.dtype.itemsize)))
