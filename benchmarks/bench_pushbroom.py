"""The physical pushbroom model: ground-to-image and partials per point, vectorised vs one at a
time, and MIG with n = 10, 100, 1000 synthetic physical models against the linearized testbed.

    python benchmarks/bench_pushbroom.py
"""

from __future__ import annotations

import numpy as np
from timing import best_time

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.experiments.synthetic import SyntheticTestbed, balanced_indices
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.pushbroom import _image_to_ground


def main() -> None:
    image = read_digitalglobe_isd(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))
    model = image.model()
    g = image.geometry
    rng = np.random.default_rng(0)
    pixels = np.column_stack([rng.uniform(0, g.camera.n_samples - 1, 200), rng.uniform(0, g.n_lines - 1, 200)])
    ground = _image_to_ground(g, pixels, 83.0, np.zeros((200, 18)))

    t_vec = best_time(lambda: model.ground_to_image(ground))[0] / 200
    t_one = best_time(lambda: [model.ground_to_image(p) for p in ground[:40]])[0] / 40
    p_vec = best_time(lambda: model.project(ground))[0] / 200
    p_one = best_time(lambda: [model.project(p[None, :]) for p in ground[:40]])[0] / 40
    print("WorldView-1 physical model, per ground point (us):")
    print(f"{'':>22} {'vectorised':>11} {'one at a time':>14} {'ratio':>6}")
    print(f"{'ground-to-image':>22} {1e6 * t_vec:11.1f} {1e6 * t_one:14.1f} {t_one / t_vec:6.1f}")
    print(f"{'with partials B, A':>22} {1e6 * p_vec:11.1f} {1e6 * p_one:14.1f} {p_one / p_vec:6.1f}")

    testbed = SyntheticTestbed.generate()
    physical = testbed.observation_set()
    reference = ObservationSet(datasets.reference_testbed().observations())
    print("\nMIG wall time (s): synthetic physical models vs the linearized reference testbed")
    print(f"{'n':>5} {'physical':>9} {'linearized':>11} {'ratio':>7}")
    for n in (10, 100, 1000):
        t_phys, _ = best_time(lambda: geoposition(physical.subset(balanced_indices(n))), 1)
        t_lin, _ = best_time(lambda: geoposition(reference.subset(datasets.balanced_subset(n))), 3)
        print(f"{n:>5} {t_phys:9.3f} {t_lin:11.4f} {t_phys / t_lin:7.0f}")


if __name__ == "__main__":
    main()
