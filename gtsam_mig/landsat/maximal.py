"""Maximal residual errors of the MSS filter (Levine 1981, sec III) and the automatic selection
of estimates (sec V, with the exact 90% quantile or the paper's eq 36 rule).

At the frame corners only four partials matter (P, R, Y, RAD = deviations 1..4):
epsilon_1 ~ mu_12 Delta_2 + mu_14 Delta_4 and epsilon_2 ~ mu_21 Delta_1 + mu_23 Delta_3, and since
mu_14 and mu_23 change sign across the scan, some corner sees both terms with one sign. So the
maximal cross-track and along-track errors are gamma = |a| + |b| (eq 26) for a pair (a, b) of
zero-mean normal errors with standard deviations S1, S2 and correlation rho.

Derivations (the seed's OCR garbles several printed formulas; each result below is checked
against Monte Carlo in the tests):

* Eq (29): S1^2 = mu_12^2 C_22, S2^2 = mu_14^2 C_44, rho = |C_24| / sqrt(C_22 C_44) (for gamma_1;
  gamma_2 with mu_21, mu_23 and C_11, C_33, C_13), C the covariance of the estimate errors. The
  printed "sigma2^2" in S2^2 is sigma1^2 (eq 12 scales all of M^-1 by sigma1^2), and "mu_24^-1" is
  m_24^-1. The absolute value: |a| + |b| = max(|a + b|, |a - b|) depends on |rho| only.
* Eq (28): Var(gamma) = (1 - 2/pi)(S1^2 + S2^2) + (4/pi) S1 S2 (r + rho arcsin(rho) - 1),
  r = sqrt(1 - rho^2), from E|ab| = (2/pi) S1 S2 (r + rho arcsin rho); the printed
  "rho arccos(rho) + rho - 1" lost the r and the arcsin.
* Eq (34) as printed (arccos(r) = arcsin(rho)).
* Eq (35) as printed is dimensionally inconsistent (a S1^2 S2^3 term). Re-derived:
  Var(gamma^2) = E gamma^4 - (E gamma^2)^2 with
  E gamma^4 = 3 S1^4 + 3 S2^4 + 6 S1^2 S2^2 (1 + 2 rho^2) + 4 (S1^3 S2 + S1 S2^3) E|x^3 y|,
  E|x^3 y| = (2/pi) ((2 + rho^2) r + 3 rho arcsin rho) for standard normals of correlation rho.
* The exact distribution Pr(gamma < A) is printed garbled; it is the probability of the square
  |a| + |b| < A, integrated here over a with b | a normal.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, special, stats

from gtsam_mig.landsat.mss import MSSGeometry
from gtsam_mig.plumbing.errors import CovarianceError, DegenerateGeometryError, InputError, ShapeError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array, positive_sigmas

#: The four deviations of section III, in Levine's numbering 1..4.
CORNER_DEVIATIONS = ("P", "R", "Y", "RAD")
#: Gauss-Legendre nodes for the exact distribution of gamma.
_NODES = 96
_NODE_X, _NODE_W = np.polynomial.legendre.leggauss(_NODES)
#: Standard deviations of the integration variable the rule covers.
_SUPPORT = 10.0


@dataclass(frozen=True)
class MaximalError:
    """gamma = |a| + |b| for (a, b) zero-mean normal with sds S1, S2 and correlation rho >= 0."""

    s1: float
    s2: float
    rho: float

    def __post_init__(self) -> None:
        if self.s1 < 0 or self.s2 < 0 or not 0 <= self.rho <= 1 or not np.isfinite(self.s1 + self.s2 + self.rho):
            raise InputError(f"need S1, S2 >= 0 and 0 <= rho <= 1, got {self.s1}, {self.s2}, {self.rho}")

    @property
    def _r(self) -> float:
        return float(np.sqrt(max(0.0, 1.0 - self.rho**2)))

    @property
    def _abs_product(self) -> float:
        """E|x y| / (2/pi) for standard normals of correlation rho: r + rho arcsin(rho)."""
        return self._r + self.rho * np.arcsin(self.rho)

    @property
    def mean(self) -> float:
        """Eq (27): E gamma = sqrt(2/pi) (S1 + S2)."""
        return float(np.sqrt(2 / np.pi) * (self.s1 + self.s2))

    @property
    def variance(self) -> float:
        """Eq (28), corrected (module docstring)."""
        s1, s2 = self.s1, self.s2
        return float((1 - 2 / np.pi) * (s1**2 + s2**2) + 4 / np.pi * s1 * s2 * (self._abs_product - 1))

    @property
    def std(self) -> float:
        return float(np.sqrt(max(self.variance, 0.0)))

    @property
    def mean_square(self) -> float:
        """Eq (34): E gamma^2."""
        return float(self.s1**2 + self.s2**2 + 4 / np.pi * self.s1 * self.s2 * self._abs_product)

    @property
    def variance_of_square(self) -> float:
        """Var(gamma^2), eq (35) re-derived (module docstring)."""
        s1, s2, rho, r = self.s1, self.s2, self.rho, self._r
        cubic = 2 / np.pi * ((2 + rho**2) * r + 3 * rho * np.arcsin(rho))
        fourth = 3 * s1**4 + 3 * s2**4 + 6 * s1**2 * s2**2 * (1 + 2 * rho**2) + 4 * (s1**3 * s2 + s1 * s2**3) * cubic
        return float(fourth - self.mean_square**2)

    def cdf(self, a: ArrayLike) -> NDArray[np.float64] | float:
        """Pr(gamma < A), exact: the normal probability of the square |a| + |b| < A.

        2 * integral over x in (0, A) of phi(x / S1) / S1 * Pr(|b - m(x)| < A - x | x), the
        conditional b | x being normal with mean rho S2 x / S1 and sd S2 r. The integrand is
        analytic in x, so Gauss-Legendre with :data:`_NODES` nodes on (0, A) is exact to
        rounding (checked against adaptive quadrature in the tests); vectorised over A. x is
        the variable of the smaller sd (gamma is symmetric in the two), integrated over
        (0, min(A, 10 S1)), where its density lives: on the whole of (0, A) it would fill a
        sliver and fall between the nodes (S1 = 1, S2 = 1000 gave a 90% quantile of 1618.0 for
        1645.65), and over the larger-sd variable the inner probability is a step too sharp for
        the rule when rho > 0.
        """
        values = np.atleast_1d(np.asarray(a, dtype=float))
        s1, s2, rho, r = min(self.s1, self.s2), max(self.s1, self.s2), self.rho, self._r
        out = np.zeros_like(values)
        positive = values > 0
        if s1 == 0 or s2 == 0 or r < 1e-12:
            out[positive] = 2 * stats.norm.cdf(values[positive] / (s1 + s2)) - 1
        else:
            upper = np.minimum(values[positive], _SUPPORT * s1)[:, None]  # phi(10) ~ 8e-23: nothing beyond
            x = upper * (_NODE_X[None, :] + 1) / 2
            half = values[positive, None] - x
            m = rho * s2 * x / s1
            inner = stats.norm.cdf((half - m) / (s2 * r)) - stats.norm.cdf((-half - m) / (s2 * r))
            density = stats.norm.pdf(x / s1) / s1
            out[positive] = upper[:, 0] * np.sum(_NODE_W * density * inner, axis=1)
        out = np.clip(out, 0.0, 1.0)
        return float(out[0]) if np.ndim(a) == 0 else out

    def quantile(self, p: float) -> float:
        """A with Pr(gamma < A) = p."""
        if not 0 < p < 1:
            raise InputError(f"probability must be in (0, 1), got {p}")
        high = 10 * (self.s1 + self.s2) + 1e-12
        return float(optimize.brentq(lambda a: self.cdf(a) - p, 0.0, high, xtol=1e-9 * high))

    @property
    def rule90(self) -> float:
        """Eq (36): the 90% error ~ E gamma + 1.5 sqrt(Var gamma)."""
        return self.mean + 1.5 * self.std


@dataclass(frozen=True)
class DistanceError:
    """d_m = sqrt(gamma_1^2 + gamma_2^2) with d_m^2 ~ Gamma(a, b) (eq 30-33)."""

    gamma1: MaximalError
    gamma2: MaximalError

    @property
    def mean_square(self) -> float:
        """Eq (32)."""
        return self.gamma1.mean_square + self.gamma2.mean_square

    @property
    def variance_of_square(self) -> float:
        """Eq (33)."""
        return self.gamma1.variance_of_square + self.gamma2.variance_of_square

    @property
    def shape(self) -> float:
        """Eq (30): a = E(d^2)^2 / Var(d^2)."""
        return self.mean_square**2 / self.variance_of_square

    @property
    def scale(self) -> float:
        """Eq (31): b = Var(d^2) / E(d^2)."""
        return self.variance_of_square / self.mean_square

    def cdf(self, a: float) -> float:
        """Pr(d_m < A) = Gamma(shape, scale) cdf at A^2."""
        return float(special.gammainc(self.shape, a * a / self.scale)) if a > 0 else 0.0

    def quantile(self, p: float) -> float:
        return float(np.sqrt(stats.gamma.ppf(p, self.shape, scale=self.scale)))


#: The corner partials sec III's maximal errors need (:func:`corner_partials`).
CORNER_KEYS = ("mu12", "mu14", "mu21", "mu23")


def corner_partials(geometry: MSSGeometry) -> dict[str, float]:
    """The maximal |mu| over the four frame corners: mu_12, mu_14, mu_21, mu_23 (sec III)."""
    mu = np.abs(geometry.partials(geometry.corners(), CORNER_DEVIATIONS))
    peak = mu.max(axis=0)
    return {"mu12": peak[0, 1], "mu14": peak[0, 3], "mu21": peak[1, 0], "mu23": peak[1, 2]}


def maximal_errors(covariance: ArrayLike, corners: dict[str, float]) -> tuple[MaximalError, MaximalError]:
    """gamma_1 (cross-track) and gamma_2 (along-track) from the 4x4 error covariance of P, R, Y, RAD."""
    c = covariance_matrix(covariance, 4, "estimate error covariance", allow_singular=True)
    missing = [k for k in CORNER_KEYS if k not in corners]
    if missing:
        raise InputError(f"corners lacks {missing}: give corner_partials(geometry)")

    def pair(i: int, j: int, mi: float, mj: float) -> MaximalError:
        denominator = np.sqrt(c[i, i] * c[j, j])
        rho = float(min(1.0, abs(c[i, j]) / denominator)) if denominator > 0 else 0.0
        return MaximalError(mi * np.sqrt(c[i, i]), mj * np.sqrt(c[j, j]), rho)

    return pair(1, 3, corners["mu12"], corners["mu14"]), pair(0, 2, corners["mu21"], corners["mu23"])


def error_covariance(
    mu: ArrayLike,
    sigmas: ArrayLike,
    estimated: Sequence[bool],
    truth_sigmas: ArrayLike,
    prior_sigmas: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Covariance of Delta = delta - delta_hat over k deviations (P, R, Y, RAD in sec III).

    Deviations not estimated are not corrected (delta_hat = 0 there), so their error is their
    own true value, drawn from `truth_sigmas`, and it leaks into the estimated ones through
    Delta X = mu delta + xi. With `prior_sigmas` (of the estimated ones) the estimate is the MAP.
    Any linear unknowns work: the scene report adds the rates with design t mu.

    Parameters
    ----------
    mu : (N, 2, k)
        Partials of the control points.
    sigmas : (2,) or (N, 2)
        sigma1, sigma2 (of each point).
    estimated : (k,) bool
    truth_sigmas : (k,)
        Initial uncertainties of the k deviations.
    """
    mu = finite_array(mu, (None, 2, None), "partials mu (N, 2, k)")
    n, _, k = mu.shape
    est = np.asarray(estimated)
    if est.dtype != bool or est.shape != (k,):
        raise ShapeError(f"estimated must be {k} booleans (one per column of mu), got {est.tolist()!r}")
    truth = finite_array(truth_sigmas, (k,), "initial uncertainties (truth sigmas)")
    if np.any(truth < 0):  # 0: a deviation known to be absent
        raise CovarianceError(f"initial uncertainties must be non-negative, got {truth.tolist()}")
    s = np.asarray(sigmas, dtype=float)
    noise = (positive_sigmas(s, 2, "sigmas") if s.ndim == 1 else finite_array(s, (n, 2), "sigmas (N, 2)"))
    if np.any(noise <= 0):
        raise CovarianceError("sigmas must be strictly positive")
    noise = (np.broadcast_to(noise, (n, 2)) ** 2).ravel()
    design = mu.reshape(-1, k)
    a_s, a_n = design[:, est], design[:, ~est]
    normal = a_s.T @ (a_s / noise[:, None])
    if prior_sigmas is not None:
        normal = normal + np.diag(np.asarray(prior_sigmas, dtype=float) ** -2)
    try:
        gain = np.linalg.solve(normal, (a_s / noise[:, None]).T)  # delta_hat_s = gain Delta X
    except np.linalg.LinAlgError as exc:
        raise DegenerateGeometryError(
            f"the control points cannot determine {int(est.sum())} deviations (singular normal matrix: coincident "
            "or collinear points?)") from exc
    # Delta = T z with z = (delta, xi) ~ N(0, diag(truth^2, noise)): Delta_s = delta_s - gain Delta X,
    # Delta_n = delta_n.
    s, u = np.flatnonzero(est), np.flatnonzero(~est)
    t = np.zeros((k, k + len(noise)))
    if prior_sigmas is not None:  # for maximum likelihood I - gain a_s = 0 exactly
        t[np.ix_(s, s)] = np.eye(len(s)) - gain @ a_s
    t[np.ix_(s, u)] = -gain @ a_n
    t[s, k:] = -gain
    t[u, u] = 1.0
    return (t * np.concatenate([truth**2, noise])) @ t.T


#: The 90% maximal error compared by the automatic selection: the exact quantile or eq (36).
SELECTION_RULES = ("exact", "eq36")


@dataclass(frozen=True)
class Selection:
    """Sec V: the chosen estimate set and the 90% maximal errors that chose it (m).

    NaN errors: not computed (one control point: only P and R can be estimated).
    """

    names: tuple[str, ...]
    gamma1_with_rad: float
    gamma1_without_rad: float
    gamma2_with_y: float
    gamma2_without_y: float
    rule: str = "exact"

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why each deviation is or is not in the set, with the numbers."""
        if np.isnan(self.gamma1_with_rad):
            return ("P, R: one control point gives two equations, so only pitch and roll (sec V)",)
        how = "exact 90% quantile" if self.rule == "exact" else "eq (36) 90% rule"
        out = ["P, R: always (their initial uncertainties exceed any estimate's error, sec V)"]
        for name, axis, with_, without, kept in (
            ("Y", "gamma_2 (along-track)", self.gamma2_with_y, self.gamma2_without_y, "Y" in self.names),
            ("RAD", "gamma_1 (cross-track)", self.gamma1_with_rad, self.gamma1_without_rad, "RAD" in self.names),
        ):
            verdict = "estimated" if kept else "not estimated"
            relation = "<" if with_ < without else ">="
            out.append(f"{name} {verdict}: {how} of the maximal {axis} error {with_:.1f} m with it {relation} "
                       f"{without:.1f} m without it (its error then its initial uncertainty)")
        return tuple(out)

    def to_dict(self) -> dict:
        return {"names": list(self.names), "rule": self.rule, "gamma1_with_rad": self.gamma1_with_rad,
                "gamma1_without_rad": self.gamma1_without_rad, "gamma2_with_y": self.gamma2_with_y,
                "gamma2_without_y": self.gamma2_without_y, "reasons": list(self.reasons)}


def select_estimates(
    mu: ArrayLike,
    sigmas: ArrayLike,
    truth_sigmas: ArrayLike,
    corners: dict[str, float],
    rule: str = "exact",
    prior_sigmas: ArrayLike | None = None,
) -> Selection:
    """Automatic selection of estimates (sec V).

    P and R are always estimated. RAD is estimated when it lowers the 90% gamma_1 of
    {P, R, Y, RAD} against {P, R, Y}, where the unestimated RAD's error is its initial
    uncertainty; Y likewise by gamma_2 of {P, R, Y, RAD} against {P, R, RAD}. With one control
    point only P and R can be estimated.

    Parameters
    ----------
    mu : (N, 2, 4)
        Partials of P, R, Y, RAD at the control points.
    sigmas : (2,) or (N, 2)
    truth_sigmas : (4,)
        Initial uncertainties of P, R, Y, RAD.
    rule : {"exact", "eq36"}
        The exact 90% quantile of gamma (:meth:`MaximalError.quantile`) or the paper's eq (36)
        (:attr:`MaximalError.rule90`, 3-5% high).
    prior_sigmas : (4,), optional
        The filter's prior on P, R, Y, RAD (MAP instead of maximum likelihood).
    """
    if rule not in SELECTION_RULES:
        raise InputError(f"rule must be one of {SELECTION_RULES}, got {rule!r}")
    mu = finite_array(mu, (None, 2, 4), "partials mu (N, 2, 4) of P, R, Y, RAD")
    if len(mu) < 2:
        return Selection(("P", "R"), np.nan, np.nan, np.nan, np.nan, rule)
    prior = None if prior_sigmas is None else np.asarray(prior_sigmas, dtype=float)

    def gammas(mask: Sequence[bool]) -> tuple[MaximalError, MaximalError]:
        m = np.asarray(mask)
        return maximal_errors(error_covariance(mu, sigmas, m, truth_sigmas, None if prior is None else prior[m]), corners)

    def q90(g: MaximalError) -> float:
        return g.quantile(0.9) if rule == "exact" else g.rule90

    full = gammas([True, True, True, True])
    no_rad = gammas([True, True, True, False])
    no_y = gammas([True, True, False, True])
    g1_with, g1_without, g2_with, g2_without = q90(full[0]), q90(no_rad[0]), q90(full[1]), q90(no_y[1])
    names = ("P", "R") + (("Y",) if g2_with < g2_without else ()) + (("RAD",) if g1_with < g1_without else ())
    return Selection(names, g1_with, g1_without, g2_with, g2_without, rule)
