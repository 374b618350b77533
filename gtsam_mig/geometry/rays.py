"""Image rays of one ground point: each measurement's line of sight as two points at two heights.

A ray bundle is what Hourglassing sweeps (Settergren & Merickel 2017, sec 3.2: the points
(x_+^i, y_+^i, z_+) and (x_-^i, y_-^i, z_-)) and what seeds an iterative MIG.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.geodesy.frames import LocalFrame, LocalFrames, as_3d_crs, transform
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import DegenerateGeometryError, TooFewImagesError
from gtsam_mig.plumbing.validation import finite_array, index_array

#: Half the height separation (m) of the two planes a ray is sampled at, about the sensors'
#: reference height: large enough that the direction is well resolved, small enough to stay in
#: an RPC's validity box.
DEFAULT_HALF_SEPARATION_M = 50.0


@dataclass(frozen=True)
class RayBundle:
    """n rays, each given by its points on two height planes, in a 3D CRS.

    Attributes
    ----------
    upper : (n, 3)
        Points at the upper height z_+.
    lower : (n, 3)
        Points at the lower height z_-.
    crs : CRS
    """

    upper: NDArray[np.float64]
    lower: NDArray[np.float64]
    crs: CRS

    def __post_init__(self) -> None:
        upper = finite_array(self.upper, (None, 3), "upper ray points")
        lower = finite_array(self.lower, (len(upper), 3), "lower ray points")
        # a ray needs two distinct points: a zero-length one has no direction (NaN downstream)
        coincide = np.all(np.abs(upper - lower) <= 1e-12 * np.maximum(1.0, np.abs(upper)), axis=1)
        if np.any(coincide):
            i = int(np.argmax(coincide))
            raise DegenerateGeometryError(
                f"ray {i} has zero length: its upper and lower points coincide at {upper[i].tolist()} "
                f"({int(coincide.sum())} such rays)"
            )
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "crs", as_3d_crs(self.crs))

    def __len__(self) -> int:
        return len(self.upper)

    @classmethod
    def from_observations(
        cls,
        observations: Sequence[ImageObservation] | ObservationSet,
        crs: CRS | None = None,
        heights: tuple[float, float] | None = None,
    ) -> RayBundle:
        """Rays through each measurement by image-to-ground at two heights.

        Parameters
        ----------
        crs : CRS, optional
            Frame of the output points (default: the first sensor's).
        heights : (z_plus, z_minus), optional
            Default: the median sensor reference height +/- :data:`DEFAULT_HALF_SEPARATION_M`.
        """
        bundle = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
        crs = bundle.crs_list[0] if crs is None else as_3d_crs(crs)
        if heights is None:
            middle = float(np.median([o.sensor.reference_height for o in bundle.observations]))
            heights = (middle + DEFAULT_HALF_SEPARATION_M, middle - DEFAULT_HALF_SEPARATION_M)
        ends = np.empty((2, len(bundle), 3))
        for indices, stack in bundle.groups:
            for end, height in zip(ends, heights):
                end[indices] = transform(stack.image_to_ground(bundle.measurements[indices], height), stack.crs, crs)
        return cls(ends[0], ends[1], crs)

    def subset(self, indices: ArrayLike) -> RayBundle:
        """The rays at `indices`."""
        chosen = index_array(indices, len(self), "ray indices")
        return RayBundle(self.upper[chosen], self.lower[chosen], self.crs)

    def in_frame(self, frame: LocalFrame) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The upper and lower points in the ENU metres of `frame`."""
        return frame.from_crs(self.upper, self.crs), frame.from_crs(self.lower, self.crs)

    def closest_point(self) -> NDArray[np.float64]:
        """The point (in :attr:`crs`) minimising the sum of squared distances to all rays.

        Solves sum_i (I - d_i d_i') (X - P_i) = 0 in a local ENU frame, d_i the unit directions.

        Raises
        ------
        TooFewImagesError
            For fewer than two rays.
        DegenerateGeometryError
            When the rays are (nearly) parallel.
        """
        if len(self) < 2:
            raise TooFewImagesError(f"intersecting rays needs at least 2, got {len(self)}")
        points, parallel = closest_points(self.upper, self.lower, self.crs, np.array([0, len(self)]))
        if parallel[0]:
            raise DegenerateGeometryError(
                f"the {len(self)} rays are (nearly) parallel: the ray-intersection normal matrix is singular"
            )
        return points[0]


def ray_directions(ground_partials: ArrayLike) -> NDArray[np.float64]:
    """Unit line-of-sight directions (n, 3): the null vectors of each B_i (sec 2.2).

    The cross product of B_i's rows is the eigenvector of B_i' W_i B_i with zero eigenvalue.
    """
    b = finite_array(ground_partials, (None, 2, 3), "ground partials")
    direction = np.cross(b[:, 0, :], b[:, 1, :])
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


def closest_points(
    upper: NDArray[np.float64], lower: NDArray[np.float64], crs: CRS, starts: NDArray[np.intp]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:meth:`RayBundle.closest_point` of N bundles at once (bundle k: rows ``starts[k]:starts[k+1]``).

    Returns the points (N, 3) in `crs` and a mask of the bundles whose rays are (nearly)
    parallel (for which :meth:`RayBundle.closest_point` raises; their points are NaN).
    """
    counts = np.diff(starts)
    point = np.repeat(np.arange(len(counts)), counts)
    frames = LocalFrames.at(np.add.reduceat(lower, starts[:-1], axis=0) / counts[:, None], crs)
    up, low = frames.from_crs(upper, crs, point), frames.from_crs(lower, crs, point)
    direction = up - low
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    projector = np.eye(3) - direction[:, :, None] * direction[:, None, :]
    normal = np.add.reduceat(projector, starts[:-1], axis=0)
    rhs = np.add.reduceat(np.einsum("nij,nj->ni", projector, low), starts[:-1], axis=0)
    eigenvalues = np.linalg.eigvalsh(normal)
    parallel = eigenvalues[:, 0] <= 1e-10 * eigenvalues[:, -1]
    normal[parallel] = np.eye(3)
    enu = np.linalg.solve(normal, rhs[:, :, None])[:, :, 0]
    points = frames.to_crs(enu, crs)
    points[parallel] = np.nan
    return points, parallel
