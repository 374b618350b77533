"""Scene reports: per-pixel, over-the-scene and worst-pixel 90% errors with the rate term,
against the filter's own eq (16) and an end-to-end simulation through the GTSAM filter."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.experiments.levine1981 import LAYOUTS_KM
from gtsam_mig.landsat.filter import ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES, MSSGeometry
from gtsam_mig.landsat.report import plot_error_map, scene_report
from gtsam_mig.plumbing.errors import InputError

SIGMAS = np.array([20.0, 24.0])


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry()


@pytest.fixture(scope="module")
def layout():
    return np.array(LAYOUTS_KM["E"]) * 1e3


def _zero_points(locations):
    return [ControlPoint(p, [0.0, 0.0]) for p in locations]


def test_map_estimate_of_all_six_is_eq16(geometry, layout):
    """All six deviations estimated with their Table 2 prior and no rates: the error of the
    estimate is its posterior covariance, so every pixel's covariance is eq (16)."""
    solution = ControlPointFilter(geometry, *SIGMAS, DEVIATIONS, prior=TABLE2_DEVIATIONS).fit(_zero_points(layout))
    report = scene_report(solution, grid=5, include_rates=False, samples=200)
    np.testing.assert_allclose(report.covariances, solution.residual_covariance(report.points), rtol=1e-6, atol=1e-6)


def test_scene_figures_against_an_end_to_end_simulation(geometry, layout):
    """Draw deviations and rates from Table 2 and CP errors, run the GTSAM filter, measure the
    actual residual over the grid: per-pixel sigmas, 90% of pixels and the 90% scene maximum."""
    filt = ControlPointFilter(geometry, *SIGMAS, ("P", "R", "Y"))
    solution = filt.fit(_zero_points(layout))
    report = scene_report(solution, grid=9, samples=4000)
    points = report.points
    mu_grid, t_grid = geometry.partials(points), geometry.time_and_angle(points)[0]
    mu_cp, t_cp = solution.design.mu, solution.times
    cols = [DEVIATIONS.index(n) for n in solution.names]
    sd = np.array([TABLE2_DEVIATIONS[d] for d in DEVIATIONS] + [TABLE2_RATES[d] for d in DEVIATIONS])
    rng = np.random.default_rng(21)
    residuals = []
    for _ in range(700):
        z = rng.normal(0.0, sd)
        dx = mu_cp @ z[:6] + t_cp[:, None] * (mu_cp @ z[6:]) + rng.normal(0.0, SIGMAS, size=(len(layout), 2))
        estimate = filt.solve([ControlPoint(p, d) for p, d in zip(layout, dx)], mu_cp[:, :, cols], t_cp).alpha
        residuals.append(mu_grid @ z[:6] + t_grid[:, None] * (mu_grid @ z[6:]) - mu_grid[:, :, cols] @ estimate)
    r = np.array(residuals)  # (samples, grid, 2)
    np.testing.assert_allclose(r.std(axis=0), np.sqrt(np.diagonal(report.covariances, axis1=1, axis2=2)), rtol=0.1)
    distance = np.linalg.norm(r, axis=2)
    assert report.scene90["dist"] == pytest.approx(np.quantile(distance, 0.9), rel=0.05)
    assert report.worst90["dist"] == pytest.approx(np.quantile(distance.max(axis=1), 0.9), rel=0.07)
    assert report.worst90["ct"] == pytest.approx(np.quantile(np.abs(r[:, :, 0]).max(axis=1), 0.9), rel=0.07)
    # the worst pixel is what a whole-scene specification sees: ~1.5x the 90% of pixels
    assert 1.3 < report.worst90["dist"] / report.scene90["dist"] < 1.8


def test_rate_term_and_sec3_theory(geometry, layout):
    """Without rates the brute-force scene maximum agrees with sec III's analytic gamma_1, gamma_2
    (four corner deviations; Table 4 T vs M); the unestimated rates add most at the frame ends."""
    solution = ControlPointFilter(geometry, *SIGMAS, ("P", "R", "Y")).fit(_zero_points(layout))
    still = scene_report(solution, include_rates=False, samples=4000)
    moving = scene_report(solution, include_rates=True, samples=4000)
    for key in ("ct", "at"):
        assert still.worst90[key] == pytest.approx(still.levine90[key], rel=0.05)
    assert still.worst90["dist"] == pytest.approx(still.levine90["dist"], rel=0.07)  # the Gamma approximation
    added = np.diagonal(moving.covariances - still.covariances, axis1=1, axis2=2)
    along = np.abs(still.points[:, 1])
    assert np.all(added > -1e-9)
    # the rate term grows with the time from the scene centre: ~ (rate x t)^2 (sec V: 8.6 m at 15 s)
    assert added[along == along.max()].mean() > 20 * added[along == along.min()].mean()
    assert np.sqrt(added[along == along.max(), 1].mean()) == pytest.approx(
        TABLE2_RATES["P"] * 0.713 * geometry.duration / 2, rel=0.25)


def test_error_map_png(geometry, layout, tmp_path):
    pytest.importorskip("matplotlib")
    solution = ControlPointFilter(geometry, *SIGMAS, "auto").fit(_zero_points(layout))
    path = plot_error_map(scene_report(solution, grid=7, samples=200), tmp_path / "map.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_report_inputs(geometry, layout):
    solution = ControlPointFilter(geometry, *SIGMAS, "auto").fit(_zero_points(layout))
    with pytest.raises(InputError):
        scene_report(solution, probability=1.5)
    with pytest.raises(InputError):
        scene_report(solution, grid=1)


def test_error_map_names_the_extra_without_matplotlib(geometry, layout, tmp_path, monkeypatch):
    import sys

    from gtsam_mig.plumbing.errors import MigError

    report = scene_report(ControlPointFilter(geometry, *SIGMAS, "auto").fit(_zero_points(layout)), grid=5, samples=200)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MigError, match=r"gtsam-mig\[plots\]"):
        plot_error_map(report, tmp_path / "map.png")


def test_report_of_a_solve_with_known_partials(geometry, layout):
    """ControlPointFilter.solve (partials of the estimated deviations only) gives the same report as fit."""
    filt = ControlPointFilter(geometry, *SIGMAS, ("P", "R", "Y"))
    fitted = filt.fit(_zero_points(layout))
    solved = filt.solve(_zero_points(layout), *filt.design(layout))
    a, b = scene_report(fitted, grid=5, samples=200), scene_report(solved, grid=5, samples=200)
    np.testing.assert_allclose(a.covariances, b.covariances, rtol=1e-9)
    assert a.worst90 == b.worst90
