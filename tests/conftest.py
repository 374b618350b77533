"""Shared fixtures: the shipped reference testbed."""

from __future__ import annotations

import pytest

from gtsam_mig.io import datasets


@pytest.fixture(scope="session")
def log10():
    """The 10-image projector log with the producing program's own result."""
    return datasets.reference_log10()


@pytest.fixture(scope="session")
def testbed():
    """The 1000-image projector log."""
    return datasets.reference_testbed()
