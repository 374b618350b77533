"""Statistical blunder detection (Baarda's data snooping), one implementation for every estimator.

A least-squares fit of measurement blocks y_i (dimension d: an image point, a control point's
displacement) with covariances C_i leaves residuals v_i = y_i - f_i(x_hat). For a block *inside*
the fit the residual covariance is

    Q_v,i = C_i - J_i C_x J_i'                                     (in-fit)

(the fitted value J_i x_hat is correlated with y_i; Levine 1981 eq 17 in its corrected form,
Settergren & Merickel 2017: W_i^-1 - B_i C^g B_i'), and for a block *withheld* from the fit

    Q_v,i = C_i + J_i C_x J_i'                                     (withheld, Levine eq 17)

with J_i C_x J_i' the covariance of the fit's prediction at the block. The test statistic

    T_i = v_i' Q_v,i^+ v_i  ~  chi-square(rank Q_v,i)   when the model holds,

and the block's redundancy number r_i = tr(C_i^-1 Q_v,i) (0: the block is not checked by the
others at all; d: it does not influence the fit); the r_i of the blocks in a fit add up to its
redundancy (degrees of freedom) less what priors absorb.

:func:`snoop` runs the iterative procedure: fit, test every block at level `alpha`, remove the
worst failing block, refit, until no block fails. Two situations make a single blunder
unidentifiable and stop the removal (the global test is still reported):

* total redundancy <= d: every in-fit statistic equals the global chi-square, so all blocks tie;
* a tie at the top (statistics equal to 1e-9): the data cannot say which block is wrong. The
  blocks are still removed deterministically (lowest index first) unless ``refuse_ties`` is set,
  and the tie is recorded in the :class:`Rejection`.

**Separability.** A tie is the extreme of a wider problem: two blocks whose residual spaces share
a direction (always, for two images of a three-image MIG: 2-dimensional spaces in a 3-dimensional
residual space) cannot be told apart by a blunder along it, and with a blunder near it the worst
statistic points at the clean block about as often as at the blunder. With ``separation`` set,
the worst block is removed only when its statistic beats the next block's by at least that
margin: T_i - T_j is twice the log-likelihood ratio of "the blunder is in i" against "it is in j",
so a margin of chi^2_0.99(1) = 6.63 (:data:`SEPARATION_GAP`) asks for odds of ~28:1. Otherwise
the removal stops and both blocks are named in :attr:`SnoopingReport.unresolved`: the fit still
holds one of them, so its covariance is not that of clean data. On the reference testbed with
8-sigma blunders in random directions this leaves 0.54% / 0.07% / 0.04% of the confident choices
wrong at n = 3 / 4 / 5 images (15% / 3.0% / 0.8% without it) and refuses to choose in 50% / 12% /
4.3% of the detected cases (``python benchmarks/separability.py``). The tests are not
independent (the blocks share one fit): alpha is the level of each block's test, not of the whole
procedure, and the separability margin is what keeps the family's wrong attributions rare.

**The global test.** Removal stops when no block fails its own test; small blunders spread over
many blocks can leave the global (reference variance) test failing then. The report says so
(:attr:`SnoopingReport.global_test_passed`, and :attr:`SnoopingReport.stopped` names it) rather
than calling the data clean.

Blocks whose errors correlate (images sharing a pass, :mod:`gtsam_mig.geometry.correlation`):
Q_v,i is then the marginal d x d block of the full residual covariance, which the estimator
passes in as C_i and J_i C_x J_i' (for a withheld block including its correlation with the fitted
ones, :func:`gtsam_mig.estimation.robust.fit_diagnostics`); each T_i keeps its chi-square law,
so `alpha` stays the per-test level, but the tests are dependent: the family-wise rate is
bounded by n alpha (Bonferroni) rather than equal to 1 - (1 - alpha)^n.

The estimators supply a fit callback (:class:`FitDiagnostics` for a mask of blocks); which
estimator does not matter here, so MIG, bundle adjustment and the Landsat filter share it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from gtsam_mig.estimation.accuracy import ReferenceVariance
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import InputError, ShapeError
from gtsam_mig.plumbing.validation import finite_array, finite_number

#: The per-test significance level used unless one is given (1 in 1000 clean blocks rejected).
DEFAULT_ALPHA = 0.001
#: Directions of a block whose share of redundancy (an eigenvalue of C^-1/2 Q_v C^-T/2, in [0, 1])
#: is below this are not tested: a residual there is noise of the fit, not of the block.
REDUNDANCY_FLOOR = 1e-6
#: Relative difference below which two statistics count as tied.
TIE_RTOL = 1e-9
#: The margin by which the worst block's statistic must beat the next one's to be removed
#: (module docstring, "Separability"): chi^2_0.99(1), a likelihood ratio of ~28.
SEPARATION_GAP = 6.634896601021214

T = TypeVar("T")


def check_max_rejections(value: int) -> int:
    """A number of rejections: an integer >= 0, or an InputError (:func:`snoop`, ``geoposition_many``)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InputError(f"max_rejections must be an integer >= 0, got {value!r}")
    return int(value)


def check_alpha(alpha: float, name: str = "alpha") -> float:
    """`alpha` as a float strictly between 0 and 1, or an InputError."""
    value = finite_number(alpha, name, minimum=0.0, strict=True)
    if value >= 1.0:
        raise InputError(f"{name} must be a probability in (0, 1), got {alpha!r}")
    return value


@dataclass(frozen=True)
class BlockStatistics:
    """Per-block test statistics of one fit.

    Attributes
    ----------
    statistic : (n,)
        T_i = v_i' Q_v,i^+ v_i.
    dof : (n,) int
        Rank of Q_v,i used (0: the block cannot be tested).
    p_value : (n,)
        P(chi-square(dof) >= T_i); 1 for untestable blocks.
    redundancy : (n,)
        r_i = tr(C_i^-1 Q_v,i); for withheld blocks this exceeds d.
    in_fit : (n,) bool
        Whether the block was inside the fit (in-fit covariance) or withheld.
    """

    statistic: NDArray[np.float64]
    dof: NDArray[np.intp]
    p_value: NDArray[np.float64]
    redundancy: NDArray[np.float64]
    in_fit: NDArray[np.bool_]

    def failing(self, alpha: float) -> NDArray[np.bool_]:
        """Blocks whose p-value is below `alpha` (untestable blocks never fail)."""
        return (self.dof > 0) & (self.p_value < alpha)


def block_statistics(
    residuals: ArrayLike,
    measurement_covariances: ArrayLike,
    explained_covariances: ArrayLike,
    in_fit: ArrayLike | None = None,
    testable: ArrayLike | None = None,
) -> BlockStatistics:
    """Test statistics of n residual blocks (module docstring).

    Parameters
    ----------
    residuals : (n, d)
        v_i, measured minus fitted.
    measurement_covariances : (n, d, d)
        C_i, positive definite.
    explained_covariances : (n, d, d)
        J_i C_x J_i', the covariance of the fitted value at each block.
    in_fit : (n,) bool, optional
        True (default): the block was in the fit, Q_v = C - J C_x J'; False: withheld, C + J C_x J'.
    testable : (n,) bool, optional
        False marks blocks the fit cannot check at all (e.g. the only view left of a bundle
        adjustment's ground point): dof 0, statistic 0, p-value 1, redundancy 0.
    """
    v = finite_array(residuals, (None, None), "residuals")
    n, d = v.shape
    c = finite_array(measurement_covariances, (n, d, d), "measurement covariances")
    p = finite_array(explained_covariances, (n, d, d), "explained covariances")
    inside = np.ones(n, dtype=bool) if in_fit is None else np.asarray(in_fit, dtype=bool)
    if inside.shape != (n,):
        raise ShapeError(f"in_fit must have shape ({n},), got {inside.shape}")
    closed_form = None
    if d == 2 and compiled.enabled():
        closed_form = _statistics_2x2_compiled(c, p, inside, v)
        closed_form = closed_form[1:] if closed_form[0] else None
    elif d == 2:
        q = c - p if in_fit is None else np.where(inside[:, None, None], c - p, c + p)
        closed_form = _statistics_2x2(c, q, v)
    if closed_form is not None:
        eigenvalues, statistic, trace = closed_form
        keep = eigenvalues > REDUNDANCY_FLOOR
    else:
        q = np.where(inside[:, None, None], c - p, c + p)
        eigenvalues, along, trace = _whitened_spectrum(c, q, v)
        keep = eigenvalues > REDUNDANCY_FLOOR
        safe = np.where(keep, eigenvalues, 1.0)
        statistic = np.sum(np.where(keep, along**2 / safe, 0.0), axis=1)
    checked = None
    if testable is not None:
        checked = np.asarray(testable, dtype=bool)
        if checked.shape != (n,):
            raise ShapeError(f"testable must have shape ({n},), got {checked.shape}")
    return _block_statistics_of(statistic, keep, trace, inside, checked)


def _block_statistics_of(statistic: NDArray[np.float64], keep: NDArray[np.bool_], trace: NDArray[np.float64],
                         inside: NDArray[np.bool_], checked: NDArray[np.bool_] | None) -> BlockStatistics:
    """The :class:`BlockStatistics` of blocks whose whitened Q_v has the eigenvalues above
    :data:`REDUNDANCY_FLOOR` marked in `keep` (n, d) and the trace `trace`; blocks not `checked`
    (None: all are) get dof 0, statistic 0, p-value 1, redundancy 0."""
    dof = keep[:, 0].astype(np.intp) + keep[:, 1] if keep.shape[1] == 2 else keep.sum(axis=1).astype(np.intp)
    redundancy = np.clip(trace, 0.0, None)
    if checked is not None:
        statistic, dof, redundancy = np.where(checked, statistic, 0.0), np.where(checked, dof, 0), np.where(checked, redundancy, 0.0)
    return BlockStatistics(statistic=statistic, dof=dof, p_value=chi_square_sf(statistic, dof), redundancy=redundancy,
                           in_fit=inside)


def _in_fit_statistics_2x2(c11, c21, c22, q11, q12, q21, q22, v1, v2) -> BlockStatistics | None:
    """:func:`block_statistics` of in-fit 2x2 blocks given by their entries (C_i's lower triangle,
    Q_v = C_i - J C_x J' and v_i, arrays (n,) each, or of any shape that broadcasts, C_i's against
    the others': the statistics are then of their flattened blocks) in numpy passes, without the
    input checks; None when some C_i is not positive definite (block_statistics then says why)."""
    whitened = _whitened_2x2_entries(c11, c21, c22, q11, q12, q21, q22, v1, v2)
    closed_form = _statistics_of_whitened(None if whitened is None else tuple(w.reshape(-1) for w in whitened))
    if closed_form is None:
        return None
    eigenvalues, statistic, trace = closed_form
    return _block_statistics_of(statistic, eigenvalues > REDUNDANCY_FLOOR, trace, np.ones(len(statistic), dtype=bool),
                                None)


def chi_square_sf(statistic: NDArray[np.float64], dof: NDArray[np.intp]) -> NDArray[np.float64]:
    """P(chi^2_dof > T) elementwise, 1 where dof is 0: exp(-T/2) for 2 degrees of freedom (an
    image measurement) and erfc(sqrt(T/2)) for 1 in closed form, scipy's chdtrc otherwise (the
    incomplete gamma function costs ~10x the closed forms on a million blocks)."""
    two, one = dof == 2, dof == 1
    if two.all():  # every block tested in both directions (the batch's images): no gathers
        return np.exp(-0.5 * statistic)
    p_value = np.ones(len(statistic))
    p_value[two] = np.exp(-0.5 * statistic[two])
    p_value[one] = special.erfc(np.sqrt(0.5 * statistic[one]))
    other = dof > 2
    p_value[other] = special.chdtrc(dof[other], statistic[other])
    return p_value


def _whitened_spectrum(
    c: NDArray[np.float64], q: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Whiten by C_i = L L': Q~ = L^-1 Q L^-T, whose eigenvalues lie in [0, 1] (in-fit) -- the
    directional redundancies. Returns them (ascending, (n, d)), the whitened residual's
    components on their eigenvectors (n, d) and tr(Q~) (n,)."""
    inv_lower = np.linalg.inv(np.linalg.cholesky(c))
    q_white = inv_lower @ q @ np.swapaxes(inv_lower, 1, 2)
    q_white = 0.5 * (q_white + np.swapaxes(q_white, 1, 2))
    eigenvalues, vectors = np.linalg.eigh(q_white)
    v_white = np.einsum("nij,nj->ni", inv_lower, v)
    return eigenvalues, np.einsum("nji,nj->ni", vectors, v_white), np.trace(q_white, axis1=1, axis2=2)


def _whitened_2x2(
    c: NDArray[np.float64], q: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.float64], ...] | None:
    """Q~ = L^-1 Q L^-T (entries a, b, d; symmetrised as the general route does) and L^-1 v
    (w1, w2) of 2x2 blocks with C_i = L L', elementwise over the n blocks: LAPACK's per-matrix
    calls on a million tiny matrices cost ~10x this. None when some C_i is not positive
    definite (the general route then raises LinAlgError)."""
    # the lower triangle of C, as LAPACK reads it
    return _whitened_2x2_entries(c[:, 0, 0], c[:, 1, 0], c[:, 1, 1], q[:, 0, 0], q[:, 0, 1], q[:, 1, 0], q[:, 1, 1],
                                 v[:, 0], v[:, 1])


def _whitened_2x2_entries(c11, c21, c22, q11, q12, q21, q22, v1, v2) -> tuple[NDArray[np.float64], ...] | None:
    """:func:`_whitened_2x2` of blocks given by their entries, arrays (n,) each (the batch keeps its
    rows' blocks by column)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        l11 = np.sqrt(c11)
        l21 = c21 / l11
        l22 = np.sqrt(c22 - l21 * l21)
    if not (np.all(l11 > 0) and np.all(l22 > 0)):
        return None
    # L^-1 = [[i11, 0], [i21, i22]]
    i11, i22 = 1.0 / l11, 1.0 / l22
    i21 = -l21 * i11 * i22
    a = i11 * i11 * q11
    # b and d of Q~ = L^-1 Q L^-T with their shared products formed once (the same sums in the same order)
    left = i21 * q11
    upper = left + i22 * q12
    b = i11 * upper
    b += i11 * (left + i22 * q21)
    b *= 0.5
    d = i21 * upper
    d += i22 * (i21 * q21 + i22 * q22)
    return a, b, d, i11 * v1, i21 * v1 + i22 * v2


def _statistics_2x2(
    c: NDArray[np.float64], q: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None:
    """:func:`_whitened_spectrum` of 2x2 blocks (image measurements) in closed form, elementwise:
    eigenvalues m -+ r of Q~ (n, 2), T = v' Q_v^+ v and tr(Q~); None when some C_i is not
    positive definite.

    Where both directions are tested T = w' Q~^-1 w with w = L^-1 v; only the blocks with a
    direction below :data:`REDUNDANCY_FLOOR` need the larger eigenvalue's eigenvector
    (cos t, sin t), t = atan2(2b, a - d) / 2.
    """
    return _statistics_of_whitened(_whitened_2x2(c, q, v))


def _statistics_of_whitened(whitened: tuple[NDArray[np.float64], ...] | None
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None:
    """:func:`_statistics_2x2` from the whitened blocks (:func:`_whitened_2x2`; None: None)."""
    if whitened is None:
        return None
    a, b, d, w1, w2 = whitened
    mean, radius = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    eigenvalues = np.column_stack([mean - radius, mean + radius])
    both = eigenvalues[:, 0] > REDUNDANCY_FLOOR
    with np.errstate(invalid="ignore", divide="ignore"):
        statistic = (d * w1 * w1 - 2.0 * b * w1 * w2 + a * w2 * w2) / (a * d - b * b)
    partial = np.nonzero(~both)[0]
    if len(partial):
        angle = 0.5 * np.arctan2(2.0 * b[partial], a[partial] - d[partial])
        larger = eigenvalues[partial, 1]
        along = np.cos(angle) * w1[partial] + np.sin(angle) * w2[partial]
        statistic[partial] = np.where(larger > REDUNDANCY_FLOOR, along**2 / np.where(larger > REDUNDANCY_FLOOR, larger, 1.0), 0.0)
    return eigenvalues, statistic, a + d


@compiled.jit(inline=True)
def block_2x2(c11, c12, c21, c22, q11, q12, q21, q22, v1, v2):
    """:func:`_statistics_2x2` of one block (C_i, Q_v = C_i -+ J C_x J', v_i by their entries),
    for compiled loops: (C_i positive definite, the eigenvalues of Q~ ascending, T, tr(Q~)); the
    last four are 0 when C_i is not positive definite."""
    l11 = np.sqrt(c11) if c11 > 0 else 0.0
    if not l11 > 0:
        return False, 0.0, 0.0, 0.0, 0.0
    l21 = c21 / l11
    rest = c22 - l21 * l21
    l22 = np.sqrt(rest) if rest > 0 else 0.0
    if not l22 > 0:
        return False, 0.0, 0.0, 0.0, 0.0
    i11, i22 = 1.0 / l11, 1.0 / l22
    i21 = -l21 * i11 * i22
    a = i11 * i11 * q11
    b = 0.5 * ((i11 * (i21 * q11 + i22 * q12)) + (i11 * (i21 * q11 + i22 * q21)))
    d = i21 * (i21 * q11 + i22 * q12) + i22 * (i21 * q21 + i22 * q22)
    w1 = i11 * v1
    w2 = i21 * v1 + i22 * v2
    mean, radius = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    if mean - radius > REDUNDANCY_FLOOR:
        statistic = (d * w1 * w1 - 2.0 * b * w1 * w2 + a * w2 * w2) / (a * d - b * b)
    elif mean + radius > REDUNDANCY_FLOOR:
        angle = 0.5 * np.arctan2(2.0 * b, a - d)
        along = np.cos(angle) * w1 + np.sin(angle) * w2
        statistic = along * along / (mean + radius)
    else:
        statistic = 0.0
    return True, mean - radius, mean + radius, statistic, a + d


@compiled.jit
def _statistics_2x2_compiled(c, p, inside, v):
    """:func:`_statistics_2x2` in one compiled loop, with Q_v = C -+ J C_x J' formed per block:
    (all C_i positive definite, eigenvalues, T, tr(Q~))."""
    n = len(v)
    eigenvalues = np.empty((n, 2))
    statistic = np.empty(n)
    trace = np.empty(n)
    for i in range(n):
        sign = -1.0 if inside[i] else 1.0
        ok, low, high, statistic[i], trace[i] = block_2x2(
            c[i, 0, 0], c[i, 0, 1], c[i, 1, 0], c[i, 1, 1], c[i, 0, 0] + sign * p[i, 0, 0], c[i, 0, 1] + sign * p[i, 0, 1],
            c[i, 1, 0] + sign * p[i, 1, 0], c[i, 1, 1] + sign * p[i, 1, 1], v[i, 0], v[i, 1])
        if not ok:
            return False, eigenvalues, statistic, trace
        eigenvalues[i, 0], eigenvalues[i, 1] = low, high
    return True, eigenvalues, statistic, trace


@dataclass(frozen=True)
class FitDiagnostics:
    """What :func:`snoop` needs from one fit of the blocks in a mask.

    Attributes
    ----------
    residuals : (n, d)
        For *every* block, also those left out: measured minus predicted by this fit.
    measurement_covariances : (n, d, d)
        C_i.
    explained_covariances : (n, d, d)
        J_i C_x J_i' for every block (prediction covariance of the fit at the block).
    chi_square : float
        The fit's cost: sum over the fitted blocks of v' C^-1 v, plus its priors.
    dof : int
        Redundancy of the fit (rows minus unknowns).
    testable : (n,) bool, optional
        Blocks the fit can check (default all; see :func:`block_statistics`).
    """

    residuals: NDArray[np.float64]
    measurement_covariances: NDArray[np.float64]
    explained_covariances: NDArray[np.float64]
    chi_square: float
    dof: int
    testable: NDArray[np.bool_] | None = None


@dataclass(frozen=True)
class Rejection:
    """One block removed by :func:`snoop`, with its statistic when it was removed."""

    index: int
    statistic: float
    p_value: float
    redundancy: float
    tied_with: tuple[int, ...] = ()


@dataclass(frozen=True)
class SnoopingReport:
    """The outcome of iterative data snooping.

    Attributes
    ----------
    alpha : float
        Per-test significance level.
    statistics : BlockStatistics
        Of the final fit: in-fit statistics for inliers, withheld ones for rejected blocks.
    inlier : (n,) bool
    rejected : list of Rejection
        In the order removed.
    global_before, global_after : ReferenceVariance
        The reference-variance test of the first fit (all blocks) and of the final one.
    stopped : str
        Why the removal stopped.
    identifiable : bool
        False when the final fit's redundancy (<= d) cannot single out a block.
    unresolved : tuple of int
        The two blocks the removal could not tell apart (their statistics within the separation
        margin), or () when it could: with them, the fit still holds a blunder.
    """

    alpha: float
    statistics: BlockStatistics
    inlier: NDArray[np.bool_]
    rejected: list[Rejection]
    global_before: ReferenceVariance
    global_after: ReferenceVariance
    stopped: str
    identifiable: bool
    unresolved: tuple[int, ...] = ()

    @property
    def rejected_indices(self) -> list[int]:
        return [r.index for r in self.rejected]

    @property
    def global_test_passed(self) -> bool:
        """The final fit's reference-variance test passes at :attr:`alpha`."""
        return bool(self.global_after.p_value >= self.alpha)

    @property
    def clean(self) -> bool:
        """No block left that the tests could not attribute, and the global test passes: the fit's
        covariance is that of data the model explains."""
        return not self.unresolved and self.global_test_passed

    def to_dict(self) -> dict:
        """A JSON-ready summary."""
        s = self.statistics
        return {
            "alpha": self.alpha,
            "rejected": [
                {"index": r.index, "statistic": r.statistic, "p_value": r.p_value, "redundancy": r.redundancy,
                 "tied_with": list(r.tied_with)} for r in self.rejected
            ],
            "stopped": self.stopped,
            "identifiable": self.identifiable,
            "unresolved": list(self.unresolved),
            "global_test_passed": self.global_test_passed,
            "clean": self.clean,
            "reference_variance_before": self.global_before.value,
            "p_value_before": self.global_before.p_value,
            "reference_variance_after": self.global_after.value,
            "p_value_after": self.global_after.p_value,
            "statistic": s.statistic.tolist(),
            "p_value": s.p_value.tolist(),
            "redundancy": s.redundancy.tolist(),
            "inlier": self.inlier.tolist(),
        }


def inseparable_from(statistics: BlockStatistics, blocks: NDArray[np.bool_], index: int, separation: float) -> int | None:
    """The testable block among `blocks`, other than `index`, whose statistic comes within
    `separation` of block `index`'s (module docstring, "Separability"), or None when `index` stands
    out or has no rival."""
    others = np.flatnonzero(blocks & (statistics.dof > 0))
    others = others[others != index]
    if not len(others):
        return None
    runner = int(others[np.argmax(statistics.statistic[others])])
    return runner if statistics.statistic[index] - statistics.statistic[runner] < separation else None


def snoop(
    fit: Callable[[NDArray[np.bool_]], tuple[T, FitDiagnostics]],
    n: int,
    alpha: float = DEFAULT_ALPHA,
    *,
    max_rejections: int | None = None,
    min_inliers: int = 1,
    refuse_ties: bool = False,
    initial: NDArray[np.bool_] | None = None,
    separation: float | None = None,
) -> tuple[T, SnoopingReport]:
    """Iterative data snooping: remove the worst failing block and refit while one fails.

    Parameters
    ----------
    fit : callable
        ``fit(mask) -> (result, FitDiagnostics)`` fits the blocks where `mask` is True; it may
        raise the package's GeometryError when too few remain.
    n : int
        Number of blocks.
    alpha : float
        Per-test significance level in (0, 1).
    max_rejections : int, optional
        Stop after this many removals (default: no limit but `min_inliers`).
    min_inliers : int
        Never go below this many blocks in the fit.
    refuse_ties : bool
        Stop (reject nothing more) when the worst statistic is tied with another block's.
    initial : (n,) bool, optional
        Blocks to start from (default: all).
    separation : float, optional
        Remove the worst block only when its statistic exceeds the next testable block's by
        this margin (module docstring; :data:`SEPARATION_GAP`); otherwise stop and report both
        as unresolved. None: no separability test (ties still follow `refuse_ties`).

    Returns
    -------
    (result of the final fit, SnoopingReport)
    """
    alpha = check_alpha(alpha)
    if max_rejections is not None:
        max_rejections = check_max_rejections(max_rejections)
    if separation is not None:
        separation = finite_number(separation, "separation", minimum=0.0)
    mask = np.ones(n, dtype=bool) if initial is None else np.array(initial, dtype=bool)
    if mask.shape != (n,):
        raise ShapeError(f"initial mask must have shape ({n},), got {mask.shape}")
    rejected: list[Rejection] = []
    unresolved: tuple[int, ...] = ()
    result, diagnostics = fit(mask.copy())
    before = ReferenceVariance.from_chi_square(diagnostics.chi_square, diagnostics.dof)
    while True:
        d = diagnostics.residuals.shape[1]
        statistics = block_statistics(
            diagnostics.residuals, diagnostics.measurement_covariances, diagnostics.explained_covariances, mask,
            diagnostics.testable,
        )
        identifiable = diagnostics.dof > d
        failing = statistics.failing(alpha) & mask
        if not failing.any():
            stopped = f"no block fails the test at alpha = {alpha:g}"
            break
        if not identifiable:
            stopped = (
                f"redundancy {diagnostics.dof} <= {d}: every block's statistic equals the global chi-square, so "
                "a single blunder cannot be identified (global test only)"
            )
            break
        if max_rejections is not None and len(rejected) >= max_rejections:
            stopped = f"maximum of {max_rejections} rejections reached"
            break
        if mask.sum() - 1 < min_inliers:
            stopped = f"removing another block would leave fewer than {min_inliers}"
            break
        candidates = np.flatnonzero(failing)
        top = statistics.statistic[candidates].max()
        tied = candidates[statistics.statistic[candidates] >= top * (1.0 - TIE_RTOL)]
        worst = int(tied[0])  # lowest index among equals: deterministic
        if refuse_ties and len(tied) > 1:
            stopped = f"blocks {tied.tolist()} tie at statistic {top:.6g}: the blunder cannot be identified"
            break
        if separation is not None:
            runner = inseparable_from(statistics, mask, worst, separation)
            if runner is not None:
                unresolved = (worst, runner)
                stopped = (
                    f"blocks {worst} and {runner} cannot be told apart (statistics {top:.4g} and "
                    f"{statistics.statistic[runner]:.4g}, within the separation margin {separation:.3g}): "
                    "neither is rejected, and the fit still holds the blunder"
                )
                break
        rejected.append(Rejection(
            index=worst,
            statistic=float(statistics.statistic[worst]),
            p_value=float(statistics.p_value[worst]),
            redundancy=float(statistics.redundancy[worst]),
            tied_with=tuple(int(t) for t in tied[1:]),
        ))
        mask[worst] = False
        result, diagnostics = fit(mask.copy())
    after = ReferenceVariance.from_chi_square(diagnostics.chi_square, diagnostics.dof)
    if not unresolved and after.p_value < alpha:
        stopped += f"; the global test still fails (reference variance {after.value:.4g}, p = {after.p_value:.3g})"
    return result, SnoopingReport(
        alpha=alpha,
        statistics=statistics,
        inlier=mask,
        rejected=rejected,
        global_before=before,
        global_after=after,
        stopped=stopped,
        identifiable=identifiable,
        unresolved=unresolved,
    )
