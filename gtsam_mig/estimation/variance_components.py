"""Variance components of groups of observations: is one image's noise what the model states?

For a least-squares fit with residual blocks v_i, measurement covariances C_i and redundancy
numbers r_i = tr(C_i^-1 Q_v,i) (:mod:`gtsam_mig.estimation.reliability`), the group g (e.g. one
image's observations) has

    Omega_g = sum_{i in g} v_i' C_i^-1 v_i,     r_g = sum_{i in g} r_i,     s_g^2 = Omega_g / r_g,

and E[Omega_g] = r_g exactly when the stated covariances are right (Foerstner 1979, "Ein
Verfahren zur Schaetzung von Varianz- und Kovarianzkomponenten", AVN 86: the first step of his
iterative variance-component estimate). The groups' Omega_g and r_g add up to the global chi^2 and
dof, less the priors' share. Groups that share points share their errors: one noisy image raises
the others' components too (not iterated here, this step does not apportion them). Omega_g is a weighted sum of chi^2(1) variables, not exactly
chi^2(r_g): the p-value P(chi^2(r_g) >= Omega_g) is an approximation (the upper tail, as the
global test's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from gtsam_mig.plumbing.errors import ShapeError
from gtsam_mig.plumbing.validation import finite_array


@dataclass(frozen=True)
class VarianceComponent:
    """One group's variance component (module docstring).

    Attributes
    ----------
    value : float
        s_g^2 = Omega_g / r_g (NaN when r_g = 0: the group is not checked by the others).
    omega : float
        Omega_g = sum v' C^-1 v over the group.
    redundancy : float
        r_g, the group's share of the fit's degrees of freedom.
    p_value : float
        P(chi^2(r_g) >= Omega_g), approximate; NaN when r_g = 0.
    """

    value: float
    omega: float
    redundancy: float
    p_value: float

    def to_dict(self) -> dict[str, float | None]:
        return {k: (None if np.isnan(v) else float(v)) for k, v in vars(self).items()}


def variance_components(residuals: ArrayLike, covariances: ArrayLike, redundancy: ArrayLike, groups: ArrayLike,
                        n_groups: int) -> list[VarianceComponent]:
    """The variance component of each group 0..n_groups-1 of residual blocks (module docstring).

    Parameters
    ----------
    residuals : (n, d)
    covariances : (n, d, d)
        C_i, positive definite.
    redundancy : (n,)
        r_i of each block in the fit.
    groups : (n,) int
        The group of each block; blocks outside every group (e.g. out of the fit) carry -1.
    """
    v = finite_array(residuals, (None, None), "residuals")
    n, d = v.shape
    c = finite_array(covariances, (n, d, d), "covariances")
    r = finite_array(redundancy, (n,), "redundancy numbers")
    g = np.asarray(groups)
    if g.shape != (n,):
        raise ShapeError(f"groups must have shape ({n},), got {g.shape}")
    omega = np.einsum("ni,ni->n", v, np.linalg.solve(c, v[:, :, None])[:, :, 0])
    inside = g >= 0
    total = np.bincount(g[inside], weights=omega[inside], minlength=n_groups)
    shares = np.bincount(g[inside], weights=r[inside], minlength=n_groups)
    out = []
    for o, s in zip(total, shares):
        if s > 0:
            out.append(VarianceComponent(float(o / s), float(o), float(s), float(stats.chi2.sf(o, s))))
        else:
            out.append(VarianceComponent(float("nan"), float(o), 0.0, float("nan")))
    return out
