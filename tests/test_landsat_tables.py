"""Levine's Tables 1, 3-6 reproduced (quick settings) and the ``gtsam-mig landsat`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.experiments.levine1981 import (
    EXAMPLES,
    LAYOUTS_KM,
    PAPER_TABLE3,
    PAPER_TABLE4_T,
    PAPER_TABLE5,
    PAPER_TABLE6,
    random_layout,
    run_example,
    separation,
    table3,
    table6_cell,
)
from gtsam_mig.landsat.mss import MSSGeometry


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry()


def test_layouts_match_the_stated_n_and_h():
    for example, (layout, _, _) in EXAMPLES.items():
        n, name, h_km = PAPER_TABLE5[example][:3]
        locations = np.array(LAYOUTS_KM[layout]) * 1e3
        assert name == layout and len(locations) == n
        assert separation(locations) / 1e3 == pytest.approx(h_km, abs=0.05)


@pytest.mark.parametrize("example", [1, 4, 7, 9])
def test_examples_theory_near_the_paper(geometry, example):
    result = run_example(example, geometry, samples=150)
    for key in ("g1_90", "g2_90", "dist_90"):
        assert result.theory[key] == pytest.approx(PAPER_TABLE4_T[key][example - 1], rel=0.15), key
        assert result.model[key] == pytest.approx(result.theory[key], rel=0.2), key


def test_table3_near_the_paper(geometry):
    ours = table3(geometry)
    for key, paper in PAPER_TABLE3.items():
        assert ours[key] == pytest.approx(paper, rel=0.15), key


def test_random_layouts_respect_separation_and_border(geometry):
    rng = np.random.default_rng(0)
    points = random_layout(geometry, 4, rng, 75e3)
    distances = np.linalg.norm(points[:, None] - points[None], axis=2)[np.triu_indices(4, 1)]
    assert distances.min() >= 75e3
    assert np.all(geometry.contains(points, margin=5000.0 - 1e-6))


@pytest.mark.parametrize("n,sigma1", [(4, 20.0), (10, 10.0)])
def test_table6_cells_near_the_paper(geometry, n, sigma1):
    cell = table6_cell(geometry, n, sigma1, sets=80)
    ct, at, dist = PAPER_TABLE6[(n, int(sigma1))]
    assert cell.dist90 == pytest.approx(dist, rel=0.2)
    assert cell.ct90 == pytest.approx(ct, rel=0.25) and cell.at90 == pytest.approx(at, rel=0.25)
    assert sum(cell.selected.values()) == 80


def test_cli_quick_json(capsys):
    assert main(["landsat", "--quick", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"table1", "table3", "examples", "table6", "claim_dist90_under_40m_for_sigma1_le_20_and_n_ge_4"} <= set(report)
    assert len(report["examples"]) == 9
    assert report["claim_dist90_under_40m_for_sigma1_le_20_and_n_ge_4"]["holds"] is True
