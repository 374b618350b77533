"""``report.html``: one self-contained page to look at a bundle adjustment or a located point.

The page is plain HTML with inline SVG figures drawn here from numpy (no script runs, nothing is
fetched, no plotting library is needed). It is written from the result objects and the summary
the command prints (``summary.json`` of ``gtsam-mig bundle``, the ``--json`` object of
``gtsam-mig locate``); nothing is solved again. The data behind every number is embedded as JSON
blocks (``<script type="application/json" id="summary">`` holds the summary verbatim; the bundle
page adds ``residuals`` and ``points``, the rows of ``residuals.csv`` and ``points.csv``, and
``derived``, the few figures the page computes: counts from those rows, each image's variance
component, the global p-value where the summary states none), and every number shown is a
``<span class="num" data-src=... data-key=... data-fmt=...>`` read from those blocks at that key,
so a test can check the page against the files.

Bundle page: per-image residual vectors over the image frame (exaggerated by a stated factor),
the standardised residuals against their law (the in-fit statistics T_i = v_i' Q_v,i^+ v_i
against chi^2(dof_i), as :func:`gtsam_mig.estimation.snooping.block_statistics` tests them, and a QQ
plot of their normal scores z_i = Phi^-1(1 - p_i), N(0, 1) under the model), a map of the points
coloured by CE90 with their 90% ellipses (x' C^-1 x = chi^2_2(0.90),
:data:`gtsam_mig.io.reports.ELLIPSE90_SCALE`) and the GCPs, the global and per-image tests,
each image's variance component (:mod:`gtsam_mig.estimation.variance_components`),
convergence angles when the summary has them, the rejected observations and Baarda's
reliability figures. Locate page: the point's 90% ellipse and CE90 circle, the per-image
standardised residuals and tests (``--robust``: the per-image statistics of the final fit) and
the reliability of the fit.
"""

from __future__ import annotations

import html
import itertools
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from gtsam_mig.estimation.variance_components import variance_components
from gtsam_mig.imagery.rpc_bundle import AdjustmentResult
from gtsam_mig.io.bundle_outputs import RESIDUAL_HEADER, point_table, residual_rows
from gtsam_mig.io.reports import ELLIPSE90_SCALE
from gtsam_mig.plumbing.errors import FileFormatError

#: Colours: inliers, rejected observations, observations dropped with their point, GCPs.
INLIER, REJECTED, DROPPED, GCP = "#1f5fa8", "#d62728", "#9a9a9a", "#000000"
#: viridis at five stops, for the CE90 colour scale.
VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)
#: The entries of summary.json's images shown in the page's image table (others get a table of their own).
IMAGE_KEYS_SHOWN = ("image", "observations", "inliers", "mean_residual_before_px", "rms_residual_before_px", "mean_residual_after_px",
                    "rms_residual_after_px", "bias_px", "bias_covariance_px2", "bias_sigma_px", "rpc_exact", "rpc_note")
#: Numbers for the plots' clip paths (ids must be unique within a page).
_CLIP_IDS = itertools.count()
#: Rejected observations listed in full up to this many (the largest statistics first).
MAX_REJECTED_ROWS = 500

STYLE = """
body{font-family:system-ui,Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1280px;color:#222}
div.wide{overflow-x:auto}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.88em}
td,th{border:1px solid #ddd;padding:.2em .5em;text-align:right}td{white-space:nowrap}th{background:#f3f3f3}
td.t,th.t{text-align:left}.figs{display:flex;flex-wrap:wrap;gap:1em}
figure{margin:0;border:1px solid #e3e3e3;padding:.4em}figcaption{font-size:.8em;color:#555;max-width:420px}
p.note{font-size:.85em;color:#555}
"""


# --- numbers: every one shown is read from an embedded block at a key -------------------------------------------


class _Numbers:
    """The embedded JSON blocks and the spans that show their numbers."""

    def __init__(self, blocks: dict[str, Any]):
        # normalised through JSON, so the page shows exactly what a reader of the blocks gets
        self.blocks = {name: json.loads(_dumps(value)) for name, value in blocks.items()}

    def value(self, src: str, key: Sequence[str | int]) -> Any:
        value = self.blocks[src]
        for k in key:
            value = value[k]
        return value

    def num(self, src: str, key: Sequence[str | int], fmt: str = ".4g") -> str:
        """A span showing block `src` at `key` in format `fmt` (None: a dash)."""
        value = self.value(src, key)
        if isinstance(value, bool):
            text = "yes" if value else "no"
        elif value is None:
            text = "–"
        else:
            text = format(value, fmt)
        path = "/".join(str(k) for k in key)
        return (f'<span class="num" data-src="{src}" data-key="{html.escape(path)}" data-fmt="{fmt}">'
                f"{html.escape(text)}</span>")

    def scripts(self) -> str:
        # "</" would end the script element early; "<\\/" is the same JSON string
        return "".join(f'<script type="application/json" id="{name}">' + _dumps(value).replace("</", "<\\/") + "</script>\n"
                       for name, value in self.blocks.items())


def _dumps(value: Any) -> str:
    """JSON as ``summary.json`` is written (numpy scalars as floats), non-finite floats as null."""
    return json.dumps(_finite(value), default=float, allow_nan=False)


def _finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], text_columns: int = 1) -> str:
    """A table of HTML cells (already escaped); no header row when every heading is empty."""
    head = "".join(f'<th class="{"t" if k < text_columns else ""}">{h}</th>' for k, h in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="{"t" if k < text_columns else ""}">{c}</td>' for k, c in enumerate(row))
                   + "</tr>" for row in rows)
    return f"<div class=\"wide\"><table>{f'<tr>{head}</tr>' if any(header) else ''}{body}</table></div>"


def _generic(numbers: _Numbers, src: str, key: list[str | int]) -> str:
    """Any JSON value as a table (lists of objects as rows), its numbers as spans."""
    value = numbers.value(src, key)
    if isinstance(value, dict):
        rows = [[html.escape(str(k)), _generic(numbers, src, [*key, k])] for k in value]
        return _table(("", ""), rows)
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        columns = list(dict.fromkeys(k for v in value for k in v))
        rows = [[_generic(numbers, src, [*key, i, c]) if c in v else "" for c in columns] for i, v in enumerate(value)]
        return _table([html.escape(str(c)) for c in columns], rows, 0)
    if isinstance(value, list):
        return " ".join(_generic(numbers, src, [*key, i]) for i in range(len(value)))
    if isinstance(value, (int, float)) or value is None:
        return numbers.num(src, key, "d" if isinstance(value, int) and not isinstance(value, bool) else ".4g")
    return html.escape(str(value))


# --- SVG ---------------------------------------------------------------------------------------------------------


def _nice_floor(value: float) -> float:
    """The largest of 1, 2 or 5 times a power of ten not above `value` (> 0)."""
    power = 10 ** math.floor(math.log10(value))
    return next(m * power for m in (5, 2, 1) if m * power <= value * (1 + 1e-12))


def _nice_step(span: float, target: int = 5) -> float:
    """1, 2 or 5 times a power of ten, near span / target."""
    raw = span / target if span > 0 else 1.0
    power = 10 ** math.floor(math.log10(raw))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


class _Axes:
    """A plot area: data coordinates to SVG pixels, with a frame, ticks and labels."""

    def __init__(self, xlim: tuple[float, float], ylim: tuple[float, float], width: int = 400, height: int = 320,
                 equal: bool = False, y_down: bool = False):
        self.left, self.right, self.top, self.bottom = 58, 12, 14, 42
        self.width, self.height = width, height
        (x0, x1), (y0, y1) = xlim, ylim
        if x1 <= x0:
            x0, x1 = x0 - 1, x1 + 1
        if y1 <= y0:
            y0, y1 = y0 - 1, y1 + 1
        if equal:  # one unit is as long on both axes
            w, h = width - self.left - self.right, height - self.top - self.bottom
            scale = max((x1 - x0) / w, (y1 - y0) / h)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            x0, x1, y0, y1 = cx - scale * w / 2, cx + scale * w / 2, cy - scale * h / 2, cy + scale * h / 2
        self.xlim, self.ylim, self.y_down = (x0, x1), (y0, y1), y_down
        self.items: list[str] = []

    def x(self, v: NDArray[np.float64] | float) -> NDArray[np.float64]:
        x0, x1 = self.xlim
        return self.left + (np.asarray(v, dtype=float) - x0) / (x1 - x0) * (self.width - self.left - self.right)

    def y(self, v: NDArray[np.float64] | float) -> NDArray[np.float64]:
        y0, y1 = self.ylim
        t = (np.asarray(v, dtype=float) - y0) / (y1 - y0)
        if not self.y_down:
            t = 1 - t
        return self.top + t * (self.height - self.top - self.bottom)

    def add(self, item: str) -> None:
        self.items.append(item)

    def line(self, x, y, colour: str, width: float = 1.0, dash: str = "") -> None:
        points = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(self.x(x), self.y(y)))
        extra = f' stroke-dasharray="{dash}"' if dash else ""
        self.add(f'<polyline points="{points}" fill="none" stroke="{colour}" stroke-width="{width}"{extra}/>')

    def segments(self, x0, y0, x1, y1, colour: str, width: float = 1.0) -> None:
        """Many segments as one path."""
        path = "".join(f"M{a:.1f} {b:.1f}L{c:.1f} {d:.1f}" for a, b, c, d in zip(self.x(x0), self.y(y0), self.x(x1), self.y(y1)))
        if path:
            self.add(f'<path d="{path}" stroke="{colour}" stroke-width="{width}" fill="none"/>')

    def dots(self, x, y, colour: str | Sequence[str], radius: float = 2.0) -> None:
        colours = [colour] * len(np.atleast_1d(x)) if isinstance(colour, str) else list(colour)
        for a, b, c in zip(np.atleast_1d(self.x(x)), np.atleast_1d(self.y(y)), colours):
            self.add(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="{radius}" fill="{c}"/>')

    def triangles(self, x, y, colour: str, size: float = 6.0) -> None:
        for a, b in zip(np.atleast_1d(self.x(x)), np.atleast_1d(self.y(y))):
            self.add(f'<path d="M{a:.1f} {b - size:.1f}L{a + size:.1f} {b + size * 0.7:.1f}L{a - size:.1f} {b + size * 0.7:.1f}Z" '
                     f'fill="none" stroke="{colour}" stroke-width="1.5"/>')

    def bars(self, edges: NDArray[np.float64], counts: NDArray[np.float64], colour: str) -> None:
        for a, b, c in zip(edges[:-1], edges[1:], counts):
            if c > 0:
                x0, x1, y0, y1 = self.x(a), self.x(b), self.y(c), self.y(0.0)
                self.add(f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{max(x1 - x0 - 0.5, 0.5):.1f}" height="{y1 - y0:.1f}" '
                         f'fill="{colour}" fill-opacity="0.55"/>')

    def text(self, x: float, y: float, text: str, anchor: str = "start", size: int = 11, pixels: bool = False) -> None:
        px, py = (x, y) if pixels else (float(self.x(x)), float(self.y(y)))
        self.add(f'<text x="{px:.1f}" y="{py:.1f}" font-size="{size}" text-anchor="{anchor}">{html.escape(text)}</text>')

    def svg(self, xlabel: str, ylabel: str) -> str:
        w, h, left, top = self.width, self.height, self.left, self.top
        inner_w, inner_h = w - left - self.right, h - top - self.bottom
        clip = f"clip{next(_CLIP_IDS)}"  # unique in the page: each plot is clipped to its own frame
        parts = [(f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" '
                 f'font-family="Helvetica,Arial,sans-serif">'),
                 f'<rect x="0" y="0" width="{w}" height="{h}" fill="#ffffff"/>',
                 f'<clipPath id="{clip}"><rect x="{left}" y="{top}" width="{inner_w}" height="{inner_h}"/></clipPath>',
                 f'<g clip-path="url(#{clip})">', *self.items, "</g>",
                 f'<rect x="{left}" y="{top}" width="{inner_w}" height="{inner_h}" fill="none" stroke="#444"/>']
        for axis, (v0, v1) in (("x", self.xlim), ("y", self.ylim)):
            step = _nice_step(v1 - v0)
            for v in np.arange(math.ceil(v0 / step) * step, v1 + 1e-9 * step, step):
                label = f"{v:.10g}" if abs(v) > 1e-12 * step else "0"
                if axis == "x":
                    px = float(self.x(v))
                    parts.append(f'<line x1="{px:.1f}" y1="{top + inner_h}" x2="{px:.1f}" y2="{top + inner_h + 4}" stroke="#444"/>'
                                 f'<text x="{px:.1f}" y="{top + inner_h + 16}" font-size="10" text-anchor="middle">{label}</text>')
                else:
                    py = float(self.y(v))
                    parts.append(f'<line x1="{left - 4}" y1="{py:.1f}" x2="{left}" y2="{py:.1f}" stroke="#444"/>'
                                 f'<text x="{left - 6}" y="{py + 3:.1f}" font-size="10" text-anchor="end">{label}</text>')
        parts.append(f'<text x="{left + inner_w / 2:.1f}" y="{h - 6}" font-size="11" text-anchor="middle">{html.escape(xlabel)}</text>')
        parts.append(f'<text x="12" y="{top + inner_h / 2:.1f}" font-size="11" text-anchor="middle" '
                     f'transform="rotate(-90 12 {top + inner_h / 2:.1f})">{html.escape(ylabel)}</text>')
        parts.append("</svg>")
        return "".join(parts)


def _figure(figure_id: str, svg: str, caption: str) -> str:
    return f'<figure class="fig" id="{figure_id}">{svg}<figcaption>{caption}</figcaption></figure>'


def _viridis(t: NDArray[np.float64]) -> list[str]:
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=float), nan=0.0), 0.0, 1.0) * (len(VIRIDIS) - 1)
    k = np.minimum(t.astype(int), len(VIRIDIS) - 2)
    rgb = VIRIDIS[k] + (VIRIDIS[k + 1] - VIRIDIS[k]) * (t - k)[:, None]
    return [f"#{int(r):02x}{int(g):02x}{int(b):02x}" for r, g, b in np.rint(rgb)]


def _ellipse(covariance: NDArray[np.float64], vertices: int = 48) -> NDArray[np.float64]:
    """(vertices + 1, 2) offsets of the 90% ellipse x' C^-1 x = chi^2_2(0.90) of a 2x2 covariance."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    angle = np.linspace(0.0, 2 * np.pi, vertices + 1)
    unit = np.column_stack([np.cos(angle), np.sin(angle)]) * (ELLIPSE90_SCALE * np.sqrt(np.maximum(values, 0.0)))
    return unit @ vectors.T


def _law_figures(prefix: str, statistic: NDArray[np.float64], dof: NDArray[np.intp], what: str) -> list[str]:
    """Histograms of chi-square statistics against chi^2(dof) per dof, and the QQ plot of their
    normal scores z = Phi^-1(F(T)) against N(0, 1) (probability integral transform: N(0, 1) under
    the model for any mix of dofs)."""
    figures = []
    for d in sorted({int(v) for v in dof if v > 0}):
        t = statistic[dof == d]
        high = max(float(stats.chi2.ppf(0.999, d)), float(np.quantile(t, 0.99)))
        edges = np.linspace(0.0, high, 31)
        counts, _ = np.histogram(np.minimum(t, high), edges)
        grid = np.linspace(edges[1] / 4 if d == 1 else 0.0, high, 200)
        density = stats.chi2.pdf(grid, d) * len(t) * (edges[1] - edges[0])
        axes = _Axes((0.0, high), (0.0, 1.1 * max(counts.max(), float(np.max(density[grid > 0.05 * high])))))
        axes.bars(edges, counts, INLIER)
        axes.line(grid, density, REJECTED, 1.5)
        figures.append(_figure(f"{prefix}-hist-dof{d}", axes.svg(f"T (chi-square, {d} dof)", "count"),
                               f"{what} with {d} dof: histogram of T = v' Q_v^+ v (the last bin holds all beyond) "
                               f"against the chi-square({d}) density (red) for the same count."))
    tested = dof > 0
    z = stats.norm.ppf(np.clip(stats.chi2.cdf(statistic[tested], dof[tested]), 1e-300, 1 - 1e-16))
    figures.append(_qq_figure(f"{prefix}-qq", np.sort(z), f"{what}: QQ plot of the normal scores z = Phi^-1(F_chi2(dof)(T)) "
                                                         "against N(0, 1) quantiles; on the line when the model holds."))
    return figures


def _qq_figure(figure_id: str, z: NDArray[np.float64], caption: str, most: int = 1500) -> str:
    """QQ plot of sorted `z` against N(0, 1); past `most` order statistics, every k-th is drawn,
    and all of the outer 1% on each side."""
    n = len(z)
    expected = stats.norm.ppf((np.arange(1, n + 1) - 0.5) / n)
    drawn = np.arange(n)
    if n > most:
        tail = max(1, n // 100)
        drawn = np.unique(np.concatenate([np.arange(tail), np.linspace(0, n - 1, most).astype(int), np.arange(n - tail, n)]))
        caption += f" Thinned to every k-th order statistic, {most} in all, and all of the outer 1%."
    limit = float(max(np.max(np.abs(expected)), np.max(np.abs(z)), 1.0)) * 1.05
    axes = _Axes((-limit, limit), (-limit, limit), width=340, height=320, equal=True)
    axes.line([-limit, limit], [-limit, limit], "#888", 1.0, "4 3")
    axes.dots(expected[drawn], z[drawn], INLIER, 1.8)
    return _figure(figure_id, axes.svg("N(0, 1) quantile", "sample quantile"), caption)


def _normal_histogram(figure_id: str, z: NDArray[np.float64], caption: str) -> str:
    limit = max(4.0, float(np.max(np.abs(z))) * 1.05)
    edges = np.linspace(-limit, limit, 2 * int(limit) * 2 + 1)
    counts, _ = np.histogram(z, edges)
    grid = np.linspace(-limit, limit, 200)
    density = stats.norm.pdf(grid) * len(z) * (edges[1] - edges[0])
    axes = _Axes((-limit, limit), (0.0, 1.15 * max(counts.max(), density.max())))
    axes.bars(edges, counts, INLIER)
    axes.line(grid, density, REJECTED, 1.5)
    return _figure(figure_id, axes.svg("standardised residual", "count"), caption)


# --- the bundle page ---------------------------------------------------------------------------------------------


def _derived(result: AdjustmentResult, summary: dict, residuals: list[list[object]], points: dict) -> dict:
    """The figures the page computes: per image the rejected observations and the smallest in-fit
    p-value (from the residual table) and its variance component (of its observations in the fit,
    GCP measurements included: :mod:`gtsam_mig.estimation.variance_components`); the CE90 range of
    the points shown; the global test's p-value, P(chi^2(dof) >= dof * reference variance), when
    the summary does not state one."""
    column = {name: k for k, name in enumerate(RESIDUAL_HEADER)}
    problem = result.setup.problem
    fitted = result.solution.used & ~result.setup.dem_rows
    components = variance_components(result.residuals, problem.measurement_covariances, result.reliability.redundancy,
                                     np.where(fitted, problem.image_index, -1), len(result.setup.images))
    per_image = []
    for s, component in zip(summary["images"], components):
        rows = [r for r in residuals if r[column["image"]] == s["image"]]
        tested = [float(r[column["p_value"]]) for r in rows if r[column["status"]] == "inlier" and int(r[column["dof"]]) > 0]
        per_image.append({"image": s["image"], "rejected": sum(r[column["status"]] == "rejected" for r in rows),
                          "dropped_with_their_point": sum(r[column["status"]] == "point_dropped" for r in rows),
                          "tested_in_fit": len(tested), "min_p_value_in_fit": min(tested) if tested else None,
                          "variance_component": component.to_dict()})
    k = {name: i for i, name in enumerate(points["header"])}
    ce90 = [float(r[k["ce90"]]) for r in points["rows"] if r[k["inlier"]] == 1 and np.isfinite(float(r[k["ce90"]]))]
    derived: dict[str, Any] = {"images": per_image, "ce90_min_m": min(ce90) if ce90 else None,
                               "ce90_max_m": max(ce90) if ce90 else None}
    if not _states_p_value(summary) and summary.get("dof"):
        dof = int(summary["dof"])
        derived["global_p_value"] = float(stats.chi2.sf(summary["reference_variance"] * dof, dof))
    return derived


def _global_test_keys(summary: dict) -> list[str]:
    """The summary's own entries of the global test beyond reference variance and dof (its
    p-value, chi-square, an object holding the test), in the summary's order."""
    return [k for k in summary if k not in ("reference_variance", "dof") and any(w in k for w in ("global", "p_value", "chi_square"))]


def _states_p_value(summary: dict) -> bool:
    return any("p_value" in k or (isinstance(summary[k], dict) and "p_value" in summary[k]) for k in _global_test_keys(summary))


def _residual_figures(result: AdjustmentResult, numbers: _Numbers) -> list[str]:
    """Per image: residual vectors (measured - projected) at their pixels, all images exaggerated
    by one factor so that they compare."""
    column = {name: k for k, name in enumerate(RESIDUAL_HEADER)}
    rows = numbers.blocks["residuals"]["rows"]
    pixels = np.array([[r[column["col"]], r[column["row"]]] for r in rows], dtype=float).reshape(-1, 2)
    residuals = np.array([[r[column["residual_col_px"]], r[column["residual_row_px"]]] for r in rows], dtype=float).reshape(-1, 2)
    status = np.array([r[column["status"]] for r in rows], dtype=object)
    names = np.array([r[column["image"]] for r in rows], dtype=object)
    gcp = np.array([r[column["kind"]] == "gcp" for r in rows], dtype=bool)
    frames = []
    for image in result.setup.images:
        mine = pixels[names == image.image_id]
        frames.append(image.size if image.size is not None else tuple(np.max(mine, axis=0) + 1 if len(mine) else (1.0, 1.0)))
    inliers = status == "inlier"
    typical = float(np.quantile(np.hypot(*residuals[inliers].T), 0.9)) if inliers.any() else 1.0
    largest = max(max(f) for f in frames)
    # the 90th-percentile inlier residual drawn at most 1.5% of the largest frame long, the factor 1, 2 or 5 x 10^k
    scale = _nice_floor(0.015 * largest / max(typical, 1e-9))
    bar = _nice_floor(0.08 * largest / scale)  # a reference residual drawn ~8% of the frame long
    figures = []
    for image, (width, height) in zip(result.setup.images, frames):
        axes = _Axes((-0.5, width - 0.5), (-0.5, height - 0.5), width=420, height=420, equal=True, y_down=True)
        mine = names == image.image_id
        for name, colour in (("point_dropped", DROPPED), ("inlier", INLIER), ("rejected", REJECTED)):
            keep = mine & (status == name)
            end = pixels[keep] + scale * residuals[keep]
            axes.segments(pixels[keep, 0], pixels[keep, 1], end[:, 0], end[:, 1], colour, 1.2 if name == "rejected" else 0.9)
            axes.dots(pixels[keep, 0], pixels[keep, 1], colour, 1.0 if name != "rejected" else 1.8)
        if (mine & gcp).any():
            axes.triangles(pixels[mine & gcp, 0], pixels[mine & gcp, 1], GCP)
        x0, y0 = 0.05 * width, 0.95 * height
        axes.segments([x0], [y0], [x0 + scale * bar], [y0], GCP, 2.0)
        axes.text(x0, y0 - 0.02 * height, f"{bar:g} px residual (x {scale:g})")
        caption = (f"{html.escape(image.image_id)}: each observation's residual (measured - projected) at its pixel, "
                   f"drawn {scale:g} times its length (every image alike); blue in the fit, red rejected, grey dropped "
                   f"with its point{', triangles GCPs' if (mine & gcp).any() else ''}. Rows run down.")
        figures.append(_figure(f"fig-residuals-{image.image_id}", axes.svg("column (px)", "row (px)"), caption))
    return figures


def _map_figure(result: AdjustmentResult, numbers: _Numbers) -> str:
    """The points in the problem's ENU frame, coloured by CE90, with 90% ellipses, and the GCPs."""
    enu = result.points_enu
    shown = result.point_inlier & ~result.setup.is_gcp & np.isfinite(result.ce90)
    low, high = numbers.blocks["derived"]["ce90_min_m"], numbers.blocks["derived"]["ce90_max_m"]
    pad = 0.05 * float(np.max(np.ptp(enu[:, :2], axis=0))) + 1.0
    axes = _Axes((float(enu[:, 0].min()) - pad, float(enu[:, 0].max()) + pad),
                 (float(enu[:, 1].min()) - pad, float(enu[:, 1].max()) + pad), width=560, height=520, equal=True)
    colours = _viridis((result.ce90 - (low or 0.0)) / max((high or 1.0) - (low or 0.0), 1e-12))
    # the median CE90 drawn at most 1% of the map wide, the factor 1, 2 or 5 x 10^k (never shrunk)
    typical = float(np.median(result.ce90[shown])) if shown.any() else 1.0
    scale = max(1.0, _nice_floor(0.01 * (axes.xlim[1] - axes.xlim[0]) / max(typical, 1e-9)))
    for j in np.flatnonzero(shown):
        ring = enu[j, :2] + scale * _ellipse(result.covariances_enu[j, :2, :2], 24)
        axes.line(ring[:, 0], ring[:, 1], colours[j], 0.6)
    axes.dots(enu[shown, 0], enu[shown, 1], [colours[j] for j in np.flatnonzero(shown)], 2.2)
    out = ~result.point_inlier & ~result.setup.is_gcp
    axes.dots(enu[out, 0], enu[out, 1], REJECTED, 1.5)
    if len(result.setup.gcp_enu):
        axes.triangles(result.setup.gcp_enu[:, 0], result.setup.gcp_enu[:, 1], GCP, 7.0)
        gcp = np.flatnonzero(result.setup.is_gcp)
        axes.dots(enu[gcp, 0], enu[gcp, 1], GCP, 1.5)
    # the colour bar, inside the plot's top-right corner
    x, y = axes.width - axes.right - 150, axes.top + 10
    for k, colour in enumerate(_viridis(np.linspace(0, 1, 30))):
        axes.add(f'<rect x="{x + 4 * k}" y="{y}" width="4.5" height="10" fill="{colour}"/>')
    axes.text(x - 4, y + 9, "CE90", "end", 10, pixels=True)
    lo, hi = (f"{v:.2f}" if v is not None else "–" for v in (low, high))
    axes.text(x, y + 22, f"{lo} m", "start", 10, pixels=True)
    axes.text(x + 120, y + 22, f"{hi} m", "end", 10, pixels=True)
    caption = ("Adjusted tie points in the local East/North frame of the adjustment, coloured by CE90 (from "
               f"{numbers.num('derived', ['ce90_min_m'], '.2f')} to {numbers.num('derived', ['ce90_max_m'], '.2f')} m), "
               f"each with its 90% error ellipse {'at true scale' if scale == 1 else f'drawn {scale:g} times its size'}; red dots points not estimated or rejected; triangles "
               "the GCPs' surveyed positions (black dots: adjusted).")
    return _figure("fig-map", axes.svg("East (m)", "North (m)"), caption)


def bundle_report(result: AdjustmentResult, summary: dict, title: str = "gtsam-mig bundle") -> str:
    """The bundle page (module docstring) of `result` and its `summary` (``summary.json``'s dict)."""
    residuals = residual_rows(result)
    header, rows = point_table(result)
    points = {"header": list(header), "rows": rows}
    numbers = _Numbers({"summary": summary, "residuals": {"header": list(RESIDUAL_HEADER), "rows": residuals},
                        "points": points, "derived": _derived(result, summary, residuals, points)})
    n = numbers.num
    s = numbers.blocks["summary"]
    body = [f"<h1>{html.escape(title)}</h1>",
            (f"<p>{html.escape(s['estimator'])}; images {html.escape(', '.join(im['image'] for im in s['images']))}; "
             f"{n('summary', ['tie_points'], 'd')} tie points "
            f"({n('summary', ['inlier_tie_points'], 'd')} inliers), {n('summary', ['gcps'], 'd')} GCPs; median CE90 "
            f"{n('summary', ['median_ce90_m'], '.2f')} m, LE90 {n('summary', ['median_le90_m'], '.2f')} m.</p>")]

    body.append("<h2>Global test</h2>")
    rows_ = [["reference variance (chi&sup2; / dof)", n("summary", ["reference_variance"], ".4f")],
             ["degrees of freedom", n("summary", ["dof"], "d")]]
    rows_ += [[html.escape(k), _generic(numbers, "summary", [k])] for k in _global_test_keys(s)]
    if "global_p_value" in numbers.blocks["derived"]:
        rows_.append(["p-value, P(chi&sup2;(dof) &ge; dof &times; reference variance)", n("derived", ["global_p_value"], ".3g")])
    rows_ += [["image observations", n("summary", ["observations"], "d")],
              ["in the final fit", n("summary", ["inlier_observations"], "d")],
              ["rejected", n("summary", ["rejected_observations"], "d")],
              ["dropped with their point", n("summary", ["dropped_with_their_point"], "d")],
              ["iterations", n("summary", ["iterations"], "d")], ["converged", n("summary", ["converged"])]]
    if s.get("dem_measurements"):
        rows_.insert(6, ["DEM height measurements (rejected)",
                         f"{n('summary', ['dem_measurements'], 'd')} ({n('summary', ['rejected_dem_measurements'], 'd')})"])
    body.append(_table(("", ""), rows_))

    body.append("<h2>Images</h2>")
    image_rows = []
    for i, im in enumerate(s["images"]):
        pair = [", ".join(n("summary", ["images", i, key, a], fmt) for a in (0, 1)) for key, fmt in (
            ("mean_residual_before_px", "+.3f"), ("rms_residual_before_px", ".3f"), ("mean_residual_after_px", "+.3f"),
            ("rms_residual_after_px", ".3f"))]
        image_rows.append([html.escape(im["image"]), n("summary", ["images", i, "observations"], "d"),
                           n("summary", ["images", i, "inliers"], "d"), n("derived", ["images", i, "rejected"], "d"),
                           n("derived", ["images", i, "min_p_value_in_fit"], ".3g"),
                           f"{n('derived', ['images', i, 'variance_component', 'value'], '.4f')} (r "
                           f"{n('derived', ['images', i, 'variance_component', 'redundancy'], '.1f')}, p "
                           f"{n('derived', ['images', i, 'variance_component', 'p_value'], '.3g')})", *pair,
                           *(f"{n('summary', ['images', i, 'bias_px', a], '+.3f')} &plusmn; "
                             f"{n('summary', ['images', i, 'bias_sigma_px', a], '.3f')}" for a in (0, 1)),
                           n("summary", ["images", i, "rpc_exact"])])
    body.append(_table(("image", "tie obs.", "in fit", "rejected", "smallest in-fit p", "variance component s&sup2; (r, p)",
                        "mean before (col, row)",
                        "rms before", "mean after", "rms after", "bias col &plusmn; sigma", "bias row &plusmn; sigma",
                        "RPC exact"), image_rows))
    others = [k for k in dict.fromkeys(k for im in s["images"] for k in im) if k not in IMAGE_KEYS_SHOWN and "convergence" not in k]
    if others:  # per-image figures the summary has beyond those above
        body.append(_table(("image", *map(html.escape, others)), [
            [html.escape(im["image"]), *(_generic(numbers, "summary", ["images", i, k]) if k in im else "" for k in others)]
            for i, im in enumerate(s["images"])]))
    body.append("<p class=note>Each observation is tested by T = v' Q_v^+ v against chi&sup2;(dof) (in-fit for those in "
                "the fit); 'smallest in-fit p' is the image's smallest p-value among them. The image's variance "
                "component s&sup2; = &Sigma; v' C^-1 v / r over its observations in the fit, r the sum of their redundancy "
                "numbers (Foerstner 1979; near 1 when the stated sigmas are right, like the reference variance; a noisy "
                "image raises the others' too through the points they share), with the approximate p-value "
                "P(chi&sup2;(r) &ge; &Sigma; v' C^-1 v). Residuals (measured - "
                "projected) and biases in pixels; before: the rays intersected with the RPCs as given. 'RPC exact': the "
                "adjusted RPC reproduces the adjusted model exactly (a shift folds into RPC00B; an affine term may not).</p>")
    body.append('<div class="figs">' + "".join(_residual_figures(result, numbers)) + "</div>")

    body.append("<h2>Standardised residuals against their law</h2>")
    column = {name: k for k, name in enumerate(RESIDUAL_HEADER)}
    fitted = [r for r in numbers.blocks["residuals"]["rows"] if r[column["status"]] == "inlier" and r[column["dof"]] > 0]
    if fitted:
        statistic = np.array([r[column["statistic"]] for r in fitted], dtype=float)
        dof = np.array([r[column["dof"]] for r in fitted], dtype=np.intp)
        body.append('<div class="figs">' + "".join(_law_figures("fig-law", statistic, dof, "In-fit observations")) + "</div>")

    body.append("<h2>Points</h2>")
    body.append('<div class="figs">' + _map_figure(result, numbers) + "</div>")
    if s["gcp_report"]:
        gcp_rows = [[html.escape(str(g["gcp"])), *(n("summary", ["gcp_report", k, "offset_enu_m", a], "+.3f") for a in range(3)),
                     n("summary", ["gcp_report", k, "horizontal_offset_m"], ".3f"), n("summary", ["gcp_report", k, "ce90_m"], ".3f"),
                     n("summary", ["gcp_report", k, "le90_m"], ".3f")] for k, g in enumerate(s["gcp_report"])]
        body.append("<h3>GCPs</h3>" + _table(("GCP", "dE (m)", "dN (m)", "dU (m)", "horizontal (m)", "CE90 (m)", "LE90 (m)"), gcp_rows))

    convergence = [k for k in s if "convergence" in k]
    per_image = sorted({k for im in s["images"] for k in im if "convergence" in k})
    if convergence or per_image:
        body.append("<h2>Convergence angles</h2>")
        for k in convergence:
            body.append(f"<h3>{html.escape(k)}</h3>" + _generic(numbers, "summary", [k]))
        for k in per_image:
            body.append(f"<h3>{html.escape(k)} per image</h3>" + _table(("image", html.escape(k)), [
                [html.escape(im["image"]), _generic(numbers, "summary", ["images", i, k]) if k in im else ""]
                for i, im in enumerate(s["images"])]))

    body.append("<h2>Reliability</h2>")
    body.append(_generic(numbers, "summary", ["reliability"]))
    body.append("<p class=note>Baarda's reliability at the test level alpha and power above: the minimal detectable "
                "bias (MDB, px) of each observation in the fit, and the largest shift of a point that a blunder just "
                "below it can cause. A tie point seen by two images has a direction no residual tests (along its "
                "epipolar line): it cannot be tested, and no bound is given.</p>")

    body.append("<h2>Rejected observations</h2>")
    body.append(_rejected_table(numbers))
    if s["notes"]:
        body.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(str(note))}</li>" for note in s["notes"]) + "</ul>")
    return _page(title, body, numbers)


def _rejected_table(numbers: _Numbers) -> str:
    column = {name: k for k, name in enumerate(RESIDUAL_HEADER)}
    rows = numbers.blocks["residuals"]["rows"]
    rejected = [k for k, r in enumerate(rows) if r[column["status"]] != "inlier"]
    if not rejected:
        return "<p>None: every observation is in the final fit.</p>"
    rejected.sort(key=lambda k: -(rows[k][column["statistic"]] or 0.0))
    shown = rejected[:MAX_REJECTED_ROWS]
    fields = ("col", "row", "residual_col_px", "residual_row_px", "statistic", "dof", "p_value")
    formats = (".1f", ".1f", "+.3f", "+.3f", ".4g", "d", ".3g")
    table = [[html.escape(str(rows[k][column["image"]])), html.escape(str(rows[k][column["point_id"]])), rows[k][column["kind"]],
              *(numbers.num("residuals", ["rows", k, column[f]], fmt) for f, fmt in zip(fields, formats)),
              html.escape(rows[k][column["status"]]),
              numbers.num("residuals", ["rows", k, column["rejected_in_pass"]], "d") if rows[k][column["rejected_in_pass"]] != "" else ""]
             for k in shown]
    note = (f"<p class=note>{numbers.num('summary', ['rejected_observations'], 'd')} observations rejected and "
            f"{numbers.num('summary', ['dropped_with_their_point'], 'd')} dropped with their point"
            + (f"; the {MAX_REJECTED_ROWS} with the largest statistics shown (all in residuals.csv)" if len(rejected) > len(shown) else "")
            + ". The statistic is the one that rejected the observation (withheld against the fit of the rest); "
              "'point_dropped': kept by the tests, but its point was left with too few views.</p>")
    return note + _table(("image", "point", "kind", "col", "row", "v col (px)", "v row (px)", "T", "dof", "p", "status",
                          "pass"), table, 3)


def _page(title: str, body: list[str], numbers: _Numbers) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{STYLE}</style></head><body>\n" + "\n".join(body) + "\n" + numbers.scripts() + "</body></html>\n")


def write_report(path: str | Path, page: str) -> Path:
    """Write a page from :func:`bundle_report` or :func:`locate_report`."""
    path = Path(path)
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(f"cannot write the report: {exc}", path) from exc
    return path


# --- the locate page ---------------------------------------------------------------------------------------------


def locate_report(document: dict, title: str = "gtsam-mig locate") -> str:
    """The locate page (module docstring) of a ``gtsam-mig locate --json`` object (plain or ``--robust``)."""
    numbers = _Numbers({"summary": document})
    n = numbers.num
    d = numbers.blocks["summary"]
    ids = list(d["residuals"])
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>One ground point from {n('summary', ['n_images'], 'd')} images"
            + (" (robust: the inliers' final fit)" if "robust" in d else "") + ".</p>"]
    body.append("<h2>Point</h2>" + _table(("", ""), [
        ["longitude, latitude (deg)", (f"{n('summary', ['point_geodetic', 'longitude'], '.9f')}, "
                                      f"{n('summary', ['point_geodetic', 'latitude'], '.9f')}")],
        ["ellipsoidal height (m)", n("summary", ["point_geodetic", "height"], ".4f")],
        ["CE90 (m)", n("summary", ["ce90"], ".4f")], ["CE90, circular-equivalent (m)", n("summary", ["ce90_circular"], ".4f")],
        ["LE90 (m)", n("summary", ["le90"], ".4f")],
        ["ENU covariance (m&sup2;)", "<br>".join(" ".join(n("summary", ["covariance_enu", r, c], "+.4e") for c in range(3))
                                             for r in range(3))],
        ["iterations", f"{n('summary', ['iterations'], 'd')} ({html.escape(str(d['convergence_reason']))})"],
    ]))
    covariance = np.array(d["covariance_enu"], dtype=float)
    ring = _ellipse(covariance[:2, :2])
    radius = float(d["ce90"])
    limit = 1.15 * max(float(np.max(np.abs(ring))), radius)
    axes = _Axes((-limit, limit), (-limit, limit), width=380, height=360, equal=True)
    angle = np.linspace(0, 2 * np.pi, 97)
    axes.line(radius * np.cos(angle), radius * np.sin(angle), "#888", 1.0, "4 3")
    axes.line(ring[:, 0], ring[:, 1], INLIER, 2.0)
    axes.dots([0.0], [0.0], GCP, 2.5)
    figures = [_figure("fig-ellipse", axes.svg("East (m)", "North (m)"),
                       f"The point's 90% error ellipse (blue) about the estimate, and the CE90 circle (dashed, radius "
                       f"{n('summary', ['ce90'], '.3f')} m).")]

    z = np.array([d["standardized_residuals"][i] for i in ids], dtype=float)
    limit = max(4.0, 1.1 * float(np.max(np.abs(z))))
    axes = _Axes((-limit, limit), (-limit, limit), width=380, height=360, equal=True)
    bound = float(np.sqrt(stats.chi2.ppf(0.999, 2)))
    axes.line(bound * np.cos(angle), bound * np.sin(angle), "#888", 1.0, "4 3")
    rejected = {r["image_id"] for r in d.get("robust", {}).get("rejected", [])}
    axes.segments(np.zeros(len(z)), np.zeros(len(z)), z[:, 0], z[:, 1], INLIER, 1.2)
    axes.dots(z[:, 0], z[:, 1], INLIER, 2.5)
    figures.append(_figure("fig-image-residuals", axes.svg("column / sigma", "row / sigma"),
                           "Each image's residual (measured - projected) over the standard deviations of its components "
                           "(the w-tests); dashed: radius sqrt(chi&sup2;_2(0.999))."))
    flat = z.ravel()
    figures.append(_normal_histogram("fig-law-hist", flat, "The standardised residual components (two per image) against "
                                                           "the N(0, 1) density (red) for the same count."))
    figures.append(_qq_figure("fig-law-qq", np.sort(flat), "QQ plot of the standardised residual components against N(0, 1)."))
    body.append('<div class="figs">' + "".join(figures) + "</div>")

    body.append("<h2>Global test</h2>" + _table(("", ""), [
        ["reference variance", n("summary", ["reference_variance"], ".4f")], ["degrees of freedom", n("summary", ["dof"], "d")],
        ["p-value", n("summary", ["reference_variance_p_value"], ".3g")]]))
    if "robust" in d:
        body.append("<h3>Robust estimation</h3>" + _table(("", "all images", "inliers"), [
            [k.replace("_", " "), n("summary", ["robust", "global_before", k], fmt), n("summary", ["robust", "global_after", k], fmt)]
            for k, fmt in (("reference_variance", ".4f"), ("chi_square", ".4f"), ("dof", "d"), ("p_value", ".3g"))]))

    body.append("<h2>Images</h2>")
    reliability = {r["image_id"]: k for k, r in enumerate(d["reliability"]["images"])}
    robust = {r["image_id"]: k for k, r in enumerate(d.get("robust", {}).get("images", []))}
    header = ["image", "v col", "v row", "v col / sigma", "v row / sigma", "redundancy", "MDB (px)", "testable directions",
              "largest undetectable shift (m)"]
    robust_fields = (("statistic", ".4g"), ("dof", "d"), ("p_value", ".3g"), ("robust_weight", ".3f"), ("inlier", ""))
    if robust:
        header += ["T", "dof", "p", "robust weight", "inlier"]
    rows = []
    for image_id in list(dict.fromkeys([*ids, *robust])):
        row = [html.escape(image_id)]
        if image_id in d["residuals"]:
            row += [n("summary", [key, image_id, a], fmt) for key, fmt in (("residuals", "+.4f"), ("standardized_residuals", "+.3f"))
                    for a in (0, 1)]
        else:
            row += [""] * 4
        if image_id in reliability:
            k = reliability[image_id]
            row += [n("summary", ["reliability", "images", k, f], fmt) for f, fmt in
                    (("redundancy", ".3f"), ("mdb_px", ".4g"), ("testable_directions", "d"), ("max_undetectable_shift_m", ".4g"))]
        else:
            row += [""] * 4
        if robust:
            k = robust[image_id]
            row += [n("summary", ["robust", "images", k, f], fmt or ".4g") for f, fmt in robust_fields]
        rows.append(row)
    body.append(_table(header, rows))
    if rejected:
        body.append(f"<p>Rejected images: {html.escape(', '.join(sorted(rejected)))}.</p>")

    body.append("<h2>Reliability</h2>")
    body.append(_table(("", ""), [[html.escape(k), _generic(numbers, "summary", ["reliability", k])]
                                  for k in d["reliability"] if k != "images"]))
    body.append("<p class=note>Baarda's reliability of the fit: each image's minimal detectable bias (MDB) at the test "
                "level and power above, and the largest shift of the point an undetected blunder can cause "
                "(none when some direction is untestable: a point seen by two images).</p>")
    return _page(title, body, numbers)
