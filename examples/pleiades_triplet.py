"""Multi-image geopositioning from three real Pleiades RPCs, whose files say nothing of accuracy.

The Pleiades-1A triplet over Marseille (forward, near-nadir, backward; 2013-04-17) ships DIMAP
RPCs. Their ERR_BIAS_ROW/COL fields are the rational function's fit to Airbus' rigorous model
(a thousandth of a pixel), not an accuracy, so the script

1. locates ground points seen in all three images by intersecting their rays, which needs no
   error model (Hourglassing needs four or more images: three cuts are a triangle whose area
   also vanishes where the cuts line up);
2. runs MIG with an *assumed* accuracy (the vendor's 8.5 m CE90 specification for Pleiades,
   i.e. 4 m per horizontal axis of bias, 0.3 m random), reported as an assumption;
3. prints each point with its covariance, CE90 and LE90.

The measurements are simulated: ground points projected through the RPCs plus 0.3 px noise.

    python examples/pleiades_triplet.py [--points 3]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from gtsam_mig import datasets
from gtsam_mig.frames import GEODETIC, as_3d_crs, transform
from gtsam_mig.mig import geoposition
from gtsam_mig.observations import ImageObservation
from gtsam_mig.rays import RayBundle
from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning, BiasedRPCModel, rpc_observation
from gtsam_mig.sensors.rpc_readers import read_rpc

ASSUMED_BIAS_M = 4.0  # 8.5 m CE90 (Pleiades primary geolocation specification) / 2.146
ASSUMED_RAND_M = 0.3
MATCHING_SIGMA_PX = 0.3


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=3, help="ground points per side of the grid (default 3)")
    parser.add_argument("--quick", action="store_true", help="two points per side")
    args = parser.parse_args(argv)
    side = 2 if args.quick else args.points

    files = [read_rpc(datasets.data_path(f)) for f in datasets.PLEIADES_TRIPLET]
    rpcs = [f.model for f in files]
    for f in files:
        c = f.model.coefficients
        print(f"{f.path.split('/')[-1]}: {f.format}, image offsets ({c.samp_offset:.1f}, {c.line_offset:.1f}) px, "
              f"ERR_BIAS {'unknown' if c.err_bias is None else c.err_bias}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AssumedAccuracyWarning)
        models = [BiasedRPCModel(r, assumed_bias_m=ASSUMED_BIAS_M, assumed_rand_m=ASSUMED_RAND_M) for r in rpcs]
    print(f"{len(caught)} accuracy assumptions made: {models[0].error_source}\n")

    # ground points of the s2p region of interest (UTM 31N box), at the scene's mean height
    utm = as_3d_crs(32631)
    east = np.linspace(698053.0, 698485.5, side + 2)[1:-1]
    north = np.linspace(4792556.6, 4792984.1, side + 2)[1:-1]
    height = rpcs[0].coefficients.height_offset
    rng = np.random.default_rng(0)
    for e in east:
        for n in north:
            truth = transform([e, n, height], utm, GEODETIC)
            pixels = [r.ground_to_image(truth) + rng.normal(0.0, MATCHING_SIGMA_PX, 2) for r in rpcs]
            rays = RayBundle.from_observations([ImageObservation(r, x) for r, x in zip(rpcs, pixels)])
            observations = [rpc_observation(m, x, MATCHING_SIGMA_PX) for m, x in zip(models, pixels)]
            result = geoposition(observations)
            found = transform(result.point, GEODETIC, utm)
            crossing = transform(rays.closest_point(), GEODETIC, utm)
            e_sd, n_sd, u_sd = result.sigmas_enu
            print(f"point UTM {e:.1f} {n:.1f} {height:.1f}: MIG {found[0]:.2f} {found[1]:.2f} {found[2]:.2f} "
                  f"(sigma E N U {e_sd:.2f} {n_sd:.2f} {u_sd:.2f} m, CE90 {result.ce90:.2f} m, LE90 {result.le90:.2f} m, "
                  f"refvar {result.reference_variance.value:.2f}); ray crossing {crossing[0]:.2f} {crossing[1]:.2f} {crossing[2]:.2f}")


if __name__ == "__main__":
    main()
