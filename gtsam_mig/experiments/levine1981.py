"""Levine (1981), Tables 1 and 3-6, reproduced next to the paper's numbers.

Our geometry is :class:`~gtsam_mig.landsat.mss.MSSGeometry` on WRS-2 path 44, row 34 (any scene
gives nearly the same partials). The paper's Figure 1 (the control-point distributions A-E) is
not in the seed; the layouts here are rebuilt from what Tables 4-5 state: the number of points
N and the maximal cross-track separation H, with the described arrangements (C = B shifted
along track, D = A shifted toward a frame edge).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.landsat.filter import FOUR_ESTIMATES, ControlPoint, ControlPointFilter
from gtsam_mig.landsat.maximal import (
    CORNER_DEVIATIONS,
    DistanceError,
    corner_partials,
    error_covariance,
    maximal_errors,
    select_estimates,
)
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, MSSGeometry
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import Progress

#: Table 1: standard deviations of the six estimates, N = 50, sigma = 10 / 12 m (urad, m).
PAPER_TABLE1 = {"P": 2591.0, "R": 34.0, "Y": 375.0, "AT": 2059.0, "CT": 299.0, "RAD": 20.0}
#: Table 3: N = 20, sigma = 10 / 12 m: R+CT, P+AT, Y (urad), RAD (m); rates of R+CT, P+AT (urad/s).
PAPER_TABLE3 = {"R": 3.3, "P": 4.0, "Y": 52.2, "RAD": 31.1, "R rate": 0.5, "P rate": 0.6}
#: Table 5: N, distribution, H (km), standard deviations of P, R, Y (urad), RAD (m); None = not estimated.
PAPER_TABLE5 = {
    1: (3, "A", 29.7, 14, 13, 457, 292), 2: (3, "A", 29.7, 14, 8, 457, None), 3: (3, "A", 29.7, 8, 8, None, None),
    4: (2, "B", 169.0, 10, 10, 87, 63), 5: (2, "C", 160.4, 10, 10, 88, 63), 6: (3, "D", 29.5, 47, 42, 461, 298),
    7: (4, "E", 112.9, 7, 7, 93, 66), 8: (4, "E", 112.9, 7, 7, 93, None), 9: (4, "E", 112.9, 7, 7, None, 66),
}
#: Table 4 (theory rows T; modelling rows M): gamma_1 and gamma_2 mean, STD, 90%; DIST 90% (m).
PAPER_TABLE4_T = {
    "g1_mean": [38.1, 8.6, 8.6, 12.2, 12.2, 55.6, 11.0, 5.3, 11.0],
    "g1_std": [26.8, 4.6, 4.6, 6.6, 6.6, 41.6, 6.1, 3.2, 6.1],
    "g1_90": [75.9, 14.8, 14.8, 21.2, 21.2, 115.0, 19.3, 9.6, 19.3],
    "g2_mean": [42.1, 42.0, 30.7, 12.3, 12.2, 61.0, 10.9, 10.9, 6.5],
    "g2_std": [29.9, 29.9, 2.0, 6.6, 6.6, 45.7, 6.1, 6.1, 3.6],  # 2.0 at example 3 is a misprint (M: 20.4)
    "g2_90": [84.3, 84.2, 57.9, 21.2, 21.1, 126.7, 19.3, 18.9, 11.3],
    "dist_90": [105.5, 85.5, 61.2, 26.5, 28.9, 156.7, 26.2, 21.5, 22.1],
}
PAPER_TABLE4_M = {
    "g1_mean": [38.3, 9.4, 9.7, 12.6, 13.3, 57.1, 11.0, 5.5, 10.9],
    "g1_std": [26.0, 4.6, 4.8, 6.6, 6.7, 40.3, 6.1, 3.2, 5.7],
    "g1_90": [72.9, 16.0, 15.7, 21.5, 22.4, 113.8, 19.4, 10.0, 18.5],
    "g2_mean": [45.8, 42.7, 30.0, 12.9, 12.2, 64.5, 11.8, 11.2, 7.3],
    "g2_std": [30.3, 30.7, 20.4, 6.7, 6.5, 44.4, 6.0, 6.2, 3.5],
    "g2_90": [88.0, 85.9, 59.0, 22.0, 21.0, 124.5, 20.0, 19.6, 12.0],
    "dist_90": [110.0, 86.4, 60.2, 27.3, 27.8, 154.8, 24.6, 20.6, 20.3],
}
#: Table 6: 90% CT, AT and DIST errors (m) by N and sigma1 (sigma2 = 1.2 sigma1).
PAPER_TABLE6 = {
    (1, 10): (19.0, 51.5, 53.1), (1, 20): (33.4, 59.9, 65.7), (1, 30): (49.5, 73.3, 81.6), (1, 40): (68.1, 87.4, 104.0),
    (2, 10): (13.4, 31.5, 33.0), (2, 20): (24.2, 47.0, 49.7), (2, 30): (34.9, 57.4, 63.0), (2, 40): (49.0, 65.1, 74.4),
    (3, 10): (10.8, 20.6, 22.1), (3, 20): (19.8, 38.8, 40.8), (3, 30): (28.4, 47.5, 52.0), (3, 40): (38.2, 58.5, 65.3),
    (4, 10): (10.0, 16.5, 18.3), (4, 20): (17.6, 31.1, 33.7), (4, 30): (25.0, 45.9, 49.4), (4, 40): (33.9, 51.2, 57.3),
    (5, 10): (9.5, 14.4, 16.2), (5, 20): (16.5, 29.9, 32.4), (5, 30): (23.4, 43.4, 46.4), (5, 40): (32.5, 49.8, 55.1),
    (6, 10): (9.0, 13.8, 14.9), (6, 20): (14.7, 26.6, 28.6), (6, 30): (20.8, 39.6, 42.5), (6, 40): (28.3, 49.2, 53.3),
    (8, 10): (9.0, 12.9, 14.4), (8, 20): (13.6, 23.5, 25.3), (8, 30): (18.5, 35.1, 37.4), (8, 40): (24.7, 43.0, 47.1),
    (10, 10): (8.3, 11.0, 13.0), (10, 20): (12.2, 22.5, 24.1), (10, 30): (17.8, 30.6, 33.3), (10, 40): (22.1, 42.3, 45.2),
    (15, 10): (7.8, 8.8, 9.9), (15, 20): (9.9, 16.3, 18.1), (15, 30): (14.2, 24.4, 26.5), (15, 40): (16.9, 33.4, 35.2),
}

#: Control-point layouts (local SOM km: cross-track, along-track) rebuilt from N and H.
LAYOUTS_KM = {
    "A": [(-14.85, -55.0), (0.0, 5.0), (14.85, 55.0)],
    "B": [(-84.5, 0.0), (84.5, 0.0)],
    "C": [(-80.2, 55.0), (80.2, 55.0)],
    "D": [(55.0, -55.0), (69.75, 5.0), (84.5, 55.0)],
    "E": [(-56.45, -55.0), (56.45, -55.0), (-56.45, 55.0), (56.45, 55.0)],
}
#: Table 4 example 9's initial errors (sigmas).
EXAMPLE9_TRUTH = {"P": 120.0, "R": 120.0, "Y": 35.0, "AT": 185.0, "CT": 35.0, "RAD": 65.0}
#: Examples 1-9: (layout, estimated deviations, initial uncertainties).
EXAMPLES = {
    1: ("A", FOUR_ESTIMATES, TABLE2_DEVIATIONS), 2: ("A", ("P", "R", "Y"), TABLE2_DEVIATIONS),
    3: ("A", ("P", "R"), TABLE2_DEVIATIONS), 4: ("B", FOUR_ESTIMATES, TABLE2_DEVIATIONS),
    5: ("C", FOUR_ESTIMATES, TABLE2_DEVIATIONS), 6: ("D", FOUR_ESTIMATES, TABLE2_DEVIATIONS),
    7: ("E", FOUR_ESTIMATES, TABLE2_DEVIATIONS), 8: ("E", ("P", "R", "Y"), TABLE2_DEVIATIONS),
    9: ("E", ("P", "R", "RAD"), EXAMPLE9_TRUTH),
}
#: Table 6: minimum distance between control points (sec V), km.
MIN_SEPARATION_KM = {1: 75.0, 2: 75.0, 3: 75.0, 4: 75.0, 5: 50.0, 6: 50.0}
TABLE6_N = (1, 2, 3, 4, 5, 6, 8, 10, 15)
TABLE6_SIGMA1 = (10.0, 20.0, 30.0, 40.0)
#: Control points are kept this far inside the frame edges ("no CP on the frame borders"), m.
BORDER_M = 5000.0


def separation(locations: NDArray[np.float64]) -> float:
    """H: the maximal cross-track distance between any two control points (m)."""
    return float(np.ptp(locations[:, 0]))


def _truth(truth: dict[str, float], names: Sequence[str]) -> NDArray[np.float64]:
    return np.array([truth[n] for n in names])


@dataclass(frozen=True)
class ExampleResult:
    """One Table 4/5 example: our theory (T) and modelling (M) next to the paper's."""

    example: int
    layout: str
    n: int
    h_km: float
    names: tuple[str, ...]
    sds: dict[str, float]
    theory: dict[str, float]
    model: dict[str, float]


def run_example(example: int, geometry: MSSGeometry, samples: int = 500, seed: int = 1981) -> ExampleResult:
    """Table 4/5 example 1-9: sigma1 = sigma2 = 10 m, maximum likelihood."""
    if example not in EXAMPLES:
        raise InputError(f"examples are 1..9, got {example}")
    layout, names, truth = EXAMPLES[example]
    locations = np.array(LAYOUTS_KM[layout]) * 1e3
    sigmas = np.array([10.0, 10.0])
    filt = ControlPointFilter(geometry, 10.0, 10.0, names)
    mu_s, times = filt.design(locations)
    zero = [ControlPoint(p, np.zeros(2)) for p in locations]
    solution = filt.solve(zero, mu_s, times)
    sds = dict(zip(names, solution.standard_deviations))

    corners = corner_partials(geometry)
    mu4 = geometry.partials(locations, CORNER_DEVIATIONS)
    estimated = [n in names for n in CORNER_DEVIATIONS]
    cov = error_covariance(mu4, sigmas, estimated, _truth(truth, CORNER_DEVIATIONS))
    g1, g2 = maximal_errors(cov, corners)
    theory = {
        "g1_mean": g1.mean, "g1_std": g1.std, "g1_90": g1.quantile(0.9),
        "g2_mean": g2.mean, "g2_std": g2.std, "g2_90": g2.quantile(0.9),
        "dist_90": DistanceError(g1, g2).quantile(0.9),
    }

    # Modelling: all six deviations true, the chosen set estimated, the worst point of a 15x15 grid.
    rng = np.random.default_rng([seed, example])
    mu6 = geometry.partials(locations, DEVIATIONS)
    grid = geometry.grid(15)
    mu6_grid = geometry.partials(grid, DEVIATIONS)
    columns = [DEVIATIONS.index(n) for n in names]
    maxima = []
    for _ in range(samples):
        delta = rng.normal(0.0, _truth(truth, DEVIATIONS))
        displacement = mu6 @ delta + rng.normal(0.0, sigmas, size=(len(locations), 2))
        cps = [ControlPoint(p, d) for p, d in zip(locations, displacement)]
        estimate = filt.solve(cps, mu_s, times).alpha
        residual = mu6_grid @ delta - mu6_grid[:, :, columns] @ estimate
        maxima.append([np.abs(residual[:, 0]).max(), np.abs(residual[:, 1]).max(), np.linalg.norm(residual, axis=1).max()])
    m = np.array(maxima)
    model = {
        "g1_mean": m[:, 0].mean(), "g1_std": m[:, 0].std(ddof=1), "g1_90": np.quantile(m[:, 0], 0.9),
        "g2_mean": m[:, 1].mean(), "g2_std": m[:, 1].std(ddof=1), "g2_90": np.quantile(m[:, 1], 0.9),
        "dist_90": np.quantile(m[:, 2], 0.9),
    }
    return ExampleResult(example, layout, len(locations), separation(locations) / 1e3, tuple(names), sds, theory, model)


def table1(geometry: MSSGeometry, n: int = 50, seed: int = 1981) -> dict[str, float]:
    """Table 1: standard deviations of all six estimates from N = 50 random CPs, sigma 10 / 12 m."""
    rng = np.random.default_rng(seed)
    locations = rng.uniform(-1, 1, (n, 2)) * (geometry.half_size - BORDER_M)
    solution = ControlPointFilter(geometry, 10.0, 12.0, DEVIATIONS).fit([ControlPoint(p, np.zeros(2)) for p in locations])
    return dict(zip(DEVIATIONS, solution.standard_deviations)) | {"condition": solution.condition}


def table3(geometry: MSSGeometry, n: int = 20, seed: int = 1981) -> dict[str, float]:
    """Table 3: N = 20, sigma 10 / 12 m: the four deviations (static fit) and the R, P rates."""
    rng = np.random.default_rng(seed)
    locations = rng.uniform(-1, 1, (n, 2)) * (geometry.half_size - BORDER_M)
    cps = [ControlPoint(p, np.zeros(2)) for p in locations]
    static = ControlPointFilter(geometry, 10.0, 12.0, FOUR_ESTIMATES).fit(cps)
    rates = ControlPointFilter(geometry, 10.0, 12.0, FOUR_ESTIMATES, rates=True).fit(cps)
    sd_rates = rates.standard_deviations[len(FOUR_ESTIMATES):]
    out = dict(zip(FOUR_ESTIMATES, static.standard_deviations))
    return out | {"R rate": sd_rates[1], "P rate": sd_rates[0]}


def random_layout(
    geometry: MSSGeometry, n: int, rng: np.random.Generator, min_separation: float, attempts: int = 10000
) -> NDArray[np.float64]:
    """n control points uniformly in the frame (inside :data:`BORDER_M`), pairwise >= min_separation apart."""
    half = geometry.half_size - BORDER_M
    for _ in range(attempts):
        points = np.empty((0, 2))
        for _ in range(100 * n):
            candidate = rng.uniform(-half, half)
            if len(points) == 0 or np.min(np.linalg.norm(points - candidate, axis=1)) >= min_separation:
                points = np.vstack([points, candidate])
                if len(points) == n:
                    return points
    raise InputError(f"could not place {n} control points {min_separation / 1e3:g} km apart")


@dataclass(frozen=True)
class Table6Cell:
    """One (N, sigma1) cell of Table 6: our 90% errors over the 15x15 grid of every CP set."""

    n: int
    sigma1: float
    ct90: float
    at90: float
    dist90: float
    sets: int
    selected: dict[str, int]


def table6_cell(geometry: MSSGeometry, n: int, sigma1: float, sets: int = 400, seed: int = 1981) -> Table6Cell:
    """Random CP sets, deviations and measurement errors; automatic selection; residuals on the grid."""
    rng = np.random.default_rng([seed, n, int(sigma1)])
    sigmas = np.array([sigma1, 1.2 * sigma1])
    min_sep = MIN_SEPARATION_KM.get(n, 25.0) * 1e3
    layouts = np.array([random_layout(geometry, n, rng, min_sep) for _ in range(sets)])
    flat = layouts.reshape(-1, 2)
    mu6 = geometry.partials(flat, DEVIATIONS).reshape(sets, n, 2, 6)
    times = geometry.time_and_angle(flat)[0].reshape(sets, n)
    mu6_grid = geometry.partials(geometry.grid(15), DEVIATIONS)
    corners = corner_partials(geometry)
    corner_columns = [DEVIATIONS.index(d) for d in CORNER_DEVIATIONS]
    truth = _truth(TABLE2_DEVIATIONS, DEVIATIONS)
    truth4 = _truth(TABLE2_DEVIATIONS, CORNER_DEVIATIONS)
    residuals, chosen = [], {}
    for k in range(sets):
        selection = select_estimates(mu6[k][:, :, corner_columns], sigmas, truth4, corners, rule="eq36")  # the paper's
        names = selection.names
        chosen[",".join(names)] = chosen.get(",".join(names), 0) + 1
        columns = [DEVIATIONS.index(d) for d in names]
        delta = rng.normal(0.0, truth)
        displacement = mu6[k] @ delta + rng.normal(0.0, sigmas, size=(n, 2))
        filt = ControlPointFilter(geometry, sigmas[0], sigmas[1], names)
        cps = [ControlPoint(p, d) for p, d in zip(layouts[k], displacement)]
        estimate = filt.solve(cps, mu6[k][:, :, columns], times[k]).alpha
        residuals.append(mu6_grid @ delta - mu6_grid[:, :, columns] @ estimate)
    r = np.concatenate(residuals)
    return Table6Cell(
        n, sigma1, float(np.quantile(np.abs(r[:, 0]), 0.9)), float(np.quantile(np.abs(r[:, 1]), 0.9)),
        float(np.quantile(np.linalg.norm(r, axis=1), 0.9)), sets, chosen,
    )


def reproduce(
    sets: int = 400, samples: int = 500, quick: bool = False, seed: int = 1981, progress: Progress | None = None
) -> dict:
    """Every reproduced table as plain data (the ``gtsam-mig landsat --json`` document).

    `progress` is called after each Table 4 example and each Table 6 cell.

    Raises
    ------
    InputError
        `sets` or `samples` below 1.
    """
    if sets < 1 or samples < 1:
        raise InputError(f"need at least one CP set and one sample, got sets={sets}, samples={samples}")
    geometry = MSSGeometry()
    if quick:
        sets, samples = min(sets, 60), min(samples, 120)
    cells = [(n, s) for n in TABLE6_N for s in TABLE6_SIGMA1]
    if quick:
        cells = [(1, 10.0), (4, 10.0), (4, 20.0), (15, 40.0)]
    steps = len(EXAMPLES) + len(cells)
    examples, table6 = [], []
    for k in sorted(EXAMPLES):
        examples.append(run_example(k, geometry, samples, seed))
        if progress:
            progress(len(examples), steps, f"Table 4 example {k}")
    for n, s in cells:
        table6.append(table6_cell(geometry, n, s, sets, seed))
        if progress:
            progress(len(examples) + len(table6), steps, f"Table 6 N={n} sigma1={s:g}")
    claim = [c for c in table6 if c.sigma1 <= 20 and c.n >= 4]
    return {
        "scene": {"lsat": geometry.scene.lsat, "path": geometry.scene.path, "row": geometry.scene.row,
                  "centre_lonlat": geometry.scene.centre_lonlat.tolist()},
        "table1": {"ours": table1(geometry, seed=seed), "paper": PAPER_TABLE1},
        "table3": {"ours": table3(geometry, seed=seed), "paper": PAPER_TABLE3},
        "examples": [
            {"example": e.example, "layout": e.layout, "n": e.n, "h_km": e.h_km, "estimated": list(e.names),
             "sds": e.sds, "paper_sds": dict(zip(CORNER_DEVIATIONS, PAPER_TABLE5[e.example][3:])),
             "theory": e.theory, "model": e.model,
             "paper_theory": {k: v[e.example - 1] for k, v in PAPER_TABLE4_T.items()},
             "paper_model": {k: v[e.example - 1] for k, v in PAPER_TABLE4_M.items()}}
            for e in examples
        ],
        "table6": [
            {"n": c.n, "sigma1": c.sigma1, "ct90": c.ct90, "at90": c.at90, "dist90": c.dist90, "sets": c.sets,
             "selected": c.selected, "paper": dict(zip(("ct90", "at90", "dist90"), PAPER_TABLE6[(c.n, int(c.sigma1))]))}
            for c in table6
        ],
        "claim_dist90_under_40m_for_sigma1_le_20_and_n_ge_4": {
            "holds": all(c.dist90 < 40.0 for c in claim), "worst": max((c.dist90 for c in claim), default=None),
        },
    }


def _ratio(ours: float, paper: float | None) -> str:
    return "-" if paper in (None, 0) else f"{ours / paper:.2f}"


def format_report(report: dict) -> str:
    """The reproduced tables side by side with the paper's, as text."""
    lines = [f"Levine (1981) reproduced on Landsat-{report['scene']['lsat']} WRS-2 path {report['scene']['path']} row "
             f"{report['scene']['row']} (centre {report['scene']['centre_lonlat'][1]:.3f} N {report['scene']['centre_lonlat'][0]:.3f} E)", ""]
    t1 = report["table1"]
    lines.append("Table 1: sd of the six estimates, N = 50, sigma 10/12 m (urad, m)")
    lines.append(f"{'':>8}" + "".join(f"{d:>9}" for d in DEVIATIONS))
    lines.append(f"{'ours':>8}" + "".join(f"{t1['ours'][d]:9.1f}" for d in DEVIATIONS))
    lines.append(f"{'paper':>8}" + "".join(f"{t1['paper'][d]:9.1f}" for d in DEVIATIONS))
    lines.append(f"condition number of M: {t1['ours']['condition']:.3g}")
    t3 = report["table3"]
    lines += ["", "Table 3: sd of the estimates, N = 20, sigma 10/12 m (R, P, Y urad; RAD m; rates urad/s)"]
    keys = ["R", "P", "Y", "RAD", "R rate", "P rate"]
    lines.append(f"{'':>8}" + "".join(f"{k:>9}" for k in keys))
    lines.append(f"{'ours':>8}" + "".join(f"{t3['ours'][k]:9.2f}" for k in keys))
    lines.append(f"{'paper':>8}" + "".join(f"{t3['paper'][k]:9.2f}" for k in keys))
    lines += ["", "Tables 4-5: examples 1-9 (sigma 10 m), each cell: ours theory/modelling  paper theory/modelling (m)"]
    header = f"{'ex':>3} {'lay':>3} {'N':>2} {'H km':>6} {'estimated':>12} " + " ".join(
        f"{k:>22}" for k in ("g1 mean", "g1 90%", "g2 mean", "g2 90%", "DIST 90%"))
    lines.append(header)
    for e in report["examples"]:
        cells = []
        for key in ("g1_mean", "g1_90", "g2_mean", "g2_90", "dist_90"):
            cells.append(f"{e['theory'][key]:5.1f}/{e['model'][key]:5.1f} {e['paper_theory'][key]:5.1f}/{e['paper_model'][key]:5.1f}")
        lines.append(f"{e['example']:>3} {e['layout']:>3} {e['n']:>2} {e['h_km']:6.1f} {','.join(e['estimated']):>12} " + " ".join(f"{c:>22}" for c in cells))
    lines.append("  sd of the estimates (Table 5), ours vs paper:")
    for e in report["examples"]:
        lines.append(f"    {e['example']}: " + ", ".join(
            f"{d} {e['sds'][d]:.0f} ({e['paper_sds'][d]})" if d in e["sds"] else f"{d} - ({e['paper_sds'][d]})"
            for d in CORNER_DEVIATIONS))
    lines += ["", "Table 6: 90% CT / AT / DIST errors (m), automatic selection: ours | paper | ratio (DIST)"]
    for c in report["table6"]:
        p = c["paper"]
        lines.append(f"  N={c['n']:>2} sigma1={c['sigma1']:4.0f}: {c['ct90']:6.1f} {c['at90']:6.1f} {c['dist90']:6.1f} | "
                     f"{p['ct90']:6.1f} {p['at90']:6.1f} {p['dist90']:6.1f} | {_ratio(c['dist90'], p['dist90'])}  "
                     f"({', '.join(f'{k}: {v}' for k, v in sorted(c['selected'].items()))})")
    claim = report["claim_dist90_under_40m_for_sigma1_le_20_and_n_ge_4"]
    lines += ["", f"Paper's claim, 90% DIST < 40 m for sigma1 <= 20 m and N >= 4: {'holds' if claim['holds'] else 'FAILS'} "
                  f"(worst {claim['worst']:.1f} m)" if claim["worst"] is not None else "claim: no such cells run"]
    return "\n".join(lines)
