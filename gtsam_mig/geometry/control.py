"""Ground control points: surveyed ground positions and where images measure them.

A :class:`GroundControlPoint` carries its position on its body (latitude, longitude east,
ellipsoidal height; WGS84 on Earth, the default), its sigmas in metres and its image measurements
(0-based pixel centres). NASA Ames
Stereo Pipeline applies the sigmas to the Earth-centred x, y, z (ECEF) by default and to
latitude, longitude and height with ``--use-lon-lat-height-gcp-error``;
:meth:`GroundControlPoint.covariance_enu` does either. :mod:`gtsam_mig.io.gcp` reads and writes
ASP's GCP files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.geodesy.bodies import WGS84, Body
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.plumbing.errors import InputError

SIGMA_FRAMES = ("ecef", "lat_lon_height")


@dataclass(frozen=True)
class GroundControlPoint:
    """A surveyed ground point and where it is measured in images.

    Attributes
    ----------
    gcp_id : str
    lat, lon, height : float
        Degrees, degrees (east), metres above the body's ellipsoid.
    sigmas : (3,)
        Metres (module docstring for their frame).
    images : tuple of str
        Image names as in the file.
    pixels : (k, 2)
        (col, row), 0-based pixel centres.
    pixel_sigmas : (k, 2)
    body : Body
        The body of the position (default Earth's WGS84); a frame on another body refuses it.
    """

    gcp_id: str
    lat: float
    lon: float
    height: float
    sigmas: NDArray[np.float64]
    images: tuple[str, ...]
    pixels: NDArray[np.float64]
    pixel_sigmas: NDArray[np.float64]
    body: Body = WGS84

    @property
    def lonlath(self) -> NDArray[np.float64]:
        return np.array([self.lon, self.lat, self.height])

    def covariance_enu(self, frame: LocalFrame, sigma_frame: str = "ecef") -> NDArray[np.float64]:
        """The GCP's 3x3 covariance in `frame` (ENU metres).

        ``"ecef"``: diag(sigma^2) on ECEF (body-fixed) x, y, z rotated into ENU, R diag R' (ASP's default);
        ``"lat_lon_height"``: sigmas on north, east, up.
        """
        if sigma_frame not in SIGMA_FRAMES:
            raise InputError(f"sigma_frame must be one of {SIGMA_FRAMES}, got {sigma_frame!r}")
        s2 = self.sigmas**2
        if sigma_frame == "lat_lon_height":
            return np.diag([s2[1], s2[0], s2[2]])
        at = frame.from_crs(self.lonlath, self.body.geodetic)
        rotation = frame.jacobian_to_crs(at, self.body.geocentric)  # d(ECEF) / d(ENU): a rotation
        return rotation.T @ np.diag(s2) @ rotation
