"""What the Landsat tests never ran: the text report of the tables, and delta(t) of the filter."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.experiments.levine1981 import format_report, reproduce
from gtsam_mig.landsat.filter import ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import DEVIATIONS, MSSGeometry


@pytest.fixture(scope="module")
def report():
    return reproduce(quick=True, sets=20, samples=40)


def test_format_report_prints_every_table(report):
    text = format_report(report)
    lines = text.splitlines()
    t1 = report["table1"]
    ours = next(line for line in lines if line.strip().startswith("ours") and "." in line)
    assert ours.split()[1:] == [f"{t1['ours'][d]:.1f}" for d in DEVIATIONS]
    assert f"condition number of M: {t1['ours']['condition']:.3g}" in text
    t3 = report["table3"]
    assert f"{t3['ours']['RAD']:9.2f}" in text and f"{t3['paper']['R rate']:9.2f}" in text
    for example in report["examples"]:
        assert any(line.startswith(f"{example['example']:>3} {example['layout']:>3} {example['n']:>2}") for line in lines)
    cells = [line for line in lines if line.startswith("  N=")]
    assert len(cells) == len(report["table6"])
    for cell, line in zip(report["table6"], cells):
        assert f"{cell['dist90']:6.1f}" in line and f"{cell['paper']['dist90']:6.1f}" in line
    claim = report["claim_dist90_under_40m_for_sigma1_le_20_and_n_ge_4"]
    assert lines[-1].startswith("Paper's claim") and ("holds" if claim["holds"] else "FAILS") in lines[-1]
    assert f"worst {claim['worst']:.1f} m" in lines[-1]


def test_deviation_is_alpha_plus_beta_t():
    """delta(t) = alpha + beta t (eq 18), and mu delta(t) is the correction at a point imaged at t."""
    geometry = MSSGeometry()
    rng = np.random.default_rng(4)
    locations = rng.uniform(-0.9, 0.9, (15, 2)) * geometry.half_size
    points = [ControlPoint(p, d) for p, d in zip(locations, rng.normal(0, 30, (15, 2)))]
    solution = ControlPointFilter(geometry, rates=True).fit(points)
    assert solution.beta is not None and np.any(solution.beta)
    np.testing.assert_array_equal(solution.deviation(), solution.alpha)
    np.testing.assert_allclose(solution.deviation(7.5), solution.alpha + 7.5 * solution.beta, rtol=1e-15)
    mu, times = solution.geometry_partials(locations[:4])
    expected = np.einsum("kij,kj->ki", mu, np.array([solution.deviation(t) for t in times]))
    np.testing.assert_allclose(solution.correction(locations[:4]), expected, rtol=1e-12, atol=1e-9)
    without_rates = ControlPointFilter(geometry).fit(points)
    np.testing.assert_array_equal(without_rates.deviation(123.0), without_rates.alpha)
