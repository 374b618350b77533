"""``mig.build_graph`` takes the observations as the other entry points do (README, "Blunders").

``geoposition`` and ``batched_projection_factor`` accept a plain list of ImageObservation; the
graph builder's per-image forms should too (or refuse it with a MigError), not fail inside with
an AttributeError.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_mig.estimation.mig import build_graph, geoposition
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets


@pytest.mark.parametrize("form", ["per_image", "linearized"])
def test_build_graph_accepts_a_list_like_the_batched_form(form):
    observations = datasets.reference_testbed().observations()[:10]
    frame = LocalFrame(geoposition(observations).point_ecef)
    key = gtsam.symbol("x", 7)
    from_set, values = build_graph(ObservationSet(observations), frame, key, form)
    from_list, _ = build_graph(list(observations), frame, key, form)
    shifted = gtsam.Values()
    shifted.insert(key, np.array([0.3, -0.2, 0.5]))  # away from the origin, where every error is ~0
    assert from_list.size() == from_set.size()
    assert from_list.error(shifted) == pytest.approx(from_set.error(shifted), rel=1e-12)
