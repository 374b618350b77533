"""plumbing.compiled.setting_kept: the route setting GTSAM_MIG_NUMBA as it was after a block that switches it
(numba or not)."""

from __future__ import annotations

import os

import pytest

from gtsam_mig.plumbing import compiled


@pytest.mark.parametrize("before", [None, "0"])
def test_setting_kept_restores_the_route_setting(monkeypatch, before):
    """compiled.setting_kept leaves GTSAM_MIG_NUMBA as it found it (unset, or its value), also when
    the block raises."""
    if before is None:
        monkeypatch.delenv("GTSAM_MIG_NUMBA", raising=False)
    else:
        monkeypatch.setenv("GTSAM_MIG_NUMBA", before)
    with compiled.setting_kept():
        os.environ["GTSAM_MIG_NUMBA"] = "1"
    assert os.environ.get("GTSAM_MIG_NUMBA") == before
    with pytest.raises(RuntimeError), compiled.setting_kept():
        os.environ["GTSAM_MIG_NUMBA"] = "1"
        raise RuntimeError("inside")
    assert os.environ.get("GTSAM_MIG_NUMBA") == before
