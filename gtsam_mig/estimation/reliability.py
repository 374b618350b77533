"""Baarda's internal and external reliability: which blunders a fit can find, and what the rest do.

Data snooping (:mod:`gtsam_mig.estimation.snooping`) tests each measurement block with
T_i = v_i' Q_v,i^+ v_i. A bias nabla in block i (covariance C_i, in-fit residual covariance
Q_v,i = C_i - J_i C_x J_i') shifts the residual by Q_v,i C_i^-1 nabla, so T_i becomes a
non-central chi-square with non-centrality

    lambda = nabla' C_i^-1 Q_v,i C_i^-1 nabla = nabla~' Q~_i nabla~,

where nabla~ = L_i^-1 nabla is the bias in sigmas (C_i = L_i L_i') and Q~_i = L_i^-1 Q_v,i L_i^-T
has eigenvalues r_ik in [0, 1], the directional redundancy numbers (their sum is Baarda's
redundancy number r_i; Foerstner 1987 for blocks). The test of level alpha finds a bias with
probability `power` when lambda >= lambda_0(alpha, power, dof); along the eigenvector u_k that
takes |nabla~| = sqrt(lambda_0 / r_k):

* **internal reliability**: the minimal detectable bias (MDB) of block i, the length
  sqrt(lambda_0 / mu_i) of the smallest bias that reaches lambda_0 in the weakest direction
  (mu_i the smallest eigenvalue of C_i^-1 Q_v,i C_i^-1; pixels for an image block), and in
  sigmas sqrt(lambda_0 / min_k r_ik);
* **external reliability**: what an undetected bias does to the estimate. The fit moves by
  Delta x = C_x J_i' C_i^-1 nabla (one Gauss-Newton step of the biased data); over all biases with
  lambda <= lambda_0 the largest shift of a ground point is the largest singular value of
  H_i = G_i L_i^-T U_t diag(sqrt(lambda_0 / r_t)), G_i the point's rows of C_x J_i' (3 x d), U_t
  the testable eigenvectors;
* **untestable directions** (r_k below :data:`~gtsam_mig.estimation.snooping.REDUNDANCY_FLOOR`):
  no test sees a bias there, whatever its size. A tie point seen in two images has one such
  direction per image (along the epipolar line: the height absorbs it), a point seen once has
  no redundancy at all. Their shift is unbounded; reported is the shift per sigma of bias,
  |G_i L_i^-T u_k|, and the point is flagged.

The test dof of a block is the number of its testable directions (as in snooping), so lambda_0
is taken for that dof. Blocks are treated one at a time (the single-blunder hypothesis behind
Baarda's MDB).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, stats

from gtsam_mig.estimation.mig import GeopositionResult
from gtsam_mig.estimation.snooping import DEFAULT_ALPHA, REDUNDANCY_FLOOR, check_alpha
from gtsam_mig.geodesy.bodies import body_of
from gtsam_mig.geodesy.frames import LocalFrames
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.plumbing.errors import InputError, ShapeError

if TYPE_CHECKING:
    from gtsam_mig.estimation.batch import BatchObservations, BatchResult
from gtsam_mig.plumbing.validation import finite_array

#: The probability of detecting a bias of MDB size that is stated unless another is given
#: (Baarda's beta_0 = 0.80, the geodetic convention).
DEFAULT_POWER = 0.80


@cache
def noncentrality(alpha: float = DEFAULT_ALPHA, power: float = DEFAULT_POWER, dof: int = 2) -> float:
    """lambda_0: the non-centrality at which a chi-square(dof) test of level `alpha` rejects with
    probability `power` (Baarda 1968; e.g. 17.07 for alpha 0.001, power 0.80, dof 1).

    Raises
    ------
    InputError
        For alpha or power outside (0, 1), power <= alpha, or dof < 1.
    """
    alpha, power = check_alpha(alpha), check_alpha(power, "power")
    if power <= alpha:
        raise InputError(f"power ({power}) must exceed the test level alpha ({alpha})")
    if int(dof) < 1:
        raise InputError(f"a test needs at least one degree of freedom, got {dof}")
    critical = stats.chi2.isf(alpha, int(dof))

    def shortfall(lam: float) -> float:
        return stats.ncx2.sf(critical, int(dof), lam) - power

    upper = 1.0
    while shortfall(upper) < 0:
        upper *= 2.0
    return float(optimize.brentq(shortfall, 0.0, upper, xtol=1e-12, rtol=1e-12))


@dataclass(frozen=True)
class Reliability:
    """Internal and external reliability of n measurement blocks of dimension d (module docstring).

    Attributes
    ----------
    alpha, power : float
        The test level and the stated detection probability.
    redundancy : (n,)
        r_i = tr(Q~_i), the block's redundancy number (in-fit).
    directional_redundancy : (n, d)
        r_ik, ascending.
    testable_directions : (n,) int
        Directions with r_ik above the floor: the dof of the block's test.
    mdb : (n,)
        The minimal detectable bias in its weakest direction, sqrt(lambda_0 / mu_i) with mu_i the
        smallest eigenvalue of C_i^-1 Q_v,i C_i^-1 (measurement units, px for images); inf when
        a direction is untestable.
    mdb_sigmas : (n,)
        The same in sigmas, sqrt(lambda_0 / min r_k); inf when a direction is untestable.
    shift : (n, 3)
        The largest point shift a bias below the MDB of the block's testable directions can cause
        (the ENU vector at the worst bias; its sign is arbitrary).
    shift_norm, shift_horizontal, shift_vertical : (n,)
        |shift| and the largest horizontal and vertical shift over such biases (each maximised
        on its own, m).
    untestable_shift_per_sigma : (n,)
        |G_i L_i^-T u_k| for the block's untestable directions (m per sigma of bias; 0 when none):
        how far a bias no test can see moves the point.
    """

    alpha: float
    power: float
    redundancy: NDArray[np.float64]
    directional_redundancy: NDArray[np.float64]
    testable_directions: NDArray[np.intp]
    mdb: NDArray[np.float64]
    mdb_sigmas: NDArray[np.float64]
    shift: NDArray[np.float64]
    shift_norm: NDArray[np.float64]
    shift_horizontal: NDArray[np.float64]
    shift_vertical: NDArray[np.float64]
    untestable_shift_per_sigma: NDArray[np.float64]

    @property
    def untestable(self) -> NDArray[np.bool_]:
        """Blocks with a direction no test can check."""
        return self.testable_directions < self.directional_redundancy.shape[1]


def block_reliability(
    measurement_covariances: ArrayLike,
    explained_covariances: ArrayLike,
    point_gains: ArrayLike,
    alpha: float = DEFAULT_ALPHA,
    power: float = DEFAULT_POWER,
) -> Reliability:
    """Reliability of n in-fit blocks (module docstring), vectorised.

    Parameters
    ----------
    measurement_covariances : (n, d, d)
        C_i.
    explained_covariances : (n, d, d)
        J_i C_x J_i', so that Q_v,i = C_i - J_i C_x J_i'.
    point_gains : (n, 3, d)
        G_i: the rows of the ground point block i measures in C_x J_i' (ENU metres per
        measurement unit times its variance), so that a bias nabla moves it by G_i C_i^-1 nabla.
    """
    c = finite_array(measurement_covariances, (None, None, None), "measurement covariances")
    n, d, _ = c.shape
    if c.shape != (n, d, d):
        raise ShapeError(f"measurement covariances must be (n, d, d), got {c.shape}")
    p = finite_array(explained_covariances, (n, d, d), "explained covariances")
    g = finite_array(point_gains, (n, 3, d), "point gains")
    alpha, power = check_alpha(alpha), check_alpha(power, "power")
    lower = np.linalg.cholesky(c)
    inv_lower = np.linalg.inv(lower)
    q_white = inv_lower @ (c - p) @ np.swapaxes(inv_lower, 1, 2)
    r, u = np.linalg.eigh(0.5 * (q_white + np.swapaxes(q_white, 1, 2)))
    r = np.clip(r, 0.0, 1.0)
    testable = r > REDUNDANCY_FLOOR
    dof = testable.sum(axis=1)
    lam = np.array([noncentrality(alpha, power, int(k)) if k else np.nan for k in range(d + 1)])[dof]
    # per direction k: the bias in sigmas along u_k at the MDB, and in measurement units
    sigmas = np.where(testable, np.sqrt(np.where(testable, lam[:, None] / np.where(testable, r, 1.0), 0.0)), np.inf)
    all_testable = dof == d
    # the MDB in measurement units: the smallest eigenvalue mu of C^-1 Q_v C^-1 = L^-T Q~ L^-1 is
    # the weakest direction, |nabla| = sqrt(lambda_0 / mu) (whitened directions are not the
    # extremes in pixels unless C is isotropic)
    mu = np.linalg.eigvalsh(np.swapaxes(inv_lower, 1, 2) @ q_white @ inv_lower)[:, 0]
    mdb = np.where(all_testable, np.sqrt(lam / np.where(all_testable & (mu > 0), mu, 1.0)), np.inf)
    mdb_sigmas = np.where(all_testable, np.sqrt(lam / np.where(all_testable, r[:, 0], 1.0)), np.inf)
    # G L^-T u_k: the point shift per sigma of bias along u_k, (n, 3, d)
    per_sigma = g @ np.swapaxes(inv_lower, 1, 2) @ u
    h = per_sigma * np.where(testable, sigmas, 0.0)[:, None, :]
    shift = np.zeros((n, 3))
    shift_norm = np.zeros(n)
    shift_horizontal = np.zeros(n)
    if n:
        left, singular, _ = np.linalg.svd(h)
        shift_norm = singular[:, 0]
        shift = left[:, :, 0] * singular[:, :1]
        shift_horizontal = np.linalg.svd(h[:, :2, :], compute_uv=False)[:, 0]
    shift_vertical = np.linalg.norm(h[:, 2, :], axis=1)
    untestable_shift = np.max(np.where(~testable, np.linalg.norm(per_sigma, axis=1), 0.0), axis=1, initial=0.0)
    return Reliability(
        alpha=alpha,
        power=power,
        redundancy=r.sum(axis=1),
        directional_redundancy=r,
        testable_directions=dof.astype(np.intp),
        mdb=mdb,
        mdb_sigmas=mdb_sigmas,
        shift=shift,
        shift_norm=shift_norm,
        shift_horizontal=shift_horizontal,
        shift_vertical=shift_vertical,
        untestable_shift_per_sigma=untestable_shift,
    )


@dataclass(frozen=True)
class PointReliability:
    """What the blocks measuring one ground point say about it.

    Attributes
    ----------
    max_shift, max_shift_horizontal, max_shift_vertical : float
        The largest shift (m) a single bias below its block's MDB can cause; inf when some block
        has an untestable direction (the shift there is unbounded).
    worst_block : int
        The block with the largest bounded shift (-1 when the point has no block).
    untestable : bool
        Some block has a direction no test can check: the point's position along it rests on
        the measurements alone (a 2-view point's height, a 1-view point).
    untestable_shift_per_sigma : float
        The largest shift per sigma of an untestable bias (m).
    """

    max_shift: float
    max_shift_horizontal: float
    max_shift_vertical: float
    worst_block: int
    untestable: bool
    untestable_shift_per_sigma: float

    def to_dict(self) -> dict[str, float | int | bool | None]:
        def finite(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        return {
            "max_undetectable_shift_m": finite(self.max_shift),
            "max_undetectable_shift_horizontal_m": finite(self.max_shift_horizontal),
            "max_undetectable_shift_vertical_m": finite(self.max_shift_vertical),
            "worst_block": self.worst_block,
            "untestable": self.untestable,
            "untestable_shift_per_sigma_m": self.untestable_shift_per_sigma,
        }


def point_reliability(
    reliability: Reliability, point_index: ArrayLike, n_points: int, used: ArrayLike | None = None
) -> list[PointReliability]:
    """:class:`PointReliability` of each of `n_points` points from the reliability of the blocks
    measuring them (block b measures point ``point_index[b]``); with `used`, only those blocks
    (the fit's: a block left out of the fit says nothing of the point's reliability)."""
    index = np.asarray(point_index, dtype=np.intp)
    if index.shape != reliability.redundancy.shape:
        raise ShapeError(f"point_index must have shape {reliability.redundancy.shape}, got {index.shape}")
    if index.size and (index.min() < 0 or index.max() >= n_points):
        raise InputError(f"point indices must lie in [0, {n_points})")
    keep = np.ones(index.shape, dtype=bool) if used is None else np.asarray(used, dtype=bool)
    if keep.shape != index.shape:
        raise ShapeError(f"used must have shape {index.shape}, got {keep.shape}")
    blocks = np.flatnonzero(keep)
    index = index[blocks]
    reliability = _subset(reliability, blocks)
    seen = np.bincount(index, minlength=n_points)[:n_points] > 0
    untestable = ~seen | (np.bincount(index, weights=reliability.untestable, minlength=n_points)[:n_points] > 0)

    def largest(values: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.zeros(n_points)
        np.maximum.at(out, index, values)
        return out

    norm = largest(reliability.shift_norm)
    worst = np.full(n_points, -1)
    hit = reliability.shift_norm == norm[index]
    worst[index[hit][::-1]] = blocks[np.flatnonzero(hit)[::-1]]  # the first block reaching the maximum
    horizontal, vertical = largest(reliability.shift_horizontal), largest(reliability.shift_vertical)
    per_sigma = largest(reliability.untestable_shift_per_sigma)
    return [
        PointReliability(
            max_shift=np.inf if untestable[j] else float(norm[j]),
            max_shift_horizontal=np.inf if untestable[j] else float(horizontal[j]),
            max_shift_vertical=np.inf if untestable[j] else float(vertical[j]),
            worst_block=int(worst[j]),
            untestable=bool(untestable[j]),
            untestable_shift_per_sigma=float(per_sigma[j]),
        )
        for j in range(n_points)
    ]


def _subset(reliability: Reliability, blocks: NDArray[np.intp]) -> Reliability:
    """The reliability of the chosen blocks only."""
    values = {f.name: getattr(reliability, f.name) for f in dataclasses.fields(reliability)}
    return Reliability(**{name: v if np.ndim(v) == 0 else v[blocks] for name, v in values.items()})


def mig_reliability(
    observations: ObservationSet, result: GeopositionResult, alpha: float = DEFAULT_ALPHA, power: float = DEFAULT_POWER
) -> tuple[Reliability, PointReliability]:
    """Reliability of each image of a MIG fit and of its point (module docstring).

    The blocks are the images' measurements with C_i = W_i^-1 (eq 7), the explained covariance
    B_i C^g B_i' (eq 6 carried through B_i) and the gain G_i = C^g B_i' (ENU): the images
    `result` was fitted with, in the order of `observations`.
    """
    linearization = observations.linearize(result.frame, np.zeros(3))
    b = linearization.ground_partials
    gain = result.covariance_enu @ np.transpose(b, (0, 2, 1))
    blocks = block_reliability(linearization.image_covariance, b @ gain, gain, alpha, power)
    return blocks, point_reliability(blocks, np.zeros(len(b), dtype=np.intp), 1)[0]


@dataclass(frozen=True)
class BatchReliability:
    """Reliability of a batch geopositioning's rows and points (:func:`batch_reliability`).

    Attributes
    ----------
    rows : Reliability
        Of every row, in input order (untestable, MDB inf, for rows outside their point's final
        fit: rejected by snooping, or of a point that failed).
    max_shift : (N,)
        Per point, the largest shift (m) a blunder below its rows' MDB can cause; inf where some
        direction is untestable (2 images) or the point failed.
    testable : (N,) bool
        Every direction of every row of the point is checked by the others.
    """

    rows: Reliability
    max_shift: NDArray[np.float64]
    testable: NDArray[np.bool_]


def batch_reliability(observations: BatchObservations, result: BatchResult, alpha: float | None = None, power: float = DEFAULT_POWER) -> BatchReliability:
    """Baarda's reliability of every row and point of :func:`~gtsam_mig.estimation.batch.geoposition_many`.

    Each row is linearised once more at its point's solution (one sensor evaluation per row):
    B_i in the ENU frame at the solution, C_i = W_i^-1 = C_m + A C_p A' (eq 7), explained
    B_i C^g B_i' and gain C^g B_i' with the result's C^g (ENU); then :func:`block_reliability`
    and :func:`point_reliability` as for one MIG fit. `alpha` defaults to the result's.
    """
    alpha = result.alpha if alpha is None else alpha
    points, rows_out = result.points, result.observations
    n_rows = len(observations.point_index)
    ok = points["status"] == "ok"
    used = ok[observations.point_index] & ~rows_out["rejected"]
    c = np.tile(np.eye(2), (n_rows, 1, 1))
    explained = c.copy()  # rows outside the fit: Q_v = 0, nothing tested
    gains = np.zeros((n_rows, 3, 2))
    covariance = points["covariance_enu"]
    for i, sensor in enumerate(observations.sensors):
        rows = np.flatnonzero(used & (observations.image_index == i))
        if not len(rows):
            continue
        j = observations.point_index[rows]
        frames = LocalFrames(points["point_ecef"][j], body_of(sensor.crs))
        ground, jacobian = frames.point_and_jacobian(np.zeros((len(rows), 3)), sensor.crs)
        projection = sensor.project(ground)
        b = projection.ground_partials @ jacobian
        a = projection.sensor_partials
        c[rows] = observations.measurement_covariances[rows] + a @ sensor.parameter_covariance @ np.swapaxes(a, 1, 2)
        gains[rows] = covariance[j] @ np.swapaxes(b, 1, 2)
        explained[rows] = b @ gains[rows]
    blocks = block_reliability(c, explained, gains, alpha, power)
    per_point = point_reliability(blocks, observations.point_index, len(points), used)
    max_shift = np.array([p.max_shift for p in per_point])
    testable = np.array([not p.untestable for p in per_point]) & ok
    return BatchReliability(blocks, np.where(ok, max_shift, np.inf), testable)
