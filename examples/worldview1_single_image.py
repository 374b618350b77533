"""What one real WorldView-1 image is worth on known terrain, by its own metadata.

For each WorldView-1 ISD file shipped with gtsam-mig, the script builds the physical pushbroom
model (ephemeris, attitude, camera, line timing), checks it against the file's own RPC, locates
the image's centre pixel at the RPC's reference height, and prints the CE90 that the file's
ephemeris and attitude covariances imply next to the vendor's ERRBIAS / ERRRAND.

    python examples/worldview1_single_image.py [ISD.xml ...]
"""

from __future__ import annotations

import argparse

import numpy as np

from gtsam_mig.estimation.accuracy import CE90_CIRCULAR_FACTOR
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.geodesy.frames import ECEF, GEODETIC, transform
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io import datasets
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd


def report(path) -> None:
    image = read_digitalglobe_isd(path)
    model = image.model()
    g = image.geometry
    centre = np.array([(g.camera.n_samples - 1) / 2, (g.n_lines - 1) / 2])
    height = image.rpc.coefficients.height_offset
    located = locate_at_height(ImageObservation(model, centre, image_id=str(path)), height)
    rpc_pixel = image.rpc.ground_to_image(transform(model.image_to_ground(centre, height), ECEF, GEODETIC))
    lon, lat, h = located.point_geodetic
    print(f"{image.satellite} {path.name}: {g.camera.n_samples} x {g.n_lines} px, off-nadir {image.view['OffNadirViewAngle']:.1f} deg")
    print(f"  centre pixel at h = {height:.0f} m: {lat:.6f} N {lon:.6f} E   (physical model vs RPC: "
          f"{np.linalg.norm(rpc_pixel - centre):.3f} px)")
    sigmas = np.sqrt(np.diag(image.parameter_covariance))
    print(f"  file covariances: position {np.linalg.norm(sigmas[0:3]):.3f} m, attitude {1e6 * np.linalg.norm(sigmas[9:12]):.2f} urad (RSS)")
    print(f"  CE90 implied by EPH/ATT: {located.ce90:.2f} m   (circular-equivalent {located.ce90_circular:.2f} m)")
    bias, rand = image.err_bias, image.err_rand
    if bias is not None and rand is not None:
        vendor = CE90_CIRCULAR_FACTOR * np.hypot(bias, rand)
        print(f"  RPC ERRBIAS {bias:.2f} m, ERRRAND {rand:.2f} m per axis -> CE90 {vendor:.2f} m")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="*", help="DigitalGlobe ISD XML files (default: the shipped WorldView-1 pair)")
    parser.add_argument("--quick", action="store_true", help="the default files (for the test suite)")
    args = parser.parse_args(argv)
    from pathlib import Path

    for path in [Path(f) for f in args.files] or [datasets.data_path(f) for f in datasets.WORLDVIEW1_FILES]:
        report(path)


if __name__ == "__main__":
    main()
