"""The CSM linescan model (Mars CTX) against the DigitalGlobe pushbroom (WorldView-1): ground-to-image
and ground-to-image with partials B and A, per point, vectorised over 1000 points, in one run.

    python benchmarks/bench_csm.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from timing import best_time

from gtsam_mig.io import datasets
from gtsam_mig.sensors.csm_isd import read_csm_isd
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.pushbroom import _image_to_ground

CTX = Path(__file__).resolve().parents[1] / "tests" / "data" / "ctx_syrtis" / "P15_006844_2009_XN_20N286W.lev1.json"
N_POINTS = 1000


def main() -> None:
    rng = np.random.default_rng(0)
    image = read_digitalglobe_isd(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))
    dg, g = image.model(), image.geometry
    pixels = np.column_stack(
        [rng.uniform(0, g.camera.n_samples - 1, N_POINTS), rng.uniform(0, g.n_lines - 1, N_POINTS)]
    )
    dg_ground = _image_to_ground(g, pixels, 83.0, np.zeros((N_POINTS, 18)))

    csm = read_csm_isd(CTX)
    c = csm.geometry
    pixels = np.column_stack([rng.uniform(0, c.n_samples, N_POINTS), rng.uniform(0, c.n_lines, N_POINTS)])
    csm_ground = csm.image_to_ground_many(pixels, 0.0)

    rows = [
        ("ground-to-image", lambda: dg.ground_to_image(dg_ground), lambda: csm.ground_to_image(csm_ground)),
        ("with partials B, A", lambda: dg.project(dg_ground), lambda: csm.project(csm_ground)),
    ]
    print(f"Per ground point (us), {N_POINTS} points vectorised; CSM = CTX {CTX.name}, DG = WorldView-1")
    print(f"{'':>20} {'DG pushbroom':>13} {'CSM linescan':>13} {'CSM / DG':>9}")
    for label, run_dg, run_csm in rows:
        t_dg = best_time(run_dg)[0] / N_POINTS
        t_csm = best_time(run_csm)[0] / N_POINTS
        print(f"{label:>20} {1e6 * t_dg:13.1f} {1e6 * t_csm:13.1f} {t_csm / t_dg:9.2f}")


if __name__ == "__main__":
    main()
