"""Robust MIG and data snooping under test on the 1000-image reference testbed.

Three studies, run at full size by ``python benchmarks/robust_mig.py`` and reduced in the tests:

* :func:`false_rejection_study` -- clean random n-subsets of the real testbed: the fraction of
  images :func:`~gtsam_mig.estimation.robust.geoposition_robust` rejects should be alpha. The subsets
  share the testbed's 1000 images, so the counts inherit that one population's tail: the
  binomial noise to compare with is that of 1000 images (:attr:`FalseRejectionStudy.z`), not of
  the pooled count (:attr:`FalseRejectionStudy.pooled_z`);
* :func:`power_study` -- *simulated* measurements on the testbed's linearized models (Gaussian
  errors drawn from each image's W_i^-1, truth the testbed's truth point) with a blunder of
  k sigma on one image: the fraction of trials whose statistic fails against the noncentral
  chi-square prediction;
* :func:`blunder_study` -- the real testbed's measurements with a fraction of the images given
  blunders of 10-100 px in random directions: robust and final points against the clean
  subset's MIG, and the CE90/LE90 coverage of the final (inlier, Gaussian) covariance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from gtsam_mig.estimation.mig import GeopositionResult, geoposition
from gtsam_mig.estimation.robust import fit_diagnostics, geoposition_robust
from gtsam_mig.estimation.snooping import SEPARATION_GAP, block_statistics
from gtsam_mig.factors.losses import RobustLoss
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.io.projector_log import ProjectorLog
from gtsam_mig.plumbing.progress import Progress


def with_blunders(
    observations: Sequence[ImageObservation], images: Sequence[int], pixels: NDArray[np.float64], rng: np.random.Generator
) -> list[ImageObservation]:
    """`observations` with measurement offsets of `pixels` (one per image in `images`) in random directions."""
    blundered = list(observations)
    angles = rng.uniform(0.0, 2.0 * np.pi, len(images))
    for i, size, angle in zip(images, pixels, angles):
        o = blundered[i]
        offset = size * np.array([np.cos(angle), np.sin(angle)])
        blundered[i] = ImageObservation(o.sensor, o.measurement + offset, o.measurement_covariance, o.image_id)
    return blundered


@dataclass(frozen=True)
class FalseRejectionStudy:
    """Rejections among clean images: `rejected` of `tested` at level `alpha`, in subsets of
    a population of `population` images."""

    alpha: float
    n: int
    subsets: int
    tested: int
    rejected: int
    population: int

    @property
    def rate(self) -> float:
        return self.rejected / self.tested

    @property
    def z(self) -> float:
        """(rate - alpha) in binomial standard deviations of the population's own rate."""
        return (self.rate - self.alpha) / np.sqrt(self.alpha * (1.0 - self.alpha) / min(self.population, self.tested))

    @property
    def pooled_z(self) -> float:
        """(rate - alpha) in binomial standard deviations of `tested` independent images."""
        return (self.rate - self.alpha) / np.sqrt(self.alpha * (1.0 - self.alpha) / self.tested)


def false_rejection_study(
    testbed: ProjectorLog,
    n: int,
    subsets: int,
    alpha: float,
    loss: RobustLoss | str | None = "cauchy",
    seed: int = 9,
    progress: Progress | None = None,
    separation: float | None = SEPARATION_GAP,
) -> FalseRejectionStudy:
    """Robust MIG with snooping on `subsets` random clean n-subsets of the testbed.

    With the separability margin (the default, as :func:`geoposition_robust` has it) a clean
    image that fails its test is often not separable from the next one and stays in, so fewer
    than alpha of the images are rejected; ``separation=None`` measures the level of the tests
    themselves."""
    rng = np.random.default_rng(seed)
    bundle = ObservationSet(testbed.observations())
    rejected = 0
    for s in range(subsets):
        subset = bundle.subset(rng.choice(len(bundle), n, replace=False))
        rejected += len(geoposition_robust(subset, loss=loss, alpha=alpha, separation=separation).report.rejected)
        if progress is not None:
            progress(s + 1, subsets, "clean subsets")
    return FalseRejectionStudy(alpha, n, subsets, n * subsets, rejected, len(bundle))


@dataclass(frozen=True)
class PowerRow:
    """Detection of a k-sigma blunder on one image: predicted and observed fractions of trials."""

    k: float
    noncentrality: float
    predicted: float
    detected: float
    identified: float
    trials: int

    @property
    def binomial_sd(self) -> float:
        return float(np.sqrt(self.predicted * (1.0 - self.predicted) / self.trials))


def power_study(
    testbed: ProjectorLog,
    ks: Sequence[float],
    trials: int,
    alpha: float,
    images: Sequence[int] | None = None,
    seed: int = 10,
    progress: Progress | None = None,
) -> list[PowerRow]:
    """Monte Carlo power of the per-image test for a blunder of k sigma on the first image.

    The measurements are simulated on the testbed's linearized models: x_i = g_i(X_true) + e_i,
    e_i ~ N(0, W_i^-1), and image 0 gets b = k d / sqrt(d' W_0 d) along the sample axis d (a
    blunder of k sigma in the image's whitened norm). Each trial is a plain MIG (GTSAM) and the
    image's statistic through :func:`~gtsam_mig.estimation.robust.fit_diagnostics` and
    :func:`~gtsam_mig.estimation.snooping.block_statistics`. Prediction: T_0 ~ chi-square'(2, lambda) with
    lambda = b' W_0 Q_v,0 W_0 b, Q_v,0 = W_0^-1 - B_0 C^g B_0' (the residual's mean is
    Q_v,0 W_0 b). `detected`: T_0 fails at `alpha`; `identified`: it also has the largest
    failing statistic (the image snooping removes first).
    """
    rng = np.random.default_rng(seed)
    chosen = datasets.balanced_subset(10) if images is None else np.asarray(images)
    models = [o.sensor for o in testbed.observations(chosen)]
    truth = datasets.REFERENCE_TRUTH
    exact = [ImageObservation(m, m.project(truth[None, :]).image[0], image_id=str(i)) for i, m in enumerate(models)]
    clean_bundle = ObservationSet(exact)
    frame = LocalFrame.at(truth, testbed.crs)
    linearization = clean_bundle.linearize(frame, np.zeros(3))
    image_covariance = linearization.image_covariance
    weight = np.linalg.inv(image_covariance)
    b = linearization.ground_partials
    covariance = np.linalg.inv(linearization.normal_terms.sum(axis=0))
    q_v = image_covariance[0] - b[0] @ covariance @ b[0].T
    direction = np.array([1.0, 0.0]) / np.sqrt(weight[0, 0, 0])
    critical = stats.chi2.isf(alpha, 2)
    roots = np.linalg.cholesky(image_covariance)
    rows = []
    for done, k in enumerate(ks):
        blunder = k * direction
        noncentrality = float(blunder @ weight[0] @ q_v @ weight[0] @ blunder)
        detected = identified = 0
        for _ in range(trials):
            noise = np.einsum("nij,nj->ni", roots, rng.normal(size=(len(exact), 2)))
            noise[0] += blunder
            trial = ObservationSet([ImageObservation(o.sensor, o.measurement + e, image_id=o.image_id)
                                    for o, e in zip(exact, noise)])
            result = geoposition(trial, truth, crs=testbed.crs)
            d = fit_diagnostics(trial, result)
            t = block_statistics(d.residuals, d.measurement_covariances, d.explained_covariances).statistic
            if t[0] > critical:
                detected += 1
                identified += int(np.argmax(t) == 0)
        rows.append(PowerRow(
            k=float(k),
            noncentrality=noncentrality,
            predicted=float(stats.ncx2.sf(critical, 2, noncentrality)),
            detected=detected / trials,
            identified=identified / trials,
            trials=trials,
        ))
        if progress is not None:
            progress(done + 1, len(ks), f"k = {k:g}")
    return rows


@dataclass(frozen=True)
class BlunderStudy:
    """Per-subset outcomes of :func:`blunder_study`.

    Attributes
    ----------
    differences : dict of (subsets, 3)
        ENU metres from the clean subset's MIG point to the Hourglass start ('seed'), the plain
        MIG of the blundered data ('plain'), the robust point ('robust'), the final inlier fit
        ('final') and the oracle: MIG of the clean images less the blundered ones ('oracle'),
        the best any rejection could do.
    clean_covariance : (subsets, 3, 3)
        C^g of the clean subset's MIG (ENU m^2).
    coverage_ce90, coverage_le90 : dict of (subsets,) bool
        Whether the true error lies inside the result's own CE90 / LE90, for the clean MIG,
        the plain MIG of the blundered data and the final inlier fit.
    blunder_pixels, blunder_sigmas : (subsets, m)
        Each blunder's size in pixels and in its image's sigmas, sqrt(b' W_i b).
    blunder_rejected : (subsets, m) bool
    false_rejections : (subsets,) int
        Rejected images that were not blundered.
    """

    n: int
    blundered: int
    alpha: float
    differences: dict[str, NDArray[np.float64]]
    clean_covariance: NDArray[np.float64]
    coverage_ce90: dict[str, NDArray[np.bool_]]
    coverage_le90: dict[str, NDArray[np.bool_]]
    blunder_pixels: NDArray[np.float64]
    blunder_sigmas: NDArray[np.float64]
    blunder_rejected: NDArray[np.bool_]
    false_rejections: NDArray[np.intp]

    def mahalanobis(self, name: str) -> NDArray[np.float64]:
        """sqrt(d' C_clean^-1 d) per subset."""
        d = self.differences[name]
        return np.sqrt(np.einsum("si,si->s", d, np.linalg.solve(self.clean_covariance, d[:, :, None])[:, :, 0]))

    def worst_axis(self, name: str) -> NDArray[np.float64]:
        """max over E, N, U of |d_k| / sigma_k (clean) per subset."""
        sigmas = np.sqrt(np.diagonal(self.clean_covariance, axis1=1, axis2=2))
        return np.max(np.abs(self.differences[name]) / sigmas, axis=1)

    @property
    def all_found(self) -> NDArray[np.bool_]:
        """Subsets in which every blunder was rejected."""
        return self.blunder_rejected.all(axis=1)

    @property
    def precision(self) -> float:
        found = int(self.blunder_rejected.sum())
        total = found + int(self.false_rejections.sum())
        return found / total if total else 1.0

    @property
    def recall(self) -> float:
        return float(self.blunder_rejected.mean())


def _covered(result: GeopositionResult, truth: NDArray[np.float64], crs) -> tuple[bool, bool]:
    error = -result.frame.from_crs(truth, crs)
    return bool(np.hypot(error[0], error[1]) <= result.ce90), bool(abs(error[2]) <= result.le90)


def blunder_study(
    testbed: ProjectorLog,
    n: int,
    subsets: int,
    fraction: float = 0.1,
    pixels: tuple[float, float] = (10.0, 100.0),
    alpha: float = 0.001,
    loss: RobustLoss | str | None = "cauchy",
    seed: int = 11,
    progress: Progress | None = None,
) -> BlunderStudy:
    """MIG of random n-subsets with round(fraction n) images blundered by U(pixels) px."""
    rng = np.random.default_rng(seed)
    everything = ObservationSet(testbed.observations())
    truth, crs = datasets.REFERENCE_TRUTH, testbed.crs
    m = int(round(fraction * n))
    differences: dict[str, list] = {k: [] for k in ("seed", "plain", "robust", "final", "oracle")}
    ce90: dict[str, list[bool]] = {"clean": [], "plain": [], "final": []}
    le90: dict[str, list[bool]] = {"clean": [], "plain": [], "final": []}
    covariances, pixels_all, sigmas_all, found, false = [], [], [], [], []
    for s in range(subsets):
        chosen = rng.choice(len(everything), n, replace=False)
        clean_bundle = everything.subset(chosen)
        bad = rng.choice(n, m, replace=False)
        sizes = rng.uniform(*pixels, m)
        blundered = ObservationSet(with_blunders(clean_bundle.observations, bad, sizes, rng))
        clean = geoposition(clean_bundle, crs=crs)
        plain = geoposition(blundered, crs=crs)
        robust = geoposition_robust(blundered, loss=loss, alpha=alpha, crs=crs)
        oracle = geoposition(clean_bundle.subset(np.setdiff1d(np.arange(n), bad)), crs=crs)
        covariances.append(clean.covariance_enu)
        for name, point in (("seed", robust.initial_point), ("plain", plain.point),
                            ("robust", robust.robust_point), ("final", robust.result.point),
                            ("oracle", oracle.point)):
            differences[name].append(clean.frame.from_crs(point, crs))
        offsets = blundered.measurements[bad] - clean_bundle.measurements[bad]
        weights = np.linalg.inv(clean_bundle.linearize(clean.frame, np.zeros(3)).image_covariance[bad])
        rejected = {r.index for r in robust.report.rejected}
        pixels_all.append(sizes)
        sigmas_all.append(np.sqrt(np.einsum("mi,mij,mj->m", offsets, weights, offsets)))
        found.append([i in rejected for i in bad])
        false.append(len(rejected - set(bad.tolist())))
        for name, result in (("clean", clean), ("plain", plain), ("final", robust.result)):
            horizontal, vertical = _covered(result, truth, crs)
            ce90[name].append(horizontal)
            le90[name].append(vertical)
        if progress is not None:
            progress(s + 1, subsets, "blundered subsets")
    return BlunderStudy(
        n=n,
        blundered=m,
        alpha=alpha,
        differences={k: np.array(v) for k, v in differences.items()},
        clean_covariance=np.array(covariances),
        coverage_ce90={k: np.array(v) for k, v in ce90.items()},
        coverage_le90={k: np.array(v) for k, v in le90.items()},
        blunder_pixels=np.array(pixels_all).reshape(subsets, m),
        blunder_sigmas=np.array(sigmas_all).reshape(subsets, m),
        blunder_rejected=np.array(found, dtype=bool).reshape(subsets, m),
        false_rejections=np.array(false),
    )
