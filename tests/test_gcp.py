"""ASP ground control point files: reading, writing, sigma frames, malformed lines."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.geometry.control import GroundControlPoint
from gtsam_mig.imagery.stack import ImageNameWarning, gcp_image_lookup, image_lookup
from gtsam_mig.io.gcp import read_gcp_file, read_gcp_files, write_gcp_file
from gtsam_mig.plumbing.errors import FileFormatError, InputError

ASP_SAMPLE = "5 23.7 160.1 427.1 1.0 1.0 1.0 image1.tif 124.5 19.7 1.0 1.0 image2.tif 254.3 73.9 1.0 1.0\n"


def test_reads_the_asp_documentation_sample(tmp_path):
    path = tmp_path / "sample.gcp"
    path.write_text("# a comment\n" + ASP_SAMPLE + "\n  # commas too\n6,23.71,160.11,430,2,2,3,image1.tif,10,20,0.5,0.5\n")
    first, second = read_gcp_file(path)
    assert first.gcp_id == "5" and (first.lat, first.lon, first.height) == (23.7, 160.1, 427.1)
    assert first.images == ("image1.tif", "image2.tif")
    assert first.pixels.tolist() == [[124.5, 19.7], [254.3, 73.9]] and first.pixel_sigmas.tolist() == [[1, 1], [1, 1]]
    assert second.sigmas.tolist() == [2, 2, 3] and second.pixels.tolist() == [[10, 20]]


def test_round_trip_keeps_every_bit(tmp_path):
    g = GroundControlPoint("17", 43.26171234567891, 5.442912345678912, 187.123456789, np.array([0.1, 0.2, 0.3]),
                           ("img_01", "img_02"), np.array([[10.123456789, 20.5], [30.25, 40.0]]), np.array([[0.3, 0.3], [0.5, 0.4]]))
    (back,) = read_gcp_file(write_gcp_file(tmp_path / "g.gcp", [g]))
    assert (back.lat, back.lon, back.height) == (g.lat, g.lon, g.height)
    assert np.array_equal(back.pixels, g.pixels) and np.array_equal(back.sigmas, g.sigmas) and back.images == g.images


def test_sigma_frames():
    """ECEF sigmas rotate into ENU (trace and eigenvalues kept); lat/lon/height sigmas land on N, E, U."""
    g = GroundControlPoint("1", 43.26, 5.44, 200.0, np.array([1.0, 2.0, 3.0]), (), np.zeros((0, 2)), np.zeros((0, 2)))
    frame = LocalFrame.at(g.lonlath, GEODETIC)
    ecef = g.covariance_enu(frame)
    assert np.allclose(np.linalg.eigvalsh(ecef), [1.0, 4.0, 9.0])
    assert not np.allclose(ecef, np.diag(np.diag(ecef)))  # ECEF axes are not ENU axes at 43N 5E
    equal = GroundControlPoint("2", 43.26, 5.44, 200.0, np.array([2.0, 2.0, 2.0]), (), np.zeros((0, 2)), np.zeros((0, 2)))
    assert np.allclose(equal.covariance_enu(frame), 4.0 * np.eye(3))
    assert np.allclose(g.covariance_enu(frame, "lat_lon_height"), np.diag([4.0, 1.0, 9.0]))


@pytest.mark.parametrize("line, message", [
    ("1 43 5 200 1 1\n", "fields"),
    ("1 43 5 200 1 1 1 img 10 20 1\n", "fields"),
    ("1 x 5 200 1 1 1\n", "not a number"),
    ("1 95 5 200 1 1 1\n", "latitude"),
    ("1 43 185 200 1 1 1\n", "longitude 185.0 is outside"),
    ("1 43 5 200 1 1 1 img.tif 10 20 1 1 # a trailing note\n", "fields"),  # '#' starts a comment only at a line's start
    ("1 43 5 200 1 0 1\n", "positive"),
    ("1 43 5 200 1 1 1 img 10 20 1 -1\n", "positive"),
    ("1 43 5 nan 1 1 1\n", "not finite"),
    ("1 43 5 200 1 1 1\n1 43 5 200 1 1 1\n", "repeated"),
    ("# nothing\n", "no ground control"),
])
def test_malformed_gcp_files_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.gcp"
    path.write_text(line)
    with pytest.raises(FileFormatError, match=message) as info:
        read_gcp_file(path)
    assert str(path) in str(info.value)


def test_image_names_match_by_path_name_or_stem():
    where = image_lookup(["/data/img_01.tif", "img_02.tif", "img_03", "other.tif"], ["img_01", "img_02", "img_03"],
                         ["/x/img_01.tif", "/x/img_02.tif", "/x/img_03.tif"])
    assert where == [0, 1, 2, None]


def test_a_hash_inside_a_line_is_data(tmp_path):
    path = tmp_path / "hash.gcp"
    path.write_text("7 43 5 200 1 1 1 /data/run#2/img_01.tif 10 20 1 1\n")
    (gcp,) = read_gcp_file(path)
    assert gcp.images == ("/data/run#2/img_01.tif",)
    back = GroundControlPoint("a#b", 43, 5, 200, np.ones(3), gcp.images, gcp.pixels, gcp.pixel_sigmas)
    assert read_gcp_file(write_gcp_file(tmp_path / "back.gcp", [back]))[0].gcp_id == "a#b"
    with pytest.raises(InputError, match="starts with '#'"):
        write_gcp_file(tmp_path / "comment.gcp", [GroundControlPoint("#1", 43, 5, 200, np.ones(3), (), np.zeros((0, 2)), np.zeros((0, 2)))])


def test_an_id_in_two_gcp_files_is_refused(tmp_path):
    (tmp_path / "a.gcp").write_text("1 43 5 200 1 1 1\n2 43 5 200 1 1 1\n")
    (tmp_path / "b.gcp").write_text("3 43 5 200 1 1 1\n2 43.1 5 200 1 1 1\n")
    assert [g.gcp_id for g in read_gcp_files([tmp_path / "a.gcp"])] == ["1", "2"]
    with pytest.raises(FileFormatError, match=r"GCP id '2' is also in .*a\.gcp") as info:
        read_gcp_files([tmp_path / "a.gcp", tmp_path / "b.gcp"])
    assert "b.gcp" in str(info.value)


def test_gcp_image_names_match_the_exact_path_or_a_bare_file_name(tmp_path):
    stack = ["img_01", "img_02"], [str(tmp_path / "triplet" / "img_01.tif"), str(tmp_path / "triplet" / "img_02.tif")]
    names = [str(tmp_path / "triplet" / "img_01.tif"), "img_02.tif", "pair/img_01.tif", str(tmp_path / "pair" / "img_02.tif"),
             str(tmp_path / "triplet" / "." / "img_02.tif")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # none of these is a stem-only match
        assert gcp_image_lookup(names, *stack) == [0, 1, None, None, 1]  # a pair's img_01 is not the triplet's
    with pytest.warns(ImageNameWarning, match="'img_01' is taken for .*img_01.tif by its stem only"):
        assert gcp_image_lookup(["img_01"], *stack) == [0]
    with pytest.raises(InputError, match="fits 2 images"):
        gcp_image_lookup(["img_01.tif"], ["a", "b"], ["/x/img_01.tif", "/y/img_01.tif"])
