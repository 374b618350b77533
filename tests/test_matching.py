"""Tie points from the real Pleiades crops: keypoint positions, RPC-guided matching, tracks."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")
pytest.importorskip("rasterio")

from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.imagery.matching import (  # noqa: E402
    Features,
    PairMatches,
    build_tracks,
    chained_beyond_threshold,
    epipolar_curves,
    match_images,
    match_pair,
    sift_keypoints,
    triangulate_tracks,
)
from gtsam_mig.io.geotiff import open_geotiff  # noqa: E402
from gtsam_mig.io.tiepoints import read_tiepoints, write_tiepoints  # noqa: E402
from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError, MatchingError  # noqa: E402

DATA = Path(__file__).parent / "data" / "pleiades"
PAIR_HEIGHTS = (2000.0, 2600.0)  # La Reunion: the pair's ground is at 2280-2370 m


@pytest.fixture(scope="module")
def pair():
    images = [open_geotiff(DATA / "pair" / f"img_0{k}.tif") for k in (1, 2)]
    ties, report = match_images(images, PAIR_HEIGHTS, epipolar_threshold=3.0)
    return images, ties, report


def test_keypoints_are_pixel_centres():
    """A Gaussian blob centred at a known sub-pixel position is found there (0-based pixel centres)."""
    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    for centre in ([30.3, 33.7], [25.0, 40.5]):
        blob = 40 + 180 * np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * 3.0**2))
        points, descriptors = sift_keypoints(blob.astype(np.uint8))
        nearest = points[np.argmin(np.linalg.norm(points - centre, axis=1))]
        assert descriptors.shape[1] == 128
        assert np.linalg.norm(nearest - centre) < 0.05


def test_vectorised_image_to_ground_equals_the_rpc_own(pair):
    rpc = pair[0][0].rpc
    pixels = np.array([[10.0, 20.0], [300.5, 150.25], [160.0, 310.0]])
    many = rpc.image_to_ground_many(pixels, 2300.0)
    for pixel, ground in zip(pixels, many):
        assert np.allclose(ground, rpc.image_to_ground(pixel, 2300.0), atol=1e-10)


def test_epipolar_curve_passes_through_the_true_match(pair):
    """A ground point seen in A lies on A's epipolar curve in B at its own height."""
    (a, b), _, _ = pair
    ground = np.array([[*a.rpc.image_to_ground(np.array([150.0, 170.0]), 2310.0)[:2], 2310.0]])
    x_b = b.rpc.ground_to_image(ground)[0]
    curve = epipolar_curves(a.rpc, b.rpc, [[150.0, 170.0]], (2300.0, 2320.0), samples=3)[0]
    assert np.allclose(curve[1], x_b, atol=1e-6)
    assert np.linalg.norm(curve[2] - curve[0]) > 5  # 20 m of height moves the point by pixels: stereo


def test_pair_matches_follow_the_rpcs(pair):
    images, ties, report = pair
    assert report.pairs[0].candidates > 500 and len(report.pairs[0]) > 300
    assert ties.image_ids == ["img_01", "img_02"] and np.all(ties.views == 2)
    assert np.median(report.pairs[0].epipolar_distance) < 1.5
    geometry = triangulate_tracks(ties, [im.rpc for im in images], PAIR_HEIGHTS)
    assert geometry.max_residual.max() <= 3.0
    # two views cannot expose a mismatch along the epipolar curve: a few points get wrong heights
    assert np.mean((geometry.points_lonlath[:, 2] > 2250) & (geometry.points_lonlath[:, 2] < 2400)) > 0.97
    # the pair's relative pointing error: equal and opposite mean residuals, ~0.3 px across track
    mean = [geometry.residuals[ties.image_index == i].mean(axis=0) for i in (0, 1)]
    assert np.allclose(mean[0], -mean[1], atol=0.02) and 0.15 < abs(mean[0][0]) < 0.6


def test_tie_points_round_trip_through_the_file(pair, tmp_path):
    _, ties, _ = pair
    back = read_tiepoints(write_tiepoints(tmp_path / "ties.csv", ties, comment="gtsam-mig match (test)"))
    assert back.point_ids == ties.point_ids and np.array_equal(back.pixels, ties.pixels)


def test_tracks_chain_pairs_and_drop_inconsistent_ones():
    def m(a, b, ia, ib):
        return PairMatches(a, b, np.array(ia), np.array(ib), np.zeros(len(ia)), np.zeros(len(ia)), 0, 0, 0)

    # 0:0 - 1:5 - 2:7 chain into one 3-view track; 0:1 - 1:2 and 1:2 - 2:3 and 0:4 - 2:3 make 0 hold two keypoints
    matches = [m(0, 1, [0, 1], [5, 2]), m(1, 2, [5, 2], [7, 3]), m(0, 2, [4], [3])]
    tracks, inconsistent = build_tracks(matches, [10, 10, 10])
    assert inconsistent == 1
    assert [t.tolist() for t in tracks] == [[[0, 0], [1, 5], [2, 7]]]


def test_images_that_do_not_overlap_give_no_matches():
    far = [open_geotiff(DATA / "pair" / "img_01.tif"), open_geotiff(DATA / "triplet" / "img_01.tif", image_id="marseille")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(MatchingError, match="no tie points"):
            match_images(far, (100.0, 300.0))
    with pytest.raises(InputError, match="at least two"):
        match_images(far[:1])


def test_triangulation_refuses_parallel_rays(pair):
    """One image measured twice for a point gives two identical rays: our error, not numpy's."""
    images, ties, _ = pair
    rpc = images[0].rpc
    twin = TiePoints.from_rows(["p", "p"], ["a", "b"], [[100.0, 120.0], [100.0, 120.0]])
    with pytest.raises(DegenerateGeometryError, match="'p'.*parallel"):
        triangulate_tracks(twin, [rpc, rpc], PAIR_HEIGHTS)


def test_the_epipolar_band_is_the_threshold_in_pixels(pair):
    """A keypoint 2.5 px across the curve is a candidate at a 3 px threshold, one 3.5 px across is not
    (kills comparing the squared distance, px^2, with the threshold in px; the second case crashed
    when every keypoint of the band's cover was beyond the threshold)."""
    (a, b), _, _ = pair
    curve = epipolar_curves(a.rpc, b.rpc, [[150.0, 170.0]], PAIR_HEIGHTS)[0]
    middle = len(curve) // 2
    along = (curve[middle + 1] - curve[middle - 1]) / np.linalg.norm(curve[middle + 1] - curve[middle - 1])
    across = np.array([-along[1], along[0]])
    descriptor = np.full((1, 128), 7.0, np.float32)
    for offset, matched in ((2.5, True), (3.5, False)):
        features_b = Features("b", (curve[middle] + offset * across)[None, :], descriptor)
        found = match_pair(Features("a", np.array([[150.0, 170.0]]), descriptor), features_b, a.rpc, b.rpc, PAIR_HEIGHTS,
                           epipolar_threshold=3.0)
        assert len(found) == int(matched)
        if matched:
            assert abs(found.epipolar_distance[0] - offset) < 0.01


@pytest.fixture(scope="module")
def triplet():
    images = [open_geotiff(DATA / "triplet" / f"img_0{k}.tif") for k in (1, 2, 3)]
    return images, *match_images(images, TRIPLET_HEIGHTS, epipolar_threshold=3.0)


TRIPLET_HEIGHTS = (50.0, 320.0)  # Marseille: the triplet's ground is at 68-275 m


def test_every_pair_of_a_chained_track_is_within_the_threshold(triplet):
    """01-02 and 02-03 within 3 px chain into tracks whose 01-03 pair was beyond it (6 on these crops)."""
    images, ties, report = triplet
    assert report.chained_beyond_threshold > 0 and report.to_dict()["chained_beyond_threshold"] == report.chained_beyond_threshold
    for i in range(3):
        for j in range(i + 1, 3):
            in_i = dict(zip(ties.point_index[ties.image_index == i], ties.pixels[ties.image_index == i]))
            in_j = dict(zip(ties.point_index[ties.image_index == j], ties.pixels[ties.image_index == j]))
            both = sorted(set(in_i) & set(in_j))
            curves = epipolar_curves(images[i].rpc, images[j].rpc, [in_i[k] for k in both], TRIPLET_HEIGHTS)
            # distance to the polyline, each segment resampled every 0.01 of its length
            t = np.linspace(0, 1, 101)[None, None, :, None]
            dense = (curves[:, :-1, None] * (1 - t) + curves[:, 1:, None] * t).reshape(len(both), -1, 2)
            distance = np.min(np.linalg.norm(dense - np.array([in_j[k] for k in both])[:, None], axis=2), axis=1)
            assert len(both) > 500 and distance.max() < 3.0 + 1e-3


def test_chained_pairs_are_tested_like_matched_ones(pair):
    (a, b), _, _ = pair
    curve = epipolar_curves(a.rpc, b.rpc, [[150.0, 170.0]], PAIR_HEIGHTS)[0]
    along = (curve[4] - curve[2]) / np.linalg.norm(curve[4] - curve[2])
    keypoints = [np.array([[150.0, 170.0]]), np.array([curve[3], curve[3] + 3.5 * np.array([-along[1], along[0]])])]
    tracks = [np.array([[0, 0], [1, 0]]), np.array([[0, 0], [1, 1]])]
    assert chained_beyond_threshold(tracks, keypoints, [a.rpc, b.rpc], PAIR_HEIGHTS, 3.0).tolist() == [False, True]


def test_a_tie_pixel_far_outside_the_image_is_named(triplet):
    """A pixel at 1e7 px: the RPC's inverse diverges; said so with the tie point, not 'ground points contain NaN'."""
    from gtsam_mig.plumbing.errors import ConvergenceError, OutsideImageError

    (a, b, _), _, _ = triplet
    far = TiePoints.from_rows(["p", "p", "q", "q"], ["img_01", "img_02"] * 2, [[100.0, 120.0], [101.0, 119.0], [1e7, 128.0], [99.0, 130.0]])
    with pytest.raises(OutsideImageError, match=r"tie point 'q': pixel \(1e\+07, 128\) of img_01 has no ray: .*diverged"):
        triangulate_tracks(far, [a.rpc, b.rpc], TRIPLET_HEIGHTS)
    for inverse in (lambda: a.rpc.image_to_ground(np.array([1e7, 128.0]), 50.0),
                    lambda: a.rpc.image_to_ground_many(np.array([[100.0, 120.0], [1e7, 128.0]]), 50.0)):
        with pytest.raises(ConvergenceError, match=r"img_01 diverged for image point \[10000000.0, 128.0\]"):
            inverse()
