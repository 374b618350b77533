"""The tie-point file: round trip and malformed input."""

import numpy as np
import pytest

from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.io.tiepoints import read_tiepoints, write_tiepoints
from gtsam_mig.plumbing.errors import FileFormatError, InputError


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 1024, size=(6, 2))
    ties = TiePoints.from_rows(["a", "a", "b", "b", "b", "c"], ["i1", "i2", "i1", "i2", "i3", "i3"], pixels,
                               [[0.3, 0.4]] * 5 + [[np.nan, np.nan]])
    back = read_tiepoints(write_tiepoints(tmp_path / "t.csv", ties, comment="made by a test"))
    assert back.point_ids == ["a", "b", "c"] and back.image_ids == ["i1", "i2", "i3"]
    assert np.array_equal(back.pixels, pixels)  # repr() keeps every bit
    assert np.array_equal(back.point_index, ties.point_index) and np.array_equal(back.image_index, ties.image_index)
    assert np.isnan(back.sigmas[5]).all() and np.array_equal(back.sigmas[:5], ties.sigmas[:5])
    assert back.views.tolist() == [2, 3, 1]
    assert back.with_default_sigma(0.5)[5].tolist() == [0.5, 0.5]


@pytest.mark.parametrize(
    "text, message",
    [
        ("point_id,image_id,col\n", "lacks column"),
        ("point_id,image_id,col,row\n", "no tie points"),
        ("point_id,image_id,col,row\np,i,1,x\n", "not a number"),
        ("point_id,image_id,col,row\np,i,1,nan\n", "not finite"),
        ("point_id,image_id,col,row\np,i,1,2\np,i,3,4\n", "measured again"),
        ("point_id,image_id,col,row,sigma_col\np,i,1,2,3\n", "both sigma_col"),
        ("point_id,image_id,col,row,sigma_col,sigma_row\np,i,1,2,0,1\n", "positive"),
        ("point_id,image_id,col,row\np,i,1\n", "fields"),
        ("point_id,image_id,col,row\n,i,1,2\n", "empty"),
        ("", "no header"),
        ("point_id,image_id,col,row,col\np,i,1,2,3\n", "names column.* col more than once"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=message) as caught:
        read_tiepoints(path)
    assert str(path) in str(caught.value)


def test_duplicate_pair_in_memory():
    with pytest.raises(InputError, match="more than once"):
        TiePoints.from_rows(["a", "a"], ["i", "i"], [[1, 2], [3, 4]])


def test_ids_starting_with_a_hash_survive_the_file(tmp_path):
    """A point id '#1' written bare would start a comment line and its rows would be lost."""
    ties = TiePoints.from_rows(["#1", "#1", " #2", " #2", "p#3", "p#3"], ["i1", "i2"] * 3, np.arange(12.0).reshape(6, 2),
                               [[0.3, 0.3], [np.nan, np.nan]] * 3)
    back = read_tiepoints(write_tiepoints(tmp_path / "t.csv", ties))
    assert back.point_ids == ["#1", "#2", "p#3"] and back.n_measurements == 6  # the reader strips the blank
    assert np.array_equal(back.pixels, ties.pixels) and np.isnan(back.sigmas[1::2]).all()
