"""How well the physical pushbroom model agrees with each ISD file's own RPC, on a dense grid.

For each shipped WorldView-1 file: image-to-ground of a 50 x 50 grid of pixels over the whole
image at the bottom and top of the RPC's height range, then the RPC's ground-to-image of those
points; the table gives the maximum and RMS disagreement (pixels), where the worst one is, the
maximum away from the first 2,000 lines, and the maximum with each line-of-sight correction
switched off. ``tests/test_pushbroom.py`` asserts the same numbers.

    python benchmarks/pushbroom_vs_rpc.py
"""

from __future__ import annotations

import numpy as np

from gtsam_mig.geodesy.frames import ECEF, GEODETIC, transform
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.progress import ProgressBar
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.pushbroom import Corrections, _image_to_ground

GRID = 50
SWITCHED_OFF = {"aberration": Corrections(False, True, True), "light time": Corrections(True, False, True),
                "refraction": Corrections(True, True, False)}


def disagreement(image, corrections: Corrections | None, grid: np.ndarray) -> np.ndarray:
    """|RPC(physical^-1(pixel, h)) - pixel| (px) at the bottom and top of the RPC's height range."""
    c = image.rpc.coefficients
    geometry = image.model(corrections).geometry
    out = []
    for h in c.height_offset + c.height_scale * np.array([-1.0, 1.0]):
        ground = _image_to_ground(geometry, grid, h, np.zeros((len(grid), 18)))
        out.append(np.linalg.norm(image.rpc.ground_to_image(transform(ground, ECEF, GEODETIC)) - grid, axis=1))
    return np.concatenate(out)


def main() -> None:
    rows = []
    progress = ProgressBar()
    steps = len(datasets.WORLDVIEW1_FILES) * (1 + len(SWITCHED_OFF))
    for name in datasets.WORLDVIEW1_FILES:
        image = read_digitalglobe_isd(datasets.data_path(name))
        g = image.geometry
        lines, samples = np.meshgrid(np.linspace(0, g.n_lines - 1, GRID), np.linspace(0, g.camera.n_samples - 1, GRID))
        grid = np.column_stack([samples.ravel(), lines.ravel()])
        d = disagreement(image, None, grid)
        progress(len(rows) * (1 + len(SWITCHED_OFF)) + 1, steps, name)
        worst_line = np.tile(grid[:, 1], 2)[np.argmax(d)]
        away = d[np.tile(grid[:, 1], 2) > 2000].max()
        off = []
        for k, corrections in enumerate(SWITCHED_OFF.values()):
            off.append(disagreement(image, corrections, grid).max())
            progress(len(rows) * (1 + len(SWITCHED_OFF)) + 2 + k, steps, name)
        rows.append((name.split("/")[-1], d.max(), np.sqrt(np.mean(d**2)), worst_line, away, *off))
    print(f"\nphysical model vs the file's RPC, {GRID} x {GRID} pixels x 2 heights (px)")
    header = f"{'file':>22} {'max':>6} {'RMS':>6} {'at line':>8} {'max, line>2000':>15} " + " ".join(f"{'no ' + k:>14}" for k in SWITCHED_OFF)
    print(header)
    for r in rows:
        print(f"{r[0]:>22} {r[1]:6.3f} {r[2]:6.3f} {r[3]:8.0f} {r[4]:15.3f} " + " ".join(f"{v:14.2f}" for v in r[5:]))


if __name__ == "__main__":
    main()
