"""Every script in examples/ runs (in its fast mode) so none rots."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parent.parent / "examples").glob("*.py"))


def test_there_are_examples():
    assert EXAMPLES


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script):
    completed = subprocess.run(
        [sys.executable, str(script), "--quick"], capture_output=True, text=True, timeout=600
    )
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.strip()


def test_the_landsat_example_writes_a_file_the_command_reads_as_the_script_does(tmp_path):
    """The CP file carries its sigmas: `landsat-filter` with its defaults rejects what the script
    rejects (the blunder CP0 only) and passes the same global test."""
    import json

    script = Path(__file__).parent.parent / "examples" / "landsat_control_points.py"
    shown = subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], capture_output=True, text=True,
                           timeout=600, check=True).stdout
    assert "rejected as outliers (chi-square 99%): ['CP0']" in shown and "(passed)" in shown
    document = json.loads(subprocess.run(
        [sys.executable, "-m", "gtsam_mig.cli.main", "landsat-filter", str(tmp_path / "control_points.csv"), "--json"],
        capture_output=True, text=True, timeout=600, check=True).stdout)
    assert document["outliers"]["rejected_ids"] == ["CP0"] and document["solution"]["global_test"]["passed"]
