"""Theorem 1 with correlated images: the covariance floor and the effective number of images.

Settergren & Merickel (2017), Theorem 1 and eq (10): with independent images lambda_1(B' W B)
>= n delta / 2, so every variance of C^g shrinks like 1/n (sigmas like 1/sqrt(n)). It rests on
C_p = diag(C_p,i). With a joint C_p (:mod:`gtsam_mig.geometry.correlation`) the GLS estimate
X = G x, G = C^g B' Sigma^-1, C^g = (B' Sigma^-1 B)^-1, keeps

    F = G Sigma_inf G'

however many images are added within the declared groups: Sigma_inf is the image-space
covariance of the errors a copy of an image would share with it (A_i R_i A_i' on the diagonal,
the joint's A_i C_p,ij A_j' off it, no C_m). Replicating image i m times, the copies' mean
error has covariance A_i R_i A_i' + (W_i^-1 - A_i R_i A_i') / m -> A_i R_i A_i': F is what this
estimator's gain G keeps once every image's own share is averaged away -- exactly the limit as n
grows when the images of a group share one geometry (tested in closed form), an approximation of
it (with the current images' gain) otherwise. Since Sigma - Sigma_inf = diag(C_m,i + A_i (C_p,i -
R_i) A_i') is PSD whenever C_p,i - R_i is (every constructor's R_i but a user's odd shared
fraction), C^g - F = G (Sigma - Sigma_inf) G' >= 0: the reported covariance never falls below F.
For independent images R_i = 0 and F = 0 (the paper's 1/sqrt(n)); for n images of one pass
with one geometry and fraction rho, C^g = (rho + (1 - rho)/n) C_1 and F = rho C_1.

The effective number of independent images is n_eff = n tr(C^g_indep) / tr(C^g), C^g_indep =
(sum_i B_i' W_i B_i)^-1 the covariance the same images would have if independent: n_eff = n
for rho = 0 and n / (1 + (n - 1) rho) in the one-pass case above (the design effect). It can
exceed n: correlated images that look from different directions let GLS separate part of their
shared error from the point, which independent images cannot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation import accuracy
from gtsam_mig.geometry.correlation import JointLinearization


@dataclass(frozen=True)
class CorrelationDiagnostic:
    """Theorem 1 with correlation (module docstring), in the ENU frame of the estimate.

    Attributes
    ----------
    model : str
        How the joint C_p was built.
    n_images, n_groups : int
        Images, and groups of correlated images among them.
    effective_images : float
        n_eff = n tr(C^g_indep) / tr(C^g).
    independent_covariance_enu : (3, 3)
        C^g_indep: what MIG would report with independence assumed.
    floor_enu : (3, 3) or None
        F; None when the joint does not say how a copy of an image correlates.
    """

    model: str
    n_images: int
    n_groups: int
    effective_images: float
    independent_covariance_enu: NDArray[np.float64]
    floor_enu: NDArray[np.float64] | None

    @property
    def floor_ce90(self) -> float | None:
        """CE90 of the floor; 0 without one (independent images), the 1-D 90% radius when it is flat."""
        if self.floor_enu is None:
            return None
        l1, l2 = np.linalg.eigvalsh(self.floor_enu[:2, :2])
        if l2 <= 0:
            return 0.0
        if l1 <= 1e-12 * l2:
            return accuracy.le90(l2)
        return accuracy.ce90(self.floor_enu[:2, :2])

    @property
    def floor_le90(self) -> float | None:
        return None if self.floor_enu is None else accuracy.le90(max(float(self.floor_enu[2, 2]), 0.0))

    @property
    def independent_ce90(self) -> float:
        return accuracy.ce90(self.independent_covariance_enu[:2, :2])

    @classmethod
    def from_linearization(cls, joint: JointLinearization, covariance_enu: NDArray[np.float64]) -> CorrelationDiagnostic:
        """From the joint linearisation at the estimate and its C^g (ENU)."""
        independent = np.linalg.inv(joint.base.normal_terms.sum(axis=0))
        n = len(joint.base.residual)
        floor = None
        if joint.joint.replicas is not None:
            replica, groups = joint.joint.replica_image_covariance(joint.base)
            weighted = joint.weighted_partials  # Sigma^-1 B, (n, 2, 3)
            alone = joint.independent
            inner = np.einsum("nai,nab,nbj->ij", weighted[alone], replica[alone], weighted[alone])
            for group, sigma in zip(joint.joint.groups, groups):
                wb = weighted[group.images].reshape(-1, 3)
                inner += wb.T @ sigma @ wb
            floor = covariance_enu @ inner @ covariance_enu
            floor = 0.5 * (floor + floor.T)
        return cls(
            model=joint.joint.model,
            n_images=n,
            n_groups=len(joint.joint.groups),
            effective_images=float(n * np.trace(independent) / np.trace(covariance_enu)),
            independent_covariance_enu=independent,
            floor_enu=floor,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "n_images": self.n_images,
            "n_groups": self.n_groups,
            "effective_images": self.effective_images,
            "independent_covariance_enu": self.independent_covariance_enu.tolist(),
            "independent_ce90": self.independent_ce90,
            "floor_enu": None if self.floor_enu is None else self.floor_enu.tolist(),
            "floor_ce90": self.floor_ce90,
            "floor_le90": self.floor_le90,
        }
