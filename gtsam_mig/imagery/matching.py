"""Tie points from real images: keypoints, RPC-guided matching, multi-view tracks.

The chain, for a stack of images with RPCs (:class:`~gtsam_mig.imagery.stack.RasterImage`: GeoTIFFs
with RPC tags, opened by :func:`gtsam_mig.io.geotiff.open_geotiff`):

1. :func:`detect_features` -- SIFT keypoints and descriptors (OpenCV), read tile by tile so a
   large image is never held whole; each tile is stretched to 8 bits between its 0.5 and 99.5
   percentiles. Keypoint coordinates are 0-based pixel centres (the package's convention; the
   tests place a blob at a known sub-pixel position and find it there).
2. :func:`match_pair` -- RPC-guided matching. A keypoint of image A at pixel x lies, for a
   ground height h in the search range, at g_B(g_A^-1(x, h)) in image B: as h sweeps the range
   this traces the *epipolar curve* (sampled at a few heights, a polyline). Only keypoints of B
   within `epipolar_threshold` pixels of that curve are candidates; the one with the nearest
   descriptor wins if it passes Lowe's ratio test against the other candidates, and each
   keypoint of B keeps only its best partner (one-to-one). With a coarse DEM (SRTM, as s2p
   uses it) each keypoint's curve covers only the heights D +- k sigma about where its ray
   meets the DEM (:func:`dem_search_heights`), so a repeated texture far from the surface cannot
   be matched along the epipolar line, where no later residual would see it.
3. :func:`build_tracks` -- pairwise matches chained into multi-view tracks (union-find); a track
   that would hold two keypoints of one image is inconsistent and dropped, and so is a track two
   of whose views, chained through a third and never matched directly, lie farther than
   `epipolar_threshold` from each other's epipolar curve (:func:`chained_beyond_threshold`).
4. :func:`triangulate_tracks` -- each track's rays intersected (least squares, in one ENU frame)
   and reprojected; tracks whose worst reprojection residual exceeds the threshold are dropped.

:func:`match_images` runs the chain and returns :class:`~gtsam_mig.geometry.tiepoints.TiePoints`
(write them with :func:`~gtsam_mig.io.tiepoints.write_tiepoints`) and a :class:`MatchReport`.

Requires the ``match`` extra (``pip install gtsam-mig[match]``: OpenCV and rasterio).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrame, transform
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.geometry.rays import closest_points
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.imagery.stack import RasterImage, default_height_range
from gtsam_mig.plumbing.errors import (
    ConvergenceError,
    DegenerateGeometryError,
    InputError,
    MatchingError,
    OutsideImageError,
)
from gtsam_mig.plumbing.extras import require_cv2
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.sensors.rpc import RPCModel

#: Heights (per search range) at which the epipolar curve is sampled: the curve of an RPC pair
#: over a few hundred metres bends by far less than a pixel between these samples.
EPIPOLAR_SAMPLES = 7


@dataclass(frozen=True)
class Features:
    """Keypoints and descriptors of one image.

    Attributes
    ----------
    image_id : str
    keypoints : (N, 2)
        (col, row), 0-based pixel centres.
    descriptors : (N, 128) float32
    """

    image_id: str
    keypoints: NDArray[np.float64]
    descriptors: NDArray[np.float32]

    def __len__(self) -> int:
        return len(self.keypoints)


def _stretch(pixels: NDArray[np.float32]) -> NDArray[np.uint8]:
    """8-bit view between the 0.5 and 99.5 percentiles (SIFT needs 8 bits; real images have 12)."""
    low, high = np.percentile(pixels, [0.5, 99.5])
    scaled = (pixels - low) * (255.0 / max(high - low, 1e-6))
    return np.clip(scaled, 0, 255).astype(np.uint8)


def sift_keypoints(pixels: NDArray, max_features: int = 0) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """SIFT on one array: (N, 2) pixel-centre coordinates and (N, 128) descriptors.

    OpenCV's precise 2x upscaling is used when available (OpenCV >= 4.8): without it the
    upscaled octave shifts keypoints by a quarter pixel. SIFT gives a keypoint one descriptor
    per dominant orientation; only the first is kept, so one image feature never makes two
    (perfectly correlated) tie points.
    """
    cv2 = require_cv2()
    try:
        sift = cv2.SIFT_create(nfeatures=int(max_features), enable_precise_upscale=True)
    except TypeError:  # pragma: no cover - older OpenCV
        sift = cv2.SIFT_create(nfeatures=int(max_features))
    image = pixels if pixels.dtype == np.uint8 else _stretch(pixels.astype(np.float32))
    keypoints, descriptors = sift.detectAndCompute(image, None)
    if not keypoints:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    points = np.array([k.pt for k in keypoints], dtype=float)
    _, first = np.unique(np.round(points, 3), axis=0, return_index=True)
    first = np.sort(first)
    return points[first], descriptors[first].astype(np.float32)


def detect_features(
    image: RasterImage,
    max_features: int = 5000,
    tile: int = 1024,
    margin: int = 32,
    region: tuple[int, int, int, int] | None = None,
) -> Features:
    """SIFT keypoints of `image` (or of its `region` = col, row, width, height), tile by tile.

    Each tile is read with `margin` extra pixels on every side (so features near tile edges are
    found as in one piece) and keeps the keypoints of its core; `max_features` is shared among
    the tiles by area.
    """
    if max_features <= 0 or tile <= 0 or margin < 0:
        raise InputError("max_features and tile must be positive, margin non-negative")
    c0, r0, width, height = (0, 0, *image.size) if region is None else (int(v) for v in region)
    c1, r1 = min(c0 + width, image.size[0]), min(r0 + height, image.size[1])
    c0, r0 = max(c0, 0), max(r0, 0)
    if c1 <= c0 or r1 <= r0:
        raise InputError(f"region {region} lies outside {image.image_id} ({image.size[0]} x {image.size[1]})")
    points, descriptors = [], []
    area = (c1 - c0) * (r1 - r0)
    for row in range(r0, r1, tile):
        for col in range(c0, c1, tile):
            core = (col, row, min(col + tile, c1), min(row + tile, r1))
            wc, wr = max(col - margin, 0), max(row - margin, 0)
            pixels = image.read_window(wc, wr, core[2] + margin - wc, core[3] + margin - wr)
            budget = max(1, int(round(max_features * (core[2] - core[0]) * (core[3] - core[1]) / area)))
            xy, desc = sift_keypoints(pixels, budget)
            xy = xy + [wc, wr]
            inside = (xy[:, 0] >= core[0] - 0.5) & (xy[:, 0] < core[2] - 0.5) & (xy[:, 1] >= core[1] - 0.5) & (xy[:, 1] < core[3] - 0.5)
            points.append(xy[inside])
            descriptors.append(desc[inside])
    return Features(image.image_id, np.concatenate(points), np.concatenate(descriptors))


def epipolar_curves(rpc_a: RPCModel, rpc_b: RPCModel, pixels_a: ArrayLike, height_range: tuple[float, float],
                    samples: int = EPIPOLAR_SAMPLES, bounds: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """(n, samples, 2): where pixels of A land in B at `samples` heights across `height_range`,
    or, with per-pixel height `bounds` (n, 2) inside it, across each pixel's own interval (the
    curve over the whole range, sampled densely, interpolated in height: an RPC epipolar curve is
    nearly straight, so linear interpolation between 4 x `samples` heights is far below a pixel)."""
    pixels = np.atleast_2d(np.asarray(pixels_a, dtype=float))
    dense = samples if bounds is None else 4 * samples
    grid = np.linspace(height_range[0], height_range[1], dense)
    curves = np.empty((len(pixels), dense, 2))
    for k, h in enumerate(grid):
        curves[:, k] = rpc_b.ground_to_image(rpc_a.image_to_ground_many(pixels, h))
    if bounds is None:
        return curves
    wanted = bounds[:, :1] + (bounds[:, 1:] - bounds[:, :1]) * np.linspace(0.0, 1.0, samples)  # (n, samples)
    position = np.clip((wanted - grid[0]) / (grid[1] - grid[0]), 0.0, dense - 1.0)
    left = np.minimum(np.floor(position).astype(int), dense - 2)
    t = (position - left)[:, :, None]
    rows = np.arange(len(pixels))[:, None]
    return (1 - t) * curves[rows, left] + t * curves[rows, left + 1]


#: Height samples of the ray-DEM crossing search of :func:`dem_search_heights`.
DEM_SEARCH_SAMPLES = 33


def dem_search_heights(rpc: RPCModel, pixels: ArrayLike, dem: DEM, height_range: tuple[float, float],
                       k: float = 3.0) -> NDArray[np.float64]:
    """(n, 2) height intervals D +- k sigma_D for the epipolar search of `pixels` of one image.

    Each pixel's ray is sampled at :data:`DEM_SEARCH_SAMPLES` heights across `height_range` and
    the first crossing of the DEM surface (from above) is interpolated linearly between samples;
    sigma_D is the DEM's vertical sigma and offset (``DEM.height_variance`` without slope: the
    slope's effect is already in where the ray meets the surface). A ray that meets no valid
    DEM cell keeps the whole `height_range`; intervals are clipped to it.
    """
    pixels = np.atleast_2d(np.asarray(pixels, dtype=float))
    heights = np.linspace(height_range[0], height_range[1], DEM_SEARCH_SAMPLES)
    above = np.empty((len(pixels), len(heights)))
    for j, h in enumerate(heights):
        ground = rpc.image_to_ground_many(pixels, h)
        above[:, j] = h - dem.height_at(ground[:, :2])  # NaN off the grid or at a hole
    # the highest sample pair that straddles the surface: ray above at j+1, below at j
    straddle = (above[:, :-1] <= 0) & (above[:, 1:] > 0)
    found = straddle.any(axis=1)
    j = len(heights) - 2 - np.argmax(straddle[:, ::-1], axis=1)
    rows = np.arange(len(pixels))
    a0, a1 = above[rows, j], above[rows, j + 1]
    crossing = heights[j] + (heights[j + 1] - heights[j]) * (-a0) / np.where(found, a1 - a0, 1.0)
    half = k * float(np.sqrt(dem.height_variance(np.zeros(2))[0]))
    out = np.tile(np.asarray(height_range, dtype=float), (len(pixels), 1))
    out[found, 0] = np.maximum(crossing[found] - half, height_range[0])
    out[found, 1] = np.minimum(crossing[found] + half, height_range[1])
    return out


def _distance_to_polyline(points: NDArray[np.float64], curves: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance of points (m, 2) to their polylines (m, K, 2)."""
    start, end = curves[:, :-1], curves[:, 1:]
    along = end - start
    length2 = np.maximum(np.sum(along**2, axis=2), 1e-12)
    t = np.clip(np.sum((points[:, None, :] - start) * along, axis=2) / length2, 0.0, 1.0)
    nearest = start + t[:, :, None] * along
    return np.min(np.linalg.norm(points[:, None, :] - nearest, axis=2), axis=1)


def _band_candidates(curves: NDArray[np.float64], keypoints: NDArray[np.float64], threshold: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(curve, keypoint) index pairs of keypoints that may lie within `threshold` of each curve.

    Each polyline is resampled every `threshold` pixels (only where keypoints are) and a ball
    of radius sqrt(2) `threshold` about every sample is searched: the balls cover the band,
    so no candidate is missed, and the exact distance test follows.
    """
    from scipy.spatial import cKDTree

    step = threshold
    lower, upper = keypoints.min(axis=0) - 2 * threshold, keypoints.max(axis=0) + 2 * threshold
    start, end = curves[:, :-1].reshape(-1, 2), curves[:, 1:].reshape(-1, 2)
    owner = np.repeat(np.arange(len(curves)), curves.shape[1] - 1)
    counts = np.ceil(np.linalg.norm(end - start, axis=1) / step).astype(int) + 1
    segment = np.repeat(np.arange(len(start)), counts)
    t = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) / np.repeat(np.maximum(counts - 1, 1), counts)
    samples = start[segment] + t[:, None] * (end - start)[segment]
    inside = np.all((samples >= lower) & (samples <= upper), axis=1)
    samples, segment = samples[inside], segment[inside]
    if len(samples) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    near = cKDTree(keypoints).query_ball_point(samples, np.sqrt(2.0) * threshold)
    curve = np.repeat(owner[segment], [len(v) for v in near])
    keypoint = np.fromiter((j for v in near for j in v), dtype=np.intp, count=len(curve))
    pairs = np.unique(curve * len(keypoints) + keypoint)
    return (pairs // len(keypoints)).astype(np.intp), (pairs % len(keypoints)).astype(np.intp)


@dataclass(frozen=True)
class PairMatches:
    """Matches between two images.

    Attributes
    ----------
    image_a, image_b : int
        Positions in the stack.
    index_a, index_b : (k,) int
        Matched keypoints.
    epipolar_distance : (k,)
        Pixels from B's keypoint to the epipolar curve of A's.
    descriptor_distance : (k,)
    candidates : int
        Keypoints of A with at least one candidate near their curve.
    rejected_ratio : int
        Those whose best candidate failed the ratio test.
    rejected_duplicate : int
        Matches dropped because B's keypoint was taken by a better one.
    """

    image_a: int
    image_b: int
    index_a: NDArray[np.intp]
    index_b: NDArray[np.intp]
    epipolar_distance: NDArray[np.float64]
    descriptor_distance: NDArray[np.float64]
    candidates: int
    rejected_ratio: int
    rejected_duplicate: int

    def __len__(self) -> int:
        return len(self.index_a)


def match_pair(
    features_a: Features,
    features_b: Features,
    rpc_a: RPCModel,
    rpc_b: RPCModel,
    height_range: tuple[float, float],
    epipolar_threshold: float = 1.5,
    ratio: float = 0.8,
    positions: tuple[int, int] = (0, 1),
    search_heights: NDArray[np.float64] | None = None,
) -> PairMatches:
    """RPC-guided matching of two images (module docstring, step 2).

    Parameters
    ----------
    height_range : (low, high)
        Ellipsoidal heights (m) the ground may have: the extent of the epipolar curves.
    epipolar_threshold : float
        Pixels: how far from the curve a candidate may lie (the RPCs' relative error plus the
        keypoints' own; Pleiades triplet: ~0.7 px relative pointing error).
    ratio : float
        Lowe's ratio: best descriptor distance / second best among the candidates.
    search_heights : (n_a, 2), optional
        Per keypoint of A, the heights to search (:func:`dem_search_heights`) inside `height_range`.
    """
    if not (height_range[1] > height_range[0]):
        raise InputError(f"height_range must be increasing, got {height_range}")
    if not (epipolar_threshold > 0 and 0 < ratio <= 1):
        raise InputError("epipolar_threshold must be positive and ratio in (0, 1]")
    empty = np.zeros(0, dtype=np.intp)
    if len(features_a) == 0 or len(features_b) == 0:
        return PairMatches(*positions, empty, empty, np.zeros(0), np.zeros(0), 0, 0, 0)
    curves = epipolar_curves(rpc_a, rpc_b, features_a.keypoints, height_range, bounds=search_heights)
    ia, ib = _band_candidates(curves, features_b.keypoints, epipolar_threshold)
    if len(ia) == 0:
        return PairMatches(*positions, empty, empty, np.zeros(0), np.zeros(0), 0, 0, 0)
    distance = _distance_to_polyline(features_b.keypoints[ib], curves[ia])
    keep = distance < epipolar_threshold
    ia, ib, distance = ia[keep], ib[keep], distance[keep]
    if len(ia) == 0:  # the band's cover holds keypoints, none within the threshold
        return PairMatches(*positions, empty, empty, np.zeros(0), np.zeros(0), 0, 0, 0)
    descriptor = np.linalg.norm(features_a.descriptors[ia] - features_b.descriptors[ib], axis=1)
    # best and second-best candidate of every keypoint of A (sort by A, then descriptor distance)
    order = np.lexsort((descriptor, ia))
    ia, ib, distance, descriptor = ia[order], ib[order], distance[order], descriptor[order]
    first = np.flatnonzero(np.r_[True, ia[1:] != ia[:-1]])
    counts = np.diff(np.r_[first, len(ia)])
    second = np.where(counts > 1, descriptor[np.minimum(first + 1, len(ia) - 1)], np.inf)
    passes = descriptor[first] < ratio * second
    best = first[passes]
    # one-to-one: each keypoint of B keeps its best partner
    by_b = best[np.lexsort((descriptor[best], ib[best]))]
    unique = by_b[np.r_[True, ib[by_b][1:] != ib[by_b][:-1]]]
    return PairMatches(
        *positions, ia[unique], ib[unique], distance[unique], descriptor[unique],
        candidates=len(first), rejected_ratio=int(np.sum(~passes)), rejected_duplicate=len(best) - len(unique),
    )


def build_tracks(matches: Sequence[PairMatches], n_keypoints: Sequence[int]) -> tuple[list[NDArray[np.intp]], int]:
    """Chain pairwise matches into tracks (module docstring, step 3).

    Returns
    -------
    tracks : list of (k, 2) int arrays
        Each track's (image, keypoint) nodes, k >= 2 images, one keypoint per image.
    inconsistent : int
        Tracks dropped for holding two keypoints of one image.
    """
    offsets = np.concatenate([[0], np.cumsum(n_keypoints)])
    parent = np.arange(offsets[-1])

    def root(node: int) -> int:
        while parent[node] != node:
            parent[node] = parent[parent[node]]
            node = parent[node]
        return node

    for m in matches:
        for a, b in zip(offsets[m.image_a] + m.index_a, offsets[m.image_b] + m.index_b):
            ra, rb = root(int(a)), root(int(b))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    used = np.unique(np.concatenate([np.concatenate([offsets[m.image_a] + m.index_a, offsets[m.image_b] + m.index_b]) for m in matches] or [np.zeros(0, np.intp)])).astype(np.intp)
    roots = np.array([root(int(v)) for v in used], dtype=np.intp)
    image_of = np.searchsorted(offsets, used, side="right") - 1
    tracks, inconsistent = [], 0
    order = np.argsort(roots, kind="stable")
    starts = np.flatnonzero(np.r_[True, roots[order][1:] != roots[order][:-1]])
    for members in np.split(order, starts[1:]):
        images = image_of[members]
        if len(np.unique(images)) != len(images):
            inconsistent += 1
            continue
        tracks.append(np.column_stack([images, used[members] - offsets[images]]))
    return tracks, inconsistent


def chained_beyond_threshold(
    tracks: Sequence[NDArray[np.intp]],
    keypoints: Sequence[NDArray[np.float64]],
    rpcs: Sequence[RPCModel],
    height_range: tuple[float, float],
    threshold: float,
) -> NDArray[np.bool_]:
    """Whether each track holds two views (a, b), a before b in the stack, whose keypoint in b lies
    `threshold` pixels or more from the epipolar curve of its keypoint in a: the test
    :func:`match_pair` applies to direct matches, applied to every pair chaining made (01-02 and
    02-03 within 3 px can put 01-03 at 4 px)."""
    beyond = np.zeros(len(tracks), dtype=bool)
    views = [dict(zip(t[:, 0].tolist(), t[:, 1].tolist())) for t in tracks]
    for a, b in combinations(range(len(rpcs)), 2):
        both = np.array([j for j, v in enumerate(views) if a in v and b in v], dtype=np.intp)
        if len(both) == 0:
            continue
        pixels_a = keypoints[a][[views[j][a] for j in both]]
        pixels_b = keypoints[b][[views[j][b] for j in both]]
        distance = _distance_to_polyline(pixels_b, epipolar_curves(rpcs[a], rpcs[b], pixels_a, height_range))
        beyond[both[distance >= threshold]] = True
    return beyond


@dataclass(frozen=True)
class Triangulation:
    """Tie points intersected from their rays (module docstring, step 4).

    Attributes
    ----------
    frame : LocalFrame
        The ENU frame of :attr:`points_enu` (at the points' centroid).
    points_enu : (P, 3)
    points_lonlath : (P, 3)
        Longitude, latitude (deg), ellipsoidal height (m).
    residuals : (M, 2)
        Reprojection residual (pixels) of every measurement, observed - projected.
    max_residual : (P,)
        Each point's largest residual norm.
    """

    frame: LocalFrame
    points_enu: NDArray[np.float64]
    points_lonlath: NDArray[np.float64]
    residuals: NDArray[np.float64]
    max_residual: NDArray[np.float64]


def triangulate_tracks(ties: TiePoints, rpcs: Sequence[RPCModel], height_range: tuple[float, float]) -> Triangulation:
    """Least-squares ray intersection of every tie point, vectorised over all of them.

    `rpcs[i]` is the model of ``ties.image_ids[i]``; each ray is sampled at the two ends of
    `height_range`.

    Raises
    ------
    InputError
        When `rpcs` does not match the tie points' images, or a point has fewer than two views.
    OutsideImageError
        When a measurement has no ray (the RPC's inverse diverges: far outside its image
        domain); the message names the tie point.
    DegenerateGeometryError
        When a point's rays are (nearly) parallel (:func:`gtsam_mig.geometry.rays.closest_points`).
    """
    if len(rpcs) != len(ties.image_ids):
        raise InputError(f"{len(ties.image_ids)} images in the tie points, {len(rpcs)} RPCs given")
    lonely = np.flatnonzero(ties.views < 2)
    if len(lonely):
        raise InputError(f"tie point {ties.point_ids[lonely[0]]!r} is seen by one image ({len(lonely)} such): it cannot be intersected")
    m = ties.n_measurements
    ends = np.empty((2, m, 3))
    for i, rpc in enumerate(rpcs):
        rows = np.flatnonzero(ties.image_index == i)
        if len(rows):
            try:
                for end, h in zip(ends, height_range):
                    end[rows] = rpc.image_to_ground_many(ties.pixels[rows], h)
            except ConvergenceError as exc:  # name the tie point farthest outside the RPC's image domain
                c = rpc.coefficients
                scaled = np.abs((ties.pixels[rows] - [c.samp_offset, c.line_offset]) / [c.samp_scale, c.line_scale])
                k = rows[int(np.argmax(scaled.max(axis=1)))]
                raise OutsideImageError(
                    f"tie point {ties.point_ids[ties.point_index[k]]!r}: pixel ({ties.pixels[k, 0]:.6g}, "
                    f"{ties.pixels[k, 1]:.6g}) of {ties.image_ids[i]} has no ray: {exc}"
                ) from exc
    order = np.argsort(ties.point_index, kind="stable")  # closest_points takes each point's rays as one run
    starts = np.concatenate([[0], np.cumsum(ties.views)])
    lonlath, parallel = closest_points(ends[1][order], ends[0][order], GEODETIC, starts)
    if parallel.any():
        j = int(np.argmax(parallel))
        raise DegenerateGeometryError(
            f"tie point {ties.point_ids[j]!r}: its rays are (nearly) parallel, so they cannot be intersected "
            f"({int(parallel.sum())} such)"
        )
    frame = LocalFrame(transform(np.mean(ends.reshape(-1, 3), axis=0), GEODETIC, ECEF))
    points = frame.from_crs(lonlath, GEODETIC)
    n_points = len(ties.point_ids)
    residuals = np.empty((m, 2))
    for i, rpc in enumerate(rpcs):
        rows = np.flatnonzero(ties.image_index == i)
        if len(rows):
            residuals[rows] = ties.pixels[rows] - rpc.ground_to_image(lonlath[ties.point_index[rows]])
    worst = np.zeros(n_points)
    np.maximum.at(worst, ties.point_index, np.linalg.norm(residuals, axis=1))
    return Triangulation(frame, points, lonlath, residuals, worst)


@dataclass
class MatchReport:
    """What :func:`match_images` found.

    Attributes
    ----------
    image_ids : list of str
    keypoints : list of int
        Keypoints per image.
    pairs : list of PairMatches
    tracks : int
        Tracks built from the pairwise matches.
    inconsistent_tracks : int
        Dropped: two keypoints of one image.
    chained_beyond_threshold : int
        Dropped: two views chained through others lie beyond the epipolar threshold
        (:func:`chained_beyond_threshold`).
    rejected_tracks : int
        Dropped: a reprojection residual above the threshold after intersection.
    height_range : (low, high)
    outside_dem_band : int
        Dropped (with a search DEM): intersected more than k sigma from the DEM's height.
    views : dict
        Number of tie points seen by k images, for each k.
    """

    image_ids: list[str]
    keypoints: list[int]
    pairs: list[PairMatches] = field(repr=False)
    tracks: int
    inconsistent_tracks: int
    chained_beyond_threshold: int
    rejected_tracks: int
    height_range: tuple[float, float]
    views: dict[int, int]
    outside_dem_band: int = 0

    def to_dict(self) -> dict:
        return {
            "images": self.image_ids, "keypoints": self.keypoints, "height_range": list(self.height_range),
            "pairs": [{"images": [self.image_ids[p.image_a], self.image_ids[p.image_b]], "matches": len(p),
                       "candidates": p.candidates, "rejected_ratio": p.rejected_ratio,
                       "rejected_duplicate": p.rejected_duplicate,
                       "median_epipolar_distance_px": float(np.median(p.epipolar_distance)) if len(p) else None}
                      for p in self.pairs],
            "tracks": self.tracks, "inconsistent_tracks": self.inconsistent_tracks,
            "chained_beyond_threshold": self.chained_beyond_threshold,
            "rejected_tracks": self.rejected_tracks, "outside_dem_band": self.outside_dem_band, "tie_points_by_views": {str(k): v for k, v in self.views.items()},
        }

    def summary(self) -> str:
        lines = [f"{i}: {k} keypoints" for i, k in zip(self.image_ids, self.keypoints)]
        for p in self.pairs:
            median = f", median epipolar distance {np.median(p.epipolar_distance):.2f} px" if len(p) else ""
            lines.append(f"{self.image_ids[p.image_a]} - {self.image_ids[p.image_b]}: {len(p)} matches "
                         f"({p.candidates} with candidates, {p.rejected_ratio} failed the ratio test, "
                         f"{p.rejected_duplicate} duplicates){median}")
        lines.append(f"tracks {self.tracks}: {self.inconsistent_tracks} inconsistent, {self.chained_beyond_threshold} "
                     f"with a chained pair beyond the epipolar threshold, {self.rejected_tracks} over the reprojection "
                     f"threshold and {self.outside_dem_band} outside the DEM's band dropped; tie points by views {self.views}")
        return "\n".join(lines)


def match_images(
    images: Sequence[RasterImage],
    height_range: tuple[float, float] | None = None,
    epipolar_threshold: float = 1.5,
    ratio: float = 0.8,
    max_features: int = 5000,
    tile: int = 1024,
    min_views: int = 2,
    progress: Progress | None = None,
    search_dem: DEM | None = None,
    search_k: float = 3.0,
) -> tuple[TiePoints, MatchReport]:
    """Keypoints in every image, RPC-guided matching of every pair, tracks, geometric check.

    Parameters
    ----------
    images : RasterImage list (at least two, distinct ids; e.g. :func:`gtsam_mig.io.geotiff.open_geotiff`)
    height_range : (low, high), optional
        Ellipsoidal heights of the ground (default: :func:`default_height_range`; a DEM's range
        is much tighter, see :meth:`gtsam_mig.geometry.dem.DEM.height_range`).
    epipolar_threshold : float
        Pixels; also the largest reprojection residual a track may keep after intersection.
    min_views : int
        Keep tie points seen by at least this many images.
    search_dem : DEM, optional
        A coarse DEM with its sigma: each keypoint searches only D +- `search_k` sigma
        (:func:`dem_search_heights`); triangulated tracks are kept inside the same band.

    Raises
    ------
    InputError
        Fewer than two images, or repeated ids.
    MatchingError
        When no tie point survives.
    """
    if len(images) < 2:
        raise InputError(f"matching needs at least two images, got {len(images)}")
    ids = [im.image_id for im in images]
    if len(set(ids)) != len(ids):
        raise InputError(f"image ids must be distinct, got {ids}")
    rpcs = [im.rpc for im in images]
    height_range = default_height_range(rpcs) if height_range is None else (float(height_range[0]), float(height_range[1]))
    pairs = list(combinations(range(len(images)), 2))
    total = len(images) + len(pairs) + 1
    features = []
    for k, im in enumerate(images):
        features.append(detect_features(im, max_features, tile))
        if progress:
            progress(k + 1, total, f"keypoints {im.image_id}")
    bounds = [None] * len(images)
    if search_dem is not None:
        bounds = [dem_search_heights(rpcs[i], f.keypoints, search_dem, height_range, search_k) if len(f) else None
                  for i, f in enumerate(features)]
    matches = []
    for k, (a, b) in enumerate(pairs):
        matches.append(match_pair(features[a], features[b], rpcs[a], rpcs[b], height_range, epipolar_threshold, ratio, (a, b),
                                  bounds[a]))
        if progress:
            progress(len(images) + k + 1, total, f"match {ids[a]}-{ids[b]}")
    tracks, inconsistent = build_tracks(matches, [len(f) for f in features])
    tracks = [t for t in tracks if len(t) >= max(min_views, 2)]
    n_tracks = len(tracks)
    beyond = chained_beyond_threshold(tracks, [f.keypoints for f in features], rpcs, height_range, epipolar_threshold)
    tracks = [t for t, far in zip(tracks, beyond) if not far]
    if not tracks:
        raise MatchingError(
            f"no tie points found between {', '.join(ids)} (pair matches: {[len(m) for m in matches]}): the images may not "
            f"overlap, the height range {height_range} may miss the ground, or the RPCs disagree by more than "
            f"{epipolar_threshold} px"
        )
    point_ids, image_ids, pixels = [], [], []
    for j, track in enumerate(tracks):
        for image, keypoint in track:
            point_ids.append(f"t{j:06d}")
            image_ids.append(ids[image])
            pixels.append(features[image].keypoints[keypoint])
    ties = _in_stack_order(TiePoints.from_rows(point_ids, image_ids, pixels), ids)
    geometry = triangulate_tracks(ties, rpcs, height_range)
    good = geometry.max_residual <= epipolar_threshold
    in_band = np.ones(len(good), dtype=bool)
    if search_dem is not None:  # a chained track can leave every pair's band: hold it to the band too
        off = geometry.points_lonlath[:, 2] - search_dem.height_at(geometry.points_lonlath[:, :2])
        half = search_k * float(np.sqrt(search_dem.height_variance(np.zeros(2))[0]))
        in_band = ~(np.abs(off) > half)  # NaN (no DEM there) keeps the track
    ties = _select_points(ties, good & in_band, ids)
    if progress:
        progress(total, total, "tracks")
    if ties.n_measurements == 0:
        raise MatchingError(f"no track of {', '.join(ids)} intersects within {epipolar_threshold} px")
    views = np.bincount(ties.views)
    report = MatchReport(ids, [len(f) for f in features], matches, n_tracks, inconsistent, int(beyond.sum()),
                         int(np.sum(~good)), height_range, {k: int(v) for k, v in enumerate(views) if v and k},
                         int(np.sum(good & ~in_band)))
    return ties, report


def _in_stack_order(ties: TiePoints, ids: Sequence[str]) -> TiePoints:
    """The same measurements with ``image_ids`` equal to the stack's `ids` (images without ties included)."""
    where = {name: k for k, name in enumerate(ids)}
    remap = np.array([where[name] for name in ties.image_ids], dtype=np.intp)
    return TiePoints(ties.point_ids, list(ids), ties.point_index, remap[ties.image_index], ties.pixels, ties.sigmas)


def _select_points(ties: TiePoints, keep: NDArray[np.bool_], ids: Sequence[str]) -> TiePoints:
    """The tie points with `keep` (per point), renumbered, images in stack order."""
    rows = keep[ties.point_index]
    kept = np.flatnonzero(keep)
    renumber = np.full(len(ties.point_ids), -1)
    renumber[kept] = np.arange(len(kept))
    return TiePoints([ties.point_ids[j] for j in kept], list(ids), renumber[ties.point_index[rows]],
                     ties.image_index[rows], ties.pixels[rows], ties.sigmas[rows])
