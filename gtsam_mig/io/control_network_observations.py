"""An ISIS control network and its images' CSM ISDs turned into observations and a bundle problem.

:func:`read_network_images` pairs a network's serial numbers with usgscsm ISDs
(:func:`~gtsam_mig.io.isis_controlnet.images_for_serials`), reads each as a
:class:`~gtsam_mig.sensors.csm_linescan.CsmLinescanModel` and lays the network's measures out as
one table in the network's order (point by point, measure by measure; ignored measures left
out, as jigsaw leaves them). From it:

* :meth:`NetworkImages.point_observations` -- one point's :class:`ImageObservation` list for
  :func:`~gtsam_mig.estimation.mig.geoposition` (MIG, Settergren & Merickel 2017 eq 5-6: each
  image's C_p folded into image space as C_m + A C_p A');
* :meth:`NetworkImages.batch_observations` -- every point at once for
  :func:`~gtsam_mig.estimation.batch.geoposition_many` (the same estimates, vectorised);
* :meth:`NetworkImages.bundle_problem` -- the bundle adjustment of the images
  (:class:`~gtsam_mig.estimation.bundle.BundleProblem`, explicit parameters with priors, eq 2)
  in a local ENU frame at the points' centroid, the a-priori surface points as a
  :func:`surface_prior` (they lie on a DEM: a height prior with a stated sigma, a loose horizontal one).

Pixels are CSM's (ISIS minus 0.5). A measure's own ``sample_sigma``/``line_sigma`` is used where
the file has one, else the caller's `pixel_sigma` (ISIS networks usually carry none).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.batch import BatchObservations
from gtsam_mig.estimation.bundle import BundleProblem
from gtsam_mig.geodesy.bodies import Body
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io.isis_controlnet import ControlNetwork, images_for_serials, read_control_network
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.csm_isd import read_csm_isd
from gtsam_mig.sensors.csm_linescan import CsmLinescanModel
from gtsam_mig.sensors.parameter_subset import ParameterSubset


def _positive(value: float, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a positive number, got {value!r}")
    return value


def local_to_frame_rotations(frame: LocalFrame, points_ecef: NDArray[np.float64]) -> NDArray[np.float64]:
    """R_j (P, 3, 3) = d(ENU of `frame`) / d(ENU at point j): a vector or covariance in each point's
    own East-North-Up (Up its ellipsoid normal) expressed in `frame`'s axes.

    Both Jacobians are rotations through pyproj (ENU -> body-fixed), so R_j = J_frame^-1 J_local.
    """
    enu = frame.from_ecef(points_ecef)
    to_body = frame.jacobian_to_crs(enu.reshape(-1, 3), frame.body.geocentric)
    local = np.array(
        [LocalFrame(x, frame.body).jacobian_to_crs(np.zeros(3), frame.body.geocentric) for x in points_ecef]
    )
    return np.linalg.solve(to_body, local)


def surface_prior(
    frame: LocalFrame, points_ecef: NDArray[np.float64], horizontal_sigma: float, height_sigma: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Means (P, 3) and covariances (P, 3, 3) in `frame` ENU of surface points known to
    `horizontal_sigma` per horizontal axis and `height_sigma` along each point's own vertical.

    The covariance diag(h^2, h^2, v^2) is built in the point's local ENU and rotated into the
    frame's (over the 300 km of the CTX network the vertical turns by 2.5 degrees: a 1 km
    horizontal sigma left unrotated would leak ~44 m into the height).
    """
    h, v = _positive(horizontal_sigma, "horizontal_sigma"), _positive(height_sigma, "height_sigma")
    rotations = local_to_frame_rotations(frame, points_ecef)
    covariances = rotations @ np.diag([h * h, h * h, v * v]) @ np.transpose(rotations, (0, 2, 1))
    return frame.from_ecef(points_ecef).reshape(-1, 3), 0.5 * (covariances + np.transpose(covariances, (0, 2, 1)))


@dataclass(frozen=True)
class NetworkImages:
    """A control network with its images' CSM models and its measures as one table.

    Attributes
    ----------
    network : ControlNetwork
    serial_numbers : list of str
        The images, in the order the network first names them.
    models : list of CsmLinescanModel
        Image i's model (its parameter covariance the prior C_p).
    names : list of str
        The ISD file names, without ``.json``.
    image_index, point_index : (M,) int
        Image and point of each measure in the table (network order, ignored measures left out).
    measure_row : (M,) int
        Its row among all the network's measures (point by point, measure by measure), as
        :meth:`ControlNetwork.with_adjustment` takes residuals and rejections.
    pixels : (M, 2)
        [sample, line] in CSM pixels.
    sigmas : (M, 2)
        The measures' own [sample, line] sigmas, NaN where the file gives none.
    """

    network: ControlNetwork
    serial_numbers: list[str]
    models: list[CsmLinescanModel]
    names: list[str]
    image_index: NDArray[np.intp]
    point_index: NDArray[np.intp]
    measure_row: NDArray[np.intp]
    pixels: NDArray[np.float64]
    sigmas: NDArray[np.float64]

    @property
    def body(self) -> Body:
        return self.models[0].body

    @property
    def n_points(self) -> int:
        return len(self.network.points)

    def views(self) -> NDArray[np.intp]:
        """(P,) how many images measure each point."""
        return np.bincount(self.point_index, minlength=self.n_points)

    def view_sets(self) -> list[str]:
        """Each point's images as a label, e.g. ``"P15+P17"`` (the first three characters of each name)."""
        members: list[list[int]] = [[] for _ in range(self.n_points)]
        for i, j in zip(self.image_index, self.point_index):
            members[j].append(int(i))
        return ["+".join(self.names[i][:3] for i in sorted(m)) for m in members]

    def measurement_covariances(self, pixel_sigma: float) -> NDArray[np.float64]:
        """(M, 2, 2) diagonal C_m: the measures' own sigmas, `pixel_sigma` where they have none."""
        sigma = np.where(np.isnan(self.sigmas), _positive(pixel_sigma, "pixel_sigma"), self.sigmas)
        covariances = np.zeros((len(sigma), 2, 2))
        covariances[:, 0, 0], covariances[:, 1, 1] = sigma[:, 0] ** 2, sigma[:, 1] ** 2
        return covariances

    def apriori_points(self) -> NDArray[np.float64]:
        """(P, 3) the a-priori surface points, body-fixed metres."""
        return self.network.apriori_points()

    def point_observations(self, j: int, pixel_sigma: float) -> list[ImageObservation]:
        """Point j's measures as MIG observations (image ids: the ISD names)."""
        if not 0 <= int(j) < self.n_points:
            raise InputError(f"point index {j} is not in 0..{self.n_points - 1}")
        rows = np.flatnonzero(self.point_index == int(j))
        covariances = self.measurement_covariances(pixel_sigma)[rows]
        return [
            ImageObservation(self.models[self.image_index[r]], self.pixels[r], c, self.names[self.image_index[r]])
            for r, c in zip(rows, covariances)
        ]

    def batch_observations(self, pixel_sigma: float, points: Sequence[int] | None = None) -> BatchObservations:
        """The measures of every point (or of `points`, renumbered 0.. in that order) for
        :func:`~gtsam_mig.estimation.batch.geoposition_many`."""
        chosen = np.arange(self.n_points) if points is None else np.asarray(points, dtype=np.intp)
        if np.any((chosen < 0) | (chosen >= self.n_points)):
            raise InputError(f"point indices must be in 0..{self.n_points - 1}")
        number = np.full(self.n_points, -1)
        number[chosen] = np.arange(len(chosen))
        rows = np.flatnonzero(number[self.point_index] >= 0)
        ids = self.network.point_ids
        return BatchObservations(
            self.models,
            number[self.point_index[rows]],
            self.image_index[rows],
            self.pixels[rows],
            self.measurement_covariances(pixel_sigma)[rows],
            image_ids=self.names,
            point_ids=[ids[j] for j in chosen],
            n_points=len(chosen),
        )

    def bundle_problem(
        self,
        pixel_sigma: float,
        height_sigma: float,
        horizontal_sigma: float,
        active: Sequence[int] | None = None,
        frame: LocalFrame | None = None,
    ) -> BundleProblem:
        """The bundle adjustment of the images with the a-priori points as a :func:`surface_prior`.

        Parameters
        ----------
        pixel_sigma : float
            Measurement sigma (px) where a measure has none.
        height_sigma, horizontal_sigma : float
            The a-priori points' sigmas (m) along their vertical and per horizontal axis.
        active : sequence of int, optional
            The CSM parameters adjusted (indices into usgscsm's 16, with their prior block); the
            others are held at zero. Default all 16.
        frame : LocalFrame, optional
            Default the ENU frame at the centroid of the a-priori points.
        """
        points = self.apriori_points()
        frame = frame or LocalFrame(points.mean(axis=0), self.body)
        means, covariances = surface_prior(frame, points, horizontal_sigma, height_sigma)
        # an estimate may project a fraction of a pixel past an edge on its way: no bounds check
        models = [m.with_bounds_check(False) for m in self.models]
        images: list[SensorModel] = models if active is None else [ParameterSubset(m, active) for m in models]
        return BundleProblem(
            images,
            frame,
            self.image_index,
            self.point_index,
            self.pixels,
            self.measurement_covariances(pixel_sigma),
            means,
            {j: (means[j], covariances[j]) for j in range(len(means))},
        )

    def with_models(self, models: Sequence[CsmLinescanModel]) -> NetworkImages:
        """The same network and measures with other models of the same images (e.g. adjusted ones)."""
        if len(models) != len(self.models):
            raise InputError(f"{len(models)} models for {len(self.models)} images")
        return NetworkImages(
            self.network,
            self.serial_numbers,
            list(models),
            self.names,
            self.image_index,
            self.point_index,
            self.measure_row,
            self.pixels,
            self.sigmas,
        )


def network_images(
    network: ControlNetwork, models: dict[str, CsmLinescanModel], names: dict[str, str]
) -> NetworkImages:
    """:class:`NetworkImages` of `network` with the model (and name) of each serial number."""
    serials = network.serial_numbers()
    missing = [s for s in serials if s not in models]
    if missing:
        raise InputError(f"no sensor model for the image(s) {', '.join(missing)}")
    order = {s: i for i, s in enumerate(serials)}
    by_image = network.measures_by_image()
    starts = np.concatenate([[0], np.cumsum([len(p.measures) for p in network.points])])
    image_index, point_index, rows, pixels, sigmas = [], [], [], [], []
    for serial, measures in by_image.items():
        image_index.append(np.full(len(measures.point_index), order[serial]))
        point_index.append(measures.point_index)
        rows.append(starts[measures.point_index] + measures.measure_index)
        pixels.append(measures.pixels)
        sigmas.append(measures.sigmas)
    if not rows:
        raise InputError("the control network has no measures")
    row = np.concatenate(rows)
    sort = np.argsort(row, kind="stable")  # the network's order
    return NetworkImages(
        network,
        serials,
        [models[s] for s in serials],
        [names[s] for s in serials],
        np.concatenate(image_index)[sort].astype(np.intp),
        np.concatenate(point_index)[sort].astype(np.intp),
        row[sort].astype(np.intp),
        np.concatenate(pixels)[sort],
        np.concatenate(sigmas)[sort],
    )


def read_network_images(network_path: str | Path, isd_paths: Iterable[str | Path]) -> NetworkImages:
    """Read an ISIS ``.net`` and the usgscsm ISDs of its images (paired by spacecraft clock count).

    Raises
    ------
    FileFormatError
        A malformed network or ISD.
    InputError
        A serial number no ISD matches.
    """
    network = read_control_network(network_path)
    paths = images_for_serials(network.serial_numbers(), list(isd_paths))
    models = {serial: read_csm_isd(path) for serial, path in paths.items()}
    names = {serial: Path(path).name.removesuffix(".json") for serial, path in paths.items()}
    return network_images(network, models, names)
