"""The experiments of Settergren & Merickel (2017), sec 2.3 and 3.3-3.6, on the 1000-image testbed.

Subset experiment (Figures 1-5): for every n in {4, ..., 100, 105, ..., 995} draw k = 100 random
n-subsets of the 1000 images; run MIG and Hourglass on each; keep errors vs truth, predicted
covariance, CE90/LE90, reference variance and the Hourglass degeneracy report.

Self-projected covariance (Figure 6): for n in {100, 200, 400}, r = 100 times, draw an n-set, run
MIG on it, then k = 100 subsets of size m = n/4 with MIG and Hourglass and project their spread
with eq (18).

Hourglass sweeps horizontal planes, as the paper and its authors' code do
(``ExperimentConfig(rotate=True)``, ``gtsam-mig experiment --rotate``: planes perpendicular to
the mean ray).

``gtsam-mig experiment`` runs both, writes ``subsets.csv``, ``self_projected.csv``,
``summary.md`` and ``figure1.png`` .. ``figure6.png``.
"""

from __future__ import annotations

import csv
import time
import warnings
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.hourglass import HourglassResult, sweep
from gtsam_mig.estimation.mig import GeopositionResult, geoposition
from gtsam_mig.estimation.self_projected import self_projected_covariance
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.plumbing import distributed
from gtsam_mig.plumbing.errors import MigError
from gtsam_mig.plumbing.progress import Progress

#: The paper's subset sizes (sec 2.3).
PAPER_SIZES = tuple(range(4, 101)) + tuple(range(105, 1000, 5))
#: The paper's degeneracy count: 26 of 27,600 Hourglass computations, all at n <= 8 (sec 3.4).
PAPER_DEGENERACIES = {4: 16, 5: 7, 6: 1, 7: 1, 8: 1}


@dataclass(frozen=True)
class ExperimentConfig:
    """What to run; the defaults are the paper's."""

    sizes: tuple[int, ...] = PAPER_SIZES
    k: int = 100
    self_projected_sizes: tuple[int, ...] = (100, 200, 400)
    repetitions: int = 100
    subsamples: int = 100
    seed: int = 2017
    workers: int = 2
    #: Hourglass planes perpendicular to the mean ray instead of the paper's horizontal ones.
    rotate: bool = False

    @classmethod
    def quick(cls, workers: int = 1) -> ExperimentConfig:
        """A small run for tests and a first look (seconds; one process is faster than two here,
        as starting a worker and loading the testbed in it costs more than the whole run)."""
        return cls(
            sizes=(4, 5, 8, 20, 100, 500, 995), k=12, self_projected_sizes=(100,), repetitions=3, subsamples=12,
            workers=workers,
        )


@dataclass(frozen=True)
class SubsetRow:
    """One n-subset: MIG and Hourglass (errors vs truth in UTM 11N metres; covariance in ENU)."""

    n: int
    subset: int
    mig_dx: float
    mig_dy: float
    mig_dz: float
    east: float
    north: float
    up: float
    cov_ee: float
    cov_en: float
    cov_eu: float
    cov_nn: float
    cov_nu: float
    cov_uu: float
    ce90: float
    le90: float
    refvar: float
    refvar_p: float
    iterations: int
    converged: bool
    hg_x: float
    hg_y: float
    hg_z: float
    hg_dx: float
    hg_dy: float
    hg_dz: float
    hg_minima: int
    hg_ambiguity: float


@dataclass(frozen=True)
class SelfProjectedRow:
    """One repetition of the self-projected covariance experiment (ENU variances, m^2)."""

    n: int
    repetition: int
    m: int
    mig_var_e: float
    mig_var_n: float
    mig_var_u: float
    sp_mig_var_e: float
    sp_mig_var_n: float
    sp_mig_var_u: float
    sp_hg_var_e: float
    sp_hg_var_n: float
    sp_hg_var_u: float


@dataclass
class ExperimentResults:
    """Everything one run produced."""

    config: ExperimentConfig
    subsets: list[SubsetRow]
    self_projected: list[SelfProjectedRow]
    full: GeopositionResult
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)


class _Testbed:
    """The 1000 images stacked once per process, with their logged rays and the truth frame."""

    def __init__(self) -> None:
        log = datasets.reference_testbed()
        self.crs = log.crs
        self.observations = ObservationSet(log.observations())
        self.truth_frame = LocalFrame.at(datasets.REFERENCE_TRUTH, log.crs)
        # the logged rays in ENU at the truth, once: Hourglass then needs no pyproj per subset
        self.upper, self.lower = log.ray_bundle().in_frame(self.truth_frame)

    def locate(self, indices: NDArray[np.intp], rotate: bool = False) -> tuple[GeopositionResult, HourglassResult]:
        """MIG seeded by Hourglass on the images at `indices`; the Hourglass point in UTM."""
        glass = sweep(self.upper[indices], self.lower[indices], rotate)
        glass = replace(glass, point=self.truth_frame.to_crs(glass.point, self.crs), crs=self.crs)
        return geoposition(self.observations.subset(indices), glass.point, crs=self.crs), glass


_TESTBED: _Testbed | None = None


def _testbed() -> _Testbed:
    global _TESTBED
    if _TESTBED is None:
        _TESTBED = _Testbed()
    return _TESTBED


def _subset_task(n: int, k: int, seed: int, rotate: bool) -> list[SubsetRow]:
    bed = _testbed()
    rng = np.random.default_rng([seed, n])
    rows = []
    for j in range(k):
        indices = np.sort(rng.choice(len(bed.observations), n, replace=False))
        result, glass = bed.locate(indices, rotate)
        error = result.point - datasets.REFERENCE_TRUTH
        enu = bed.truth_frame.from_crs(result.point, bed.crs)
        c = result.covariance_enu
        hg_error = glass.point - datasets.REFERENCE_TRUTH
        rows.append(
            SubsetRow(
                n, j, *error, *enu, c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2],
                result.ce90, result.le90, result.reference_variance.value, result.reference_variance.p_value,
                result.iterations, result.converged, *glass.point, *hg_error, glass.n_minima, glass.ambiguity,
            )
        )
    return rows


def _run_task(function: Callable, args: tuple) -> Any:
    """One experiment task on a worker (the task functions are module-level, so they pickle)."""
    return function(*args)


def _self_projected_task(n: int, repetition: int, subsamples: int, seed: int, rotate: bool) -> SelfProjectedRow:
    bed = _testbed()
    rng = np.random.default_rng([seed, n, repetition])
    images = np.sort(rng.choice(len(bed.observations), n, replace=False))
    full, _ = bed.locate(images, rotate)
    m = n // 4
    mig_points, hg_points = [], []
    for _ in range(subsamples):
        chosen = images[np.sort(rng.choice(n, m, replace=False))]
        result, glass = bed.locate(chosen, rotate)
        mig_points.append(result.point)
        hg_points.append(glass.point)
    to_enu = full.frame.from_crs
    sp_mig = np.diag(self_projected_covariance(to_enu(np.array(mig_points), bed.crs), m, n))
    sp_hg = np.diag(self_projected_covariance(to_enu(np.array(hg_points), bed.crs), m, n))
    return SelfProjectedRow(n, repetition, m, *np.diag(full.covariance_enu), *sp_mig, *sp_hg)


def run(
    config: ExperimentConfig = ExperimentConfig(),
    progress: Progress | None = None,
    *,
    scheduler: str | None = None,
    client: Any = None,
) -> ExperimentResults:
    """Run the subset and self-projected experiments.

    With `config.workers` > 1 the tasks run on an embedded Dask ``LocalCluster`` of that many
    processes (one process, with a warning, when dask is not installed); `scheduler` (an
    address) or `client` run them on an existing cluster (:mod:`gtsam_mig.plumbing.distributed`). Every
    task is seeded, so the results do not depend on where it ran.

    `progress` is called once before the first task (the testbed and the workers take a few
    seconds to start) and after each task.
    """
    started = time.perf_counter()
    tasks: list[tuple[Callable, tuple, str]] = [
        (_subset_task, (n, config.k, config.seed, config.rotate), f"n={n}") for n in config.sizes
    ]
    tasks += [
        (_self_projected_task, (n, r, config.subsamples, config.seed, config.rotate), f"self-projected n={n}")
        for n in config.self_projected_sizes
        for r in range(config.repetitions)
    ]
    workers = config.workers
    if client is None and scheduler is None and workers > 1 and not distributed.dask_available():
        warnings.warn("dask.distributed is not installed (pip install gtsam-mig[dask]): running in one process",
                      RuntimeWarning, stacklevel=2)
        workers = 1
    labels = [label for _, _, label in tasks]
    local = client is None and scheduler is None and workers <= 1
    if progress:
        progress(0, len(tasks), "loading the testbed" if local else "starting the Dask workers")
    if not local:
        with nullcontext(client) if client is not None else distributed.dask_client(scheduler, workers) as cluster:
            outputs = distributed.map_tasks(cluster, _run_task, [(function, args) for function, args, _ in tasks],
                                            labels, progress)
    else:
        outputs = []
        for done, (function, args, label) in enumerate(tasks, 1):
            outputs.append(function(*args))
            if progress:
                progress(done, len(tasks), label)
    subsets = sorted((row for out in outputs if isinstance(out, list) for row in out), key=lambda r: (r.n, r.subset))
    projected = sorted((out for out in outputs if isinstance(out, SelfProjectedRow)), key=lambda r: (r.n, r.repetition))
    bed = _testbed()
    full, _ = bed.locate(np.arange(len(bed.observations)), config.rotate)
    return ExperimentResults(config, subsets, projected, full, time.perf_counter() - started)


@dataclass(frozen=True)
class SizeSummary:
    """Per-n statistics over the k subsets (arrays indexed like :attr:`n`)."""

    n: NDArray[np.int_]
    mean_error: NDArray[np.float64]            # (sizes, 3) MIG, UTM
    mean_hg_error: NDArray[np.float64]         # (sizes, 3) Hourglass, UTM
    predicted_ce90: NDArray[np.float64]        # mean over subsets
    predicted_le90: NDArray[np.float64]
    measured_ce90: NDArray[np.float64]         # 90th percentile of the horizontal error vs truth, with FPC
    measured_le90: NDArray[np.float64]
    measured_ce90_full: NDArray[np.float64]    # the same against the full-set estimate (NaN if not given)
    measured_le90_full: NDArray[np.float64]
    fpc: NDArray[np.float64]                   # sqrt((N - 1) / (N - n))
    within_ce90: NDArray[np.float64]           # fraction with horizontal error <= its predicted CE90
    within_le90: NDArray[np.float64]
    mean_refvar: NDArray[np.float64]
    degenerate: NDArray[np.int_]               # Hourglass bundles with several minima


def summarize(rows: Sequence[SubsetRow], population: int = 1000, full_enu: NDArray[np.float64] | None = None) -> SizeSummary:
    """The per-n statistics behind Figures 2-4 and the calibration table.

    The finite-population correction sqrt((N - 1) / (N - n)) (the paper's [15]) holds for the
    deviation of an n-subset's estimate from the full set's (the population mean), not for its
    error against truth: that error also carries the one fixed full-set error, which the
    correction blows up as n -> N (x 14 at n = 995). With `full_enu` (the full-set MIG point in
    the rows' ENU frame) the measured CE90/LE90 are also computed against it.
    """
    by_n: dict[int, list[SubsetRow]] = {}
    for row in rows:
        by_n.setdefault(row.n, []).append(row)
    sizes = np.array(sorted(by_n))
    stats = []
    for n in sizes:
        group = by_n[n]
        mig = np.array([[r.mig_dx, r.mig_dy, r.mig_dz] for r in group])
        hg = np.array([[r.hg_dx, r.hg_dy, r.hg_dz] for r in group])
        horizontal = np.hypot([r.east for r in group], [r.north for r in group])
        vertical = np.abs([r.up for r in group])
        ce, le = np.array([r.ce90 for r in group]), np.array([r.le90 for r in group])
        fpc = np.sqrt((population - 1) / (population - n))
        if full_enu is None:
            against_full = (np.nan, np.nan)
        else:
            enu = np.array([[r.east, r.north, r.up] for r in group]) - full_enu
            horizontal_full, vertical_full = np.hypot(enu[:, 0], enu[:, 1]), np.abs(enu[:, 2])
            against_full = (np.quantile(horizontal_full, 0.9) * fpc, np.quantile(vertical_full, 0.9) * fpc)
        stats.append(
            (
                mig.mean(axis=0), hg.mean(axis=0), ce.mean(), le.mean(),
                np.quantile(horizontal, 0.9) * fpc, np.quantile(vertical, 0.9) * fpc, *against_full, fpc,
                np.mean(horizontal <= ce), np.mean(vertical <= le),
                np.mean([r.refvar for r in group]), sum(r.hg_minima > 1 for r in group),
            )
        )
    columns = list(zip(*stats))
    return SizeSummary(sizes, *(np.array(c) for c in columns))


def full_set_enu(results: ExperimentResults) -> NDArray[np.float64]:
    """The full-set MIG point in the subset rows' ENU frame (at the truth)."""
    crs = results.full.crs
    return LocalFrame.at(datasets.REFERENCE_TRUTH, crs).from_crs(results.full.point, crs)


def write_csv(rows: Sequence, path: Path) -> None:
    """One row per record, header from the dataclass fields; floats at full precision (repr)."""
    if not rows:
        raise MigError("nothing to write")
    names = [f.name for f in fields(rows[0])]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        for row in rows:
            writer.writerow([repr(float(v)) if isinstance(v, float) else int(v) if isinstance(v, bool) else v for v in asdict(row).values()])


def summary_markdown(results: ExperimentResults) -> str:
    """Degeneracies per n, calibration and the figures' key numbers, as markdown."""
    s = summarize(results.subsets, full_enu=full_set_enu(results))
    total = len(results.subsets)
    planes = "perpendicular to the mean ray (--rotate)" if results.config.rotate else "horizontal (the paper's)"
    lines = [
        "# Settergren & Merickel (2017) experiment, reproduced",
        "",
        f"{total} subset MIG + Hourglass runs (k = {results.config.k} per n, seed {results.config.seed}), "
        f"{len(results.self_projected)} self-projected repetitions, {results.seconds:.1f} s "
        f"with {results.config.workers} worker(s). Hourglass sweep planes: {planes}.",
        "",
        f"MIG with all 1000 images: error vs truth ({', '.join(f'{v:+.4f}' for v in results.full.point - datasets.REFERENCE_TRUTH)}) m "
        f"(paper: {', '.join(f'{v:+.4f}' for v in datasets.PAPER_ERROR_N1000)}), CE90 {results.full.ce90:.3f} m, LE90 {results.full.le90:.3f} m.",
        "",
        "## Hourglass degeneracies (several local minima of d)",
        "",
        "| n | ours | paper |",
        "| --- | --- | --- |",
    ]
    shown = sorted(set(int(n) for n, d in zip(s.n, s.degenerate) if d) | set(PAPER_DEGENERACIES))
    for n in shown:
        ours = int(s.degenerate[s.n == n][0]) if n in s.n else "-"
        lines.append(f"| {n} | {ours} | {PAPER_DEGENERACIES.get(n, 0)} |")
    lines.append(f"| all | {int(s.degenerate.sum())} of {total} | 26 of 27600 |")
    ambiguities = [r.hg_ambiguity for r in results.subsets if r.hg_minima > 1]
    if ambiguities:
        lines.append(f"\nAmbiguities (difference of d at the two minima, m^4): {min(ambiguities):.3g} to {max(ambiguities):.3g} (paper: 0.15 to 65).")
    lines += [
        "",
        "## Calibration: fraction of subsets inside their predicted CE90 / LE90 (honest answer: 0.90)",
        "",
        "Measured: the 90% quantile of the subsets' errors times the finite-population correction "
        "sqrt((N - 1) / (N - n)), against truth (as the paper) and against the full-set estimate.",
        "",
        "| n | within CE90 | within LE90 | mean refvar | predicted CE90 | measured CE90 vs truth | vs full set "
        "| predicted LE90 | measured LE90 vs truth | vs full set |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for n in (4, 5, 8, 10, 20, 50, 100, 200, 300, 500, 700, 900, 950, 995):
        if n in s.n:
            i = int(np.nonzero(s.n == n)[0][0])
            lines.append(
                f"| {n} | {s.within_ce90[i]:.2f} | {s.within_le90[i]:.2f} | {s.mean_refvar[i]:.3f} | "
                f"{s.predicted_ce90[i]:.3f} | {s.measured_ce90[i]:.3f} | {s.measured_ce90_full[i]:.3f} | "
                f"{s.predicted_le90[i]:.3f} | {s.measured_le90[i]:.3f} | {s.measured_le90_full[i]:.3f} |"
            )
    lines.append(
        f"\nOver all n: {np.mean(s.within_ce90):.3f} within CE90, {np.mean(s.within_le90):.3f} within LE90. "
        "Near n = N = 1000 the subsets share most images, so their errors are no longer independent draws: "
        "all converge to the full set's own error and the fractions drift from 0.90. The correction is exact "
        "for the deviation from the full-set estimate (the population mean); the error against truth also "
        "holds the one full-set error, which the correction inflates (x 14 at n = 995): that, not the 90% "
        "statistic, turns the measured values against truth up near n = 1000."
    )
    if results.self_projected:
        lines += ["", "## Self-projected covariance (eq 18), mean over repetitions (m^2)", "",
                  "| n | MIG var E | SP-MIG var E | SP-Hourglass var E | MIG var U | SP-MIG var U | SP-Hourglass var U |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for n in sorted({r.n for r in results.self_projected}):
            group = [r for r in results.self_projected if r.n == n]
            means = [
                np.mean([getattr(r, name) for r in group])
                for name in ("mig_var_e", "sp_mig_var_e", "sp_hg_var_e", "mig_var_u", "sp_mig_var_u", "sp_hg_var_u")
            ]
            lines.append(f"| {n} | " + " | ".join(f"{v:.4f}" for v in means) + " |")
    return "\n".join(lines) + "\n"


def figures(results: ExperimentResults, directory: Path) -> list[Path]:
    """Figures 1-6 of the paper as PNG files (needs matplotlib, the ``plots`` extra).

    Raises
    ------
    MigError
        matplotlib is not installed (the message names the extra to install).
    """
    try:
        import matplotlib
    except ImportError as exc:
        raise MigError(
            "Figures 1-6 need matplotlib: pip install 'gtsam-mig[plots]' (or pass --no-figures)"
        ) from exc

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = summarize(results.subsets, full_enu=full_set_enu(results))
    rows = results.subsets
    n_all = np.array([r.n for r in rows])
    paths = []

    def save(fig, name):
        path = directory / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.scatter(n_all, [r.refvar for r in rows], s=2, alpha=0.4)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set(xscale="log", xlabel="n images", ylabel="reference variance", title="Fig. 1: reference variance of every MIG")
    save(fig, "figure1.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    full_error = results.full.point - datasets.REFERENCE_TRUTH
    for i, (name, color) in enumerate(zip("XYZ", ("C0", "C1", "C2"))):
        ax.plot(s.n, s.mean_error[:, i], color=color, lw=1, label=f"mean {name} error")
        ax.axhline(full_error[i], color=color, ls="--", lw=0.8)
    ax.set(xscale="log", xlabel="n images", ylabel="m", title="Fig. 2: average MIG errors (dashed: all 1000 images)")
    ax.legend()
    save(fig, "figure2.png")

    for scaled, name, title in ((False, "figure3.png", "Fig. 3: predicted vs measured (FPC) CE90/LE90"),
                                (True, "figure4.png", "Fig. 4: the same scaled by sqrt(n)")):
        fig, ax = plt.subplots(figsize=(7, 4))
        k = np.sqrt(s.n) if scaled else 1.0
        ax.plot(s.n, s.predicted_ce90 * k, "C0-", label="predicted CE90")
        ax.plot(s.n, s.measured_ce90 * k, "C0.", ms=3, label="measured CE90 vs truth")
        ax.plot(s.n, s.measured_ce90_full * k, "C0x", ms=3, mew=0.7, label="measured CE90 vs full set")
        ax.plot(s.n, s.predicted_le90 * k, "C3-", label="predicted LE90")
        ax.plot(s.n, s.measured_le90 * k, "C3.", ms=3, label="measured LE90 vs truth")
        ax.plot(s.n, s.measured_le90_full * k, "C3x", ms=3, mew=0.7, label="measured LE90 vs full set")
        ax.set(xscale="log", yscale="linear" if scaled else "log", xlabel="n images",
               ylabel="m x sqrt(n)" if scaled else "m", title=title)
        ax.legend(fontsize=7)
        save(fig, name)

    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5))
    mig = np.array([[r.mig_dx, r.mig_dy, r.mig_dz] for r in rows])
    hg = np.array([[r.hg_dx, r.hg_dy, r.hg_dz] for r in rows])
    # the paper's rows: its 700 points are n = 4..10 (its caption's "n <= 100" is a misprint)
    for row_axes, mask, label in ((axes[0], n_all <= 10, "4 <= n <= 10"), (axes[1], n_all > 10, "10 < n < 1000")):
        for i, ax in enumerate(row_axes):
            x, y = mig[mask, i], hg[mask, i]
            lim = figure5_limit(x, y)
            outside = int(np.sum((np.abs(x) > lim) | (np.abs(y) > lim)))
            ax.scatter(np.clip(x, -lim, lim), np.clip(y, -lim, lim), s=2, alpha=0.4)
            ax.plot([-lim, lim], [-lim, lim], "k-", lw=0.6)
            ax.set(xlim=(-lim, lim), ylim=(-lim, lim), xlabel=f"MIG {'XYZ'[i]} error (m)",
                   ylabel=f"Hourglass {'XYZ'[i]} error (m)",
                   title=f"{label}: {mask.sum()} points" + (f" ({outside} clipped)" if outside else ""))
            ax.title.set_fontsize(9)
    fig.suptitle("Fig. 5: MIG vs Hourglass errors")
    save(fig, "figure5.png")

    if results.self_projected:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
        for ax, (mig_name, sp_mig, sp_hg, title) in zip(
            axes, (("mig_var_e", "sp_mig_var_e", "sp_hg_var_e", "East"), ("mig_var_u", "sp_mig_var_u", "sp_hg_var_u", "Up"))
        ):
            for n in sorted({r.n for r in results.self_projected}):
                g = [r for r in results.self_projected if r.n == n]
                ax.scatter([getattr(r, sp_mig) for r in g], [getattr(r, sp_hg) for r in g], s=6, label=f"n = {n}")
                ax.axvline(np.mean([getattr(r, mig_name) for r in g]), color="k", lw=0.6)
            values = [getattr(r, a) for r in results.self_projected for a in (sp_mig, sp_hg)]
            lim = (min(values), max(values))
            ax.plot(lim, lim, "k--", lw=0.6)
            ax.set(xscale="log", yscale="log", xlabel="self-projected variance from MIG (m^2)",
                   ylabel="self-projected variance from Hourglass (m^2)", title=f"Fig. 6: {title} variance")
            ax.legend()
        save(fig, "figure6.png")
    return paths


def figure5_limit(x: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    """Half-width of a Fig. 5 panel: 1.2 x the 99.5% quantile of |error|, so that a few far
    (degenerate) points do not squash the rest; points beyond it are drawn on the edge."""
    return 1.2 * float(np.quantile(np.abs(np.concatenate([x, y])), 0.995))


def write_outputs(results: ExperimentResults, directory: Path, with_figures: bool = True) -> list[Path]:
    """The CSVs, the markdown summary and (optionally) the figures in `directory`.

    The CSVs and the summary are written first, so a missing matplotlib (the :class:`MigError`
    of :func:`figures`) leaves them in place.
    """
    directory.mkdir(parents=True, exist_ok=True)
    written = [directory / "subsets.csv", directory / "summary.md"]
    write_csv(results.subsets, written[0])
    if results.self_projected:
        written.append(directory / "self_projected.csv")
        write_csv(results.self_projected, written[-1])
    written[1].write_text(summary_markdown(results))
    if with_figures:
        try:
            written += figures(results, directory)
        except MigError as exc:
            raise MigError(f"{exc}; wrote {', '.join(str(p) for p in written)}") from exc
    return written
