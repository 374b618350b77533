"""Monte-Carlo proof that MIG's error estimate is honest for correlated images, and what assuming
independence costs (issue 18; :mod:`gtsam_mig.geometry.correlation`).

On the physical synthetic testbed (:mod:`gtsam_mig.experiments.synthetic`: ten WorldView-1-like
images, 100 perturbations each) the parameter errors of the n images are drawn *jointly* from a
correlation model instead of independently:

* ``rho=R``: the perturbations of one real image share a fraction R of each parameter's error
  (:meth:`~gtsam_mig.geometry.correlation.JointParameterCovariance.same_pass`), R in {0, 0.1, 0.5, 0.9};
* ``csm``: CSM 3.0.3's four-parameter temporal model over a simulated pass: each stereo pair of
  the testbed is one pass, its forward image's perturbations taken 0.2 s apart from t = 0 and its
  aft image's from t = 90 s; ephemeris parameters correlate with a = 0.95, alpha = 0.5, beta = 0.5,
  tau = 300 s, attitude parameters with a = 0.9, alpha = 0.2, beta = 1, tau = 20 s (each parameter
  its own group, so the image's C_p stays the paper's). Passes are days apart: uncorrelated.

Each trial's MIG estimate is its first-order propagation X_hat - X = -G A delta through the
testbed linearised at the truth point (B_i, A_i of the truth models; G = C^g B' Sigma^-1 the GLS
gain of the fit): the physical MIG of a perturbed set is this to well under a millimetre
(:func:`nonlinear_check`, run by the tests). Two estimators see the same draws: MIG with the
correlation *declared* (Sigma the joint, reported C^g = (B' Sigma^-1 B)^-1) and MIG with
independence *assumed* (today's W_i, reported (sum B_i' W_i B_i)^-1). Per n in {10, 100, 1000} and
model: CE90 / LE90 coverage (fraction of trials inside the reported CE90 / LE90), the mean
Mahalanobis d^2 = e' C_reported^-1 e (3 when honest), reported and true CE90 (true from G Sigma G'),
the covariance floor and the effective number of images
(:mod:`gtsam_mig.estimation.correlation_floor`).
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import linalg

from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.correlation_floor import CorrelationDiagnostic
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.experiments.synthetic import N_PER_BASE, SyntheticTestbed, balanced_indices
from gtsam_mig.geodesy.frames import ECEF, LocalFrame
from gtsam_mig.geometry.correlation import FourParameterCorrelation, JointParameterCovariance, ParameterGroup
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import InputError, MigError
from gtsam_mig.plumbing.progress import Progress

#: The models of the module docstring.
RHOS = (0.0, 0.1, 0.5, 0.9)
EPHEMERIS_MODEL = FourParameterCorrelation(a=0.95, alpha=0.5, beta=0.5, tau=300.0)
ATTITUDE_MODEL = FourParameterCorrelation(a=0.9, alpha=0.2, beta=1.0, tau=20.0)
#: The simulated pass: seconds between a base image's perturbations, and from forward to aft image.
PERTURBATION_INTERVAL = 0.2
STEREO_INTERVAL = 90.0
#: Trials drawn per block (memory: block x n x 18 doubles).
BLOCK = 250


@dataclass(frozen=True)
class CorrelationExperimentConfig:
    """What to run: the sizes, the models, the trials and the seed."""

    sizes: tuple[int, ...] = (10, 100, 1000)
    models: tuple[str, ...] = tuple(f"rho={r:g}" for r in RHOS) + ("csm",)
    trials: int = 10000
    seed: int = 18

    @classmethod
    def quick(cls) -> CorrelationExperimentConfig:
        return cls(sizes=(10, 50), models=("rho=0", "rho=0.5", "csm"), trials=1000)


@dataclass(frozen=True)
class CoverageRow:
    """One (model, n, estimator) cell of the table.

    Attributes
    ----------
    model : str
    n : int
    declared : bool
        True: MIG with the correlation declared; False: independence assumed.
    trials : int
    ce90_coverage, le90_coverage : float
        Fractions of trials inside the reported CE90 / LE90 (0.90 when honest).
    mean_d2 : float
        Mean squared Mahalanobis distance of the error under the reported covariance (3 when honest).
    reported_ce90, true_ce90, empirical_ce90 : float
        CE90 (m) of the reported covariance, of the true G Sigma G', and the trials' 90th percentile.
    reported_le90, true_le90 : float
    floor_ce90 : float
        CE90 of the covariance floor (0 for independent images).
    effective_images : float
    """

    model: str
    n: int
    declared: bool
    trials: int
    ce90_coverage: float
    le90_coverage: float
    mean_d2: float
    reported_ce90: float
    true_ce90: float
    empirical_ce90: float
    reported_le90: float
    true_le90: float
    floor_ce90: float
    effective_images: float


def joint_covariance(testbed: SyntheticTestbed, indices: NDArray[np.intp], model: str) -> JointParameterCovariance:
    """The joint C_p of the testbed images at `indices` under `model` (module docstring)."""
    models = [testbed.perturbed_model(int(i)) for i in indices]
    covariances = [m.parameter_covariance for m in models]
    ids = [f"{int(i)}" for i in indices]
    base = np.asarray(indices) // N_PER_BASE
    if model.startswith("rho="):
        return JointParameterCovariance.same_pass(covariances, [int(b) for b in base], float(model[4:]), ids)
    if model == "csm":
        sensors = [f"pass {int(b) // 2}" for b in base]  # a stereo pair is one pass
        times = [STEREO_INTERVAL * (int(b) % 2) + PERTURBATION_INTERVAL * (int(i) % N_PER_BASE) for b, i in zip(base, indices)]
        groups = [ParameterGroup((m,), EPHEMERIS_MODEL) for m in range(9)] + [ParameterGroup((m,), ATTITUDE_MODEL) for m in range(9, 18)]
        return JointParameterCovariance.temporal(covariances, sensors, times, groups, ids)
    raise InputError(f"unknown correlation model {model!r}: use 'rho=R' or 'csm'")


def parameter_roots(joint: JointParameterCovariance) -> list[tuple[NDArray[np.intp], NDArray[np.float64]]]:
    """(rows, L) covering the stacked parameter vector (n k) of images with equal k: L L' is the
    joint's block on `rows` -- each independent image's own C_p, each correlation group split
    into its :attr:`~gtsam_mig.geometry.correlation.CorrelationGroup.components`."""
    sizes = {len(c) for c in joint.covariances}
    if len(sizes) != 1:
        raise InputError("drawing needs images with the same number of parameters")
    k = sizes.pop()
    roots = [(i * k + np.arange(k), _root(joint.covariances[i])) for i in np.flatnonzero(joint.group_index < 0)]
    for group in joint.groups:
        rows = (group.images[:, None] * k + np.arange(k)[None, :]).ravel()
        roots.extend((rows[c], _root(group.matrix[np.ix_(c, c)])) for c in group.components)
    return roots


def draw_parameter_errors(joint: JointParameterCovariance, rng: np.random.Generator, trials: int,
                          roots: list[tuple[NDArray[np.intp], NDArray[np.float64]]] | None = None) -> NDArray[np.float64]:
    """Joint draws delta = L z of the n images' parameter errors, (trials, n, k)."""
    roots = parameter_roots(joint) if roots is None else roots
    k = len(joint.covariances[0])
    out = np.empty((trials, len(joint) * k))
    for rows, root in roots:
        out[:, rows] = rng.standard_normal((trials, len(rows))) @ root.T
    return out.reshape(trials, len(joint), k)


def _root(covariance: NDArray[np.float64]) -> NDArray[np.float64]:
    """R with R R' = covariance: Cholesky, or the PSD eigen-root when it is singular."""
    try:
        return linalg.cholesky(covariance, lower=True)
    except linalg.LinAlgError:
        w, v = np.linalg.eigh(covariance)
        return v * np.sqrt(np.clip(w, 0.0, None))


@dataclass
class _Setup:
    """One (n, model): the linearisation at truth and the two estimators' gains and covariances."""

    joint: JointParameterCovariance
    sensor_partials: NDArray[np.float64]  # (n, 2, k)
    roots: list[tuple[NDArray[np.intp], NDArray[np.float64]]]
    gains: dict[bool, NDArray[np.float64]] = field(default_factory=dict)  # (3, n, 2) per declared
    reported: dict[bool, NDArray[np.float64]] = field(default_factory=dict)
    true: dict[bool, NDArray[np.float64]] = field(default_factory=dict)
    diagnostic: CorrelationDiagnostic | None = None


def _setup(testbed: SyntheticTestbed, n: int, model: str) -> _Setup:
    indices = balanced_indices(n)
    truth = [ImageObservation(testbed.truth_model(int(i)), testbed.measurements[int(i)]) for i in indices]
    bundle = ObservationSet(truth)
    frame = LocalFrame(testbed.truth_ecef)
    linearization = bundle.linearize(frame, np.zeros(3))
    joint = joint_covariance(testbed, indices, model)
    joined = joint.linearize(linearization)
    setup = _Setup(joint, np.array(linearization.sensor_partials), parameter_roots(joint))
    declared = np.linalg.inv(joined.normal)
    setup.gains[True] = np.einsum("ij,nkj->ink", declared, joined.weighted_partials)
    setup.reported[True] = declared
    independent = np.linalg.inv(linearization.normal_terms.sum(axis=0))
    weighted = np.einsum("nji,njk->nik", linearization.whitener, linearization.whitened_partials)  # W_i B_i
    setup.gains[False] = np.einsum("ij,nkj->ink", independent, weighted)
    setup.reported[False] = independent
    for declared_, gain in setup.gains.items():
        setup.true[declared_] = _true_covariance(gain, joined)
    setup.diagnostic = CorrelationDiagnostic.from_linearization(joined, declared)
    return setup


def _true_covariance(gain: NDArray[np.float64], joined) -> NDArray[np.float64]:
    """G Sigma G' with Sigma the joint image covariance (block diagonal by group)."""
    base = joined.base
    alone = joined.independent
    out = np.einsum("ina,nab,jnb->ij", gain[:, alone], base.image_covariance[alone], gain[:, alone])
    for group, sigma in zip(joined.joint.groups, joined.covariances):
        g = gain[:, group.images].reshape(3, -1)
        out += g @ sigma @ g.T
    return 0.5 * (out + out.T)


def run_cell(setup: _Setup, rng: np.random.Generator, trials: int) -> dict[bool, NDArray[np.float64]]:
    """The two estimators' ENU errors (trials, 3) for joint draws delta = L z of the parameter
    errors (:func:`draw_parameter_errors`, the same z): X_hat - X = -G A delta = -(G A L) z, so
    the (3 x n k) maps are formed once and delta itself is never stored."""
    maps = {}
    for declared, gain in setup.gains.items():
        ga = -np.einsum("jia,iak->jik", gain, setup.sensor_partials).reshape(3, -1)  # -G A, (3, n k)
        maps[declared] = [ga[:, rows] @ root for rows, root in setup.roots]
    errors = {declared: np.zeros((trials, 3)) for declared in maps}
    for start in range(0, trials, BLOCK):
        block = slice(start, min(start + BLOCK, trials))
        for c, (rows, _) in enumerate(setup.roots):
            z = rng.standard_normal((block.stop - block.start, len(rows)))
            for declared in maps:
                errors[declared][block] += z @ maps[declared][c].T
    return errors


def coverage_row(model: str, n: int, declared: bool, errors: NDArray[np.float64], setup: _Setup) -> CoverageRow:
    reported, true = setup.reported[declared], setup.true[declared]
    ce90, le90 = accuracy.ce90(reported[:2, :2]), accuracy.le90(reported[2, 2])
    horizontal = np.linalg.norm(errors[:, :2], axis=1)
    d2 = np.einsum("ti,ij,tj->t", errors, np.linalg.inv(reported), errors)
    diagnostic = setup.diagnostic
    return CoverageRow(
        model=model, n=n, declared=declared, trials=len(errors),
        ce90_coverage=float(np.mean(horizontal <= ce90)),
        le90_coverage=float(np.mean(np.abs(errors[:, 2]) <= le90)),
        mean_d2=float(d2.mean()),
        reported_ce90=ce90, true_ce90=accuracy.ce90(true[:2, :2]), empirical_ce90=float(np.quantile(horizontal, 0.9)),
        reported_le90=le90, true_le90=accuracy.le90(true[2, 2]),
        floor_ce90=float(diagnostic.floor_ce90 or 0.0), effective_images=diagnostic.effective_images,
    )


def run(config: CorrelationExperimentConfig = CorrelationExperimentConfig(), progress: Progress | None = None,
        testbed: SyntheticTestbed | None = None) -> list[CoverageRow]:
    """The table of the module docstring, one row per (model, n, estimator)."""
    if config.trials < 1:
        raise InputError(f"trials must be positive, got {config.trials}")
    testbed = testbed or SyntheticTestbed.generate()
    rng = np.random.default_rng(config.seed)
    rows = []
    cells = [(m, n) for m in config.models for n in config.sizes]
    for done, (model, n) in enumerate(cells):
        if progress:
            progress(done, len(cells), f"{model}, n = {n}")
        setup = _setup(testbed, n, model)
        errors = run_cell(setup, rng, config.trials)
        rows.extend(coverage_row(model, n, declared, errors[declared], setup) for declared in (True, False))
    if progress:
        progress(len(cells), len(cells), "done")
    return rows


def nonlinear_check(testbed: SyntheticTestbed, n: int, model: str, trials: int, seed: int = 0) -> float:
    """Largest distance (m) between the first-order error of :func:`run_cell` and the physical
    MIG (:func:`~gtsam_mig.estimation.mig.geoposition` on the perturbed pushbroom models, with
    the correlation declared) over `trials` joint draws."""
    setup = _setup(testbed, n, model)
    indices = balanced_indices(n)
    rng = np.random.default_rng(seed)
    frame = LocalFrame(testbed.truth_ecef)
    worst = 0.0
    for _ in range(trials):
        state = rng.bit_generator.state
        linear = run_cell(setup, rng, 1)[True][0]
        rng.bit_generator.state = state
        delta = draw_parameter_errors(setup.joint, rng, 1, setup.roots)[0]
        observations = [
            ImageObservation(testbed.truth_model(int(i)).with_parameters(testbed.truth_parameters[int(i)] + d),
                             testbed.measurements[int(i)], image_id=f"{int(i)}")
            for i, d in zip(indices, delta)
        ]
        result = geoposition(observations, testbed.truth_ecef, crs=ECEF, correlation=setup.joint)
        worst = max(worst, float(np.linalg.norm(frame.from_ecef(result.point_ecef) - linear)))
    return worst


def table_markdown(rows: list[CoverageRow]) -> str:
    """The README table: declared and assumed side by side per (model, n)."""
    lines = [
        ("| model | n | n_eff | floor CE90 (m) | declared: CE90 / LE90 coverage, mean d^2 | reported = true CE90 (m) "
         "| independence assumed: CE90 / LE90 coverage, mean d^2 | reported CE90 (m) | true CE90 (m) |"),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    by_key = {(r.model, r.n, r.declared): r for r in rows}
    for (model, n, declared), d in by_key.items():
        if not declared:
            continue
        a = by_key[(model, n, False)]
        lines.append(
            f"| {model} | {n} | {d.effective_images:.1f} | {d.floor_ce90:.3f} | "
            f"{d.ce90_coverage:.3f} / {d.le90_coverage:.3f}, {d.mean_d2:.2f} | {d.reported_ce90:.3f} = {d.true_ce90:.3f} | "
            f"{a.ce90_coverage:.3f} / {a.le90_coverage:.3f}, {a.mean_d2:.2f} | {a.reported_ce90:.3f} | {a.true_ce90:.3f} |"
        )
    return "\n".join(lines)


def write_outputs(rows: list[CoverageRow], out: str | Path, with_figure: bool = True) -> list[Path]:
    """correlation.csv, correlation.md and (with matplotlib) correlation_ce90.png in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "correlation.csv", out / "correlation.md"]
    with written[0].open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(asdict(rows[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in rows)
    written[1].write_text(table_markdown(rows) + "\n")
    if with_figure:
        written.append(plot_ce90(rows, out / "correlation_ce90.png"))
    return written


def plot_ce90(rows: list[CoverageRow], path: Path) -> Path:
    """Reported and true CE90 against n per model, with the floor (needs the ``plots`` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise MigError("the figure needs matplotlib: pip install gtsam-mig[plots]") from exc
    models = list(dict.fromkeys(r.model for r in rows))
    fig, axes = plt.subplots(1, len(models), figsize=(3.2 * len(models), 3.4), sharey=True, squeeze=False)
    for ax, model in zip(axes[0], models):
        def series(declared: bool, key: Callable[[CoverageRow], float], m: str = model) -> tuple[list[int], list[float]]:
            chosen = sorted((r for r in rows if r.model == m and r.declared == declared), key=lambda r: r.n)
            return [r.n for r in chosen], [key(r) for r in chosen]

        ax.plot(*series(True, lambda r: r.reported_ce90), "o-", color="C0", label="declared: reported")
        ax.plot(*series(True, lambda r: r.empirical_ce90), "x", color="C0", label="declared: Monte Carlo")
        ax.plot(*series(False, lambda r: r.reported_ce90), "s--", color="C3", label="independent: reported")
        ax.plot(*series(False, lambda r: r.empirical_ce90), "+", color="C3", ms=9, label="independent: Monte Carlo")
        floor = [(n, f) for n, f in zip(*series(True, lambda r: r.floor_ce90)) if f > 0]  # rho = 0: none
        if floor:
            ax.plot(*zip(*floor), ":", color="k", label="floor")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(model)
        ax.set_xlabel("n images")
    axes[0][0].set_ylabel("CE90 (m)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

