"""What the command line prints besides results: progress lines, worded warnings, errors, --help's cost."""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import time
import warnings

from gtsam_mig.cli.common import command
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import ProgressBar, end_line

HELP = "import sys; from gtsam_mig.cli import main; sys.argv = ['gtsam-mig', '--help']; main()"
#: Modules that printing --help must not import (each costs from 0.1 to several seconds).
HEAVY = ("numba", "scipy", "scipy.stats", "gtsam", "pyproj", "rasterio", "cv2", "matplotlib", "dask")


def test_a_bar_ends_its_line_before_anything_else_is_printed():
    stream = io.StringIO()
    bar = ProgressBar(stream, heartbeat=None)
    bar(1, 3, "phase one")
    assert not stream.getvalue().endswith("\n")
    end_line()
    assert stream.getvalue().endswith("\n")
    end_line()  # nothing open: nothing written
    assert stream.getvalue().count("\n") == 1
    bar(3, 3, "done")
    end_line()
    assert stream.getvalue().count("\n") == 2  # a finished bar ends its own line, once


def test_a_nested_bar_starts_on_a_line_of_its_own():
    stream = io.StringIO()
    outer, inner = ProgressBar(stream, heartbeat=None), ProgressBar(stream, heartbeat=None)
    outer(1, 4, "inputs read")
    inner(0, 5, "pass 1")
    lines = stream.getvalue().split("\n")
    assert len(lines) == 2 and "inputs read" in lines[0] and "pass 1" in lines[1] and "inputs" not in lines[1]
    end_line()


def test_eta_only_where_asked_and_never_before_a_step():
    stream = io.StringIO()
    even = ProgressBar(stream, heartbeat=None)
    even(0, 4, "start")
    assert "eta" not in stream.getvalue()  # no step done: no basis for an estimate
    even(1, 4, "chunk")
    assert "eta" in stream.getvalue()
    end_line()
    phases = io.StringIO()
    uneven = ProgressBar(phases, eta=False, heartbeat=None)
    uneven(3, 4, "MIG n=1000")
    assert "eta" not in phases.getvalue() and "MIG n=1000" in phases.getvalue()
    end_line()


def test_a_silent_phase_still_shows_its_elapsed_time():
    stream = io.StringIO()
    bar = ProgressBar(stream, eta=False, heartbeat=0.05)
    bar(0, 1, "first robust pass")
    time.sleep(0.5)  # the work reports nothing meanwhile
    redraws = stream.getvalue().count("first robust pass")
    bar(1, 1, "done")
    time.sleep(0.1)
    assert redraws >= 3 and stream.getvalue().endswith("\n")
    after = stream.getvalue()
    time.sleep(0.15)
    assert stream.getvalue() == after  # a finished bar stops redrawing


def test_nothing_is_drawn_after_the_command_has_ended_the_line():
    """A delayed bar whose run ended early (end_line, as every command does on its way out) stays quiet."""
    stream = io.StringIO()
    bar = ProgressBar(stream, delay=0.2, heartbeat=0.05)
    bar(0, 3, "reading")  # within the delay: not drawn
    end_line()
    time.sleep(0.4)
    assert stream.getvalue() == ""
    bar(1, 3, "reading")  # called again: it draws (the delay has passed) and ticks
    time.sleep(0.2)
    assert stream.getvalue().count("reading") >= 2
    end_line()


def test_warnings_are_worded_once_and_errors_start_a_fresh_line(capsys):
    @command
    def run(args: argparse.Namespace) -> None:
        ProgressBar(heartbeat=None)(1, 2, "working")
        for _ in range(3):
            warnings.warn("ERR_BIAS of img_01 is unknown; assuming 4 m", UserWarning, stacklevel=1)
        raise InputError("--threshold -1: must be positive")

    try:
        run(argparse.Namespace())
    except InputError as exc:
        print(f"gtsam-mig: error: {exc}", file=sys.stderr)  # as main() does
    err = capsys.readouterr().err
    lines = err.split("\n")
    assert "gtsam-mig: warning: ERR_BIAS of img_01 is unknown; assuming 4 m (3 times)" in lines
    assert "gtsam-mig: error: --threshold -1: must be positive" in lines  # not glued to the bar's line
    assert "UserWarning" not in err and ".py:" not in err


def _fastest(code: str, runs: int = 3) -> float:
    best = float("inf")
    for _ in range(runs):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
        best = min(best, time.perf_counter() - start)
    return best


def test_help_imports_no_heavy_module_and_costs_little_more_than_numpy():
    """--help imports only the parsers: no numba, scipy, gtsam, pyproj (``-X importtime``), and takes
    at most twice as long as an interpreter that imports numpy (which the parsers' modules use)."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-c", HELP], capture_output=True, text=True, check=True)
    assert "usage: gtsam-mig" in done.stdout
    imported = {line.split("|")[-1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")}
    assert {"gtsam_mig.cli.main", "argparse"} <= imported
    assert not [m for m in imported if m in HEAVY or m.split(".")[0] in HEAVY]
    baseline = _fastest("import argparse, json, numpy")
    assert _fastest(HELP) < 2.0 * baseline + 0.05


def test_synthetic_shows_the_solver_phase_of_its_long_step(monkeypatch):
    """`synthetic` sat at 3/4 for a minute: its MIG's own phases now reach the bar's label, in the same step."""
    import numpy as np

    from gtsam_mig.cli.testbeds import synthetic_table
    from gtsam_mig.experiments import synthetic
    from gtsam_mig.io import datasets
    from gtsam_mig.io.projector_log import read_projector_log

    log = read_projector_log(datasets.data_path("hourmig10.txt"))

    class Small:  # the shipped 10-image log stands in for the 1000 pushbroom models
        truth_ecef = np.zeros(3)

        def observation_set(self):
            return self

        def subset(self, indices):
            return log.observations()

    monkeypatch.setattr(synthetic.SyntheticTestbed, "generate", classmethod(lambda cls, seed: Small()))
    monkeypatch.setattr(synthetic, "balanced_indices", lambda n: list(range(n)))
    calls = []
    synthetic_table(sizes=(10, 100), progress=lambda *a: calls.append(a))
    solver = [c for c in calls if c[2].startswith("MIG n=100, ")]
    assert solver and all(c[:2] == (2, 3) for c in solver) and solver[-1][2] == "MIG n=100, marginals"
    assert any("Gauss-Newton step" in c[2] for c in solver) and calls[-1] == (3, 3, "done")


def test_library_deprecations_stay_hidden_as_python_hides_them(capsys):
    @command
    def run(args: argparse.Namespace) -> None:
        warnings.warn("numpy.something is deprecated", DeprecationWarning, stacklevel=1)
        warnings.warn("the RPC is used outside its validity box", UserWarning, stacklevel=1)

    run(argparse.Namespace())
    err = capsys.readouterr().err
    assert "deprecated" not in err and "gtsam-mig: warning: the RPC is used outside its validity box" in err
