"""Single-image geopositioning at a known height, with the covariance the image implies.

With the ground point's height known, eq (6) of Settergren & Merickel (2017) loses its vertical
unknown: the horizontal covariance is (B_h' W B_h)^-1 with B_h the East and North columns of B
(in the local ENU frame at the point) and W = (C_m + A C_p A')^-1 (eq 5). This is the accuracy of
one image on known terrain, the figure vendors quote as CE90.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS

from gtsam_mig.estimation import accuracy
from gtsam_mig.geodesy.bodies import WGS84, Body
from gtsam_mig.geodesy.frames import LocalFrame, as_3d_crs
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError
from gtsam_mig.plumbing.validation import finite_number


@dataclass(frozen=True)
class MonoResult:
    """The ground point of one image measurement at a known height.

    Attributes
    ----------
    point : (3,)
        In :attr:`crs`.
    crs : CRS
    point_geodetic : (3,)
        Longitude (east), latitude (deg), ellipsoidal height (m) on the sensor's body: pyproj's
        ``always_xy`` order, as the sensors take it.
    covariance_horizontal : (2, 2)
        East/North covariance (m^2) in the ENU frame at the point.
    ce90 : float
        Exact CE90 of that covariance (m).
    ce90_circular : float
    body : Body
        The body of the sensor's CRS (Earth's WGS84 for every terrestrial CRS).
    """

    point: NDArray[np.float64]
    crs: CRS
    point_geodetic: NDArray[np.float64]
    covariance_horizontal: NDArray[np.float64]
    ce90: float
    ce90_circular: float
    body: Body = WGS84


def locate_at_height(observation: ImageObservation, height: float, crs: CRS | None = None) -> MonoResult:
    """Image-to-ground of `observation` at ellipsoidal `height`, with its horizontal covariance."""
    if not isinstance(observation, ImageObservation):
        raise InputError(f"observation must be an ImageObservation, got {type(observation).__name__}")
    height = finite_number(height, "height")
    sensor = observation.sensor
    crs = sensor.crs if crs is None else as_3d_crs(crs)
    ground = sensor.image_to_ground(observation.measurement, height)
    frame = LocalFrame.at(ground, sensor.crs)
    linearization = ObservationSet([observation]).linearize(frame, np.zeros(3))
    b = linearization.whitened_partials[0][:, :2]
    normal = b.T @ b
    eigenvalues = np.linalg.eigvalsh(normal)
    if eigenvalues[0] <= 1e-12 * eigenvalues[1]:
        raise DegenerateGeometryError("the image's horizontal partials are singular at that height: its ray is horizontal")
    covariance = np.linalg.inv(normal)
    covariance = 0.5 * (covariance + covariance.T)
    return MonoResult(
        point=frame.to_crs(np.zeros(3), crs),
        crs=crs,
        point_geodetic=frame.origin_lonlath.copy(),
        covariance_horizontal=covariance,
        ce90=accuracy.ce90(covariance),
        ce90_circular=accuracy.ce90_circular(covariance),
        body=frame.body,
    )
