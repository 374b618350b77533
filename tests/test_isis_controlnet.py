"""ISIS binary control networks: the reader against the decoded CSV, round trips, malformed files.

The reference is ``tests/data/ctx_syrtis/controlnet_decoded.csv``, decoded from the same
``controlnet.net`` by a separate decoder and by the protobuf library (SOURCE.txt there); the byte
patterns of the malformed-file tests and of the encoder test are assembled here from the
protobuf wire-format rules, not by the module under test.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.io.isis_controlnet import (
    AprioriSource,
    ControlMeasure,
    ControlNetHeader,
    ControlNetwork,
    ControlPoint,
    LogData,
    MeasureType,
    PointType,
    csm_to_isis,
    images_for_serials,
    isd_clock_count,
    isis_to_csm,
    read_control_network,
    write_control_network,
)
from gtsam_mig.plumbing.errors import FileFormatError, InputError

DATA = Path(__file__).parent / "data" / "ctx_syrtis"
NET = DATA / "controlnet.net"
ISDS = sorted(DATA.glob("*.lev1.json"))
POINTS_START = 65621  # SOURCE.txt: HeaderStartByte 65536 + HeaderBytes 85


@pytest.fixture(scope="module")
def network() -> ControlNetwork:
    return read_control_network(NET)


@pytest.fixture(scope="module")
def rows() -> list[dict[str, str]]:
    with (DATA / "controlnet_decoded.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _number(text: str) -> float | None:
    return None if text == "" else float(text)


def test_reader_equals_the_decoded_csv_field_by_field(network, rows):
    assert len(rows) == 930 == network.n_measures
    assert len(network.points) == 449
    images = {
        serial: path.name.removesuffix(".lev1.json")
        for serial, path in images_for_serials(network.serial_numbers(), ISDS).items()
    }
    flat = [(p, k) for p in network.points for k in range(len(p.measures))]
    assert [(p.id, k) for p, k in flat] == [(r["point_id"], int(r["measure_index"])) for r in rows]
    for (point, k), row in zip(flat, rows):
        measure = point.measures[k]
        assert point.type == PointType[row["point_type"].upper()]
        assert len(point.measures) == int(row["n_measures"])
        assert (point.reference_index == k) == (row["is_reference"] == "1")
        assert measure.serial_number == row["serial_number"]
        assert images[measure.serial_number] == row["image"]
        assert measure.type.name.replace("_", "") == row["measure_type"].upper()
        for name in ("sample", "line", "sample_residual", "line_residual", "apriori_sample", "apriori_line"):
            assert getattr(measure, name) == _number(row[name]), (point.id, k, name)  # exact, or both absent
        for name, log in (
            ("goodness_of_fit", "GoodnessOfFit"),
            ("min_pixel_zscore", "MinimumPixelZScore"),
            ("max_pixel_zscore", "MaximumPixelZScore"),
        ):
            assert measure.log_value(log) == _number(row[name]), (point.id, k, name)
        assert point.apriori_surf_point_source.name.replace("_", "") == row["apriori_source"].upper()
        for axis in "xyz":
            assert getattr(point, f"apriori_{axis}") == _number(row[f"apriori_{axis}"])
            assert getattr(point, f"adjusted_{axis}") == _number(row[f"adjusted_{axis}"])
        stored = [_number(row[f"adjusted_cov_{c}"]) for c in ("xx", "xy", "xz", "yy", "yz", "zz")]
        assert list(point.adjusted_covar) == stored
        diagonal = np.diag(point.adjusted_covariance)
        assert [math.sqrt(v) for v in diagonal] == [_number(row[f"adjusted_sigma_{a}"]) for a in "xyz"]
        assert point.apriori_covar == () and measure.sample_sigma is None and measure.line_sigma is None


def test_header_and_content_summary(network):
    header = network.header
    assert (header.network_id, header.target_name, header.description) == ("SYRTIS_MAJOR_CTX", "Mars", "CTX TEST")
    assert header.created == header.last_modified == "2018-05-15T17:12:32"
    assert header.num_points is None and header.serial_numbers == ()  # fields 7 and 8 are absent
    assert sum(p.id.endswith(tuple(f"_grid_{n}" for n in range(1000))) for p in network.points) == 328
    assert all(p.ignore is None and p.jigsaw_rejected is None and p.edit_lock is None for p in network.points)
    assert [len(p.measures) for p in network.points].count(3) == 32


def test_write_then_read_is_identical_and_byte_exact(network, tmp_path):
    out = write_control_network(tmp_path / "copy.net", network)
    assert read_control_network(out) == network
    assert out.read_bytes() == NET.read_bytes()  # the ISIS-written file, byte for byte


def _layout(path: Path) -> tuple[dict[str, int], list[int]]:
    """The label's Core numbers and the point lengths, walked here from the bytes."""
    data = path.read_bytes()
    label = data[: data.index(b"\0")].decode()
    core = {
        k: int(re.search(rf"{k}\s*=\s*(\d+)", label).group(1))
        for k in ("HeaderStartByte", "HeaderBytes", "PointsStartByte", "PointsBytes")
    }
    at, lengths = core["PointsStartByte"], []
    while at < len(data):
        (size,) = struct.unpack_from("<I", data, at)
        lengths.append(size)
        at += 4 + size
    assert at == len(data)
    return core, lengths


def test_an_adjusted_network_reads_back_its_points(network, tmp_path):
    rng = np.random.default_rng(7)
    points = network.adjusted_points() + rng.normal(0, 50, (449, 3))
    roots = rng.normal(0, 30, (449, 3, 3))
    covariances = roots @ roots.transpose(0, 2, 1) + 100 * np.eye(3)
    residuals = rng.normal(0, 0.5, (930, 2))
    rejected = np.zeros(930, bool)
    rejected[[3, 400]] = True
    adjusted = network.with_adjustment(points, covariances, residuals, rejected)
    out = write_control_network(tmp_path / "adjusted.net", adjusted)
    back = read_control_network(out)
    assert back == adjusted
    np.testing.assert_array_equal(back.adjusted_points(), points)
    np.testing.assert_allclose(back.adjusted_covariances(), covariances, rtol=1e-15, atol=0)
    got = np.array([[m.sample_residual, m.line_residual] for p in back.points for m in p.measures])
    np.testing.assert_array_equal(got, residuals)
    flags = [bool(m.jigsaw_rejected) for p in back.points for m in p.measures]
    assert np.flatnonzero(flags).tolist() == [3, 400]
    np.testing.assert_array_equal(back.apriori_points(), network.apriori_points())  # untouched
    # the label describes the bytes: header at 65536, points right behind it, PointsBytes covering them all
    core, lengths = _layout(out)
    assert core["HeaderStartByte"] == 65536
    assert core["PointsStartByte"] == core["HeaderStartByte"] + core["HeaderBytes"]
    assert core["PointsBytes"] == sum(4 + n for n in lengths) and len(lengths) == 449
    assert core["PointsBytes"] > 202159  # two measures gained the jigsawRejected flag


def test_with_adjustment_refuses_bad_input(network):
    points = network.adjusted_points()
    with pytest.raises(InputError, match="shape"):
        network.with_adjustment(points[:10])
    with pytest.raises(InputError, match="covariance of point 0"):
        network.with_adjustment(points, -np.tile(np.eye(3), (449, 1, 1)))
    with pytest.raises(InputError, match="boolean"):
        network.with_adjustment(points, rejected=np.zeros(930))
    without = network.with_adjustment(points)
    assert without.points[0].adjusted_covariance is None  # an old covariance would describe other points


def test_accessors(network, rows):
    assert network.apriori_points().shape == (449, 3)
    covariances = network.adjusted_covariances()
    assert covariances.shape == (449, 3, 3)
    np.testing.assert_array_equal(covariances, covariances.transpose(0, 2, 1))
    sigmas = np.sqrt(np.diagonal(covariances, axis1=1, axis2=2))
    assert 60 < sigmas[:, 0].min() and sigmas[:, 0].max() < 140 and 300 < sigmas[:, 2].min() < sigmas[:, 2].max() < 345
    with pytest.raises(InputError, match="a-priori covariance"):
        network.apriori_covariances()  # the file has none
    by_image = network.measures_by_image()
    assert {s: len(m.point_index) for s, m in by_image.items()} == {
        "MRO/CTX/0884541979:200": 449,
        "MRO/CTX/0891288961:044": 317,
        "MRO/CTX/1016816309:030": 164,
    }
    g21 = by_image["MRO/CTX/1016816309:030"]
    expected = [[float(r["sample"]) - 0.5, float(r["line"]) - 0.5] for r in rows if r["image"].startswith("G21")]
    np.testing.assert_array_equal(g21.pixels, expected)
    assert np.isnan(g21.sigmas).all()
    for p, k, pixel in zip(g21.point_index, g21.measure_index, g21.pixels):
        measure = network.points[p].measures[k]
        assert measure.serial_number == g21.serial_number
        np.testing.assert_array_equal(csm_to_isis(pixel), [measure.sample, measure.line])
    # an ignored measure (or point) is left out unless asked for
    first = network.points[0]
    ignored = dataclasses.replace(
        first, measures=(dataclasses.replace(first.measures[0], ignore=True), *first.measures[1:])
    )
    edited = ControlNetwork(network.header, (ignored, *network.points[1:]))
    assert len(edited.measures_by_image()["MRO/CTX/0884541979:200"].point_index) == 448
    assert len(edited.measures_by_image(include_ignored=True)["MRO/CTX/0884541979:200"].point_index) == 449


def test_csm_pixels_are_isis_minus_a_half():
    np.testing.assert_array_equal(isis_to_csm([[1.0, 1.0], [5000.0, 52224.0]]), [[0.5, 0.5], [4999.5, 52223.5]])
    np.testing.assert_array_equal(csm_to_isis(isis_to_csm([3.25, 7.75])), [3.25, 7.75])


def test_serial_numbers_map_to_isds_by_clock_count(network, tmp_path):
    mapping = images_for_serials(network.serial_numbers(), ISDS)
    assert {s: p.name for s, p in mapping.items()} == {
        "MRO/CTX/0884541979:200": "P15_006844_2009_XN_20N286W.lev1.json",
        "MRO/CTX/0891288961:044": "P17_007846_2007_XN_20N286W.lev1.json",
        "MRO/CTX/1016816309:030": "G21_026491_2001_XN_20N286W.lev1.json",
    }
    # the keyword's value is the ephemeris time of that clock count (a hex double): the image's start time
    for serial, path in mapping.items():
        isd = json.loads(path.read_text())
        (value,) = [v for k, v in isd["naif_keywords"].items() if k.startswith("CLOCK_ET_")]
        assert struct.unpack("<d", bytes.fromhex(value))[0] == isd["starting_ephemeris_time"]
        assert isd_clock_count(isd) == serial.rsplit("/", 1)[1]
    with pytest.raises(InputError, match="no ISD has clock count '0000000000:000'"):
        images_for_serials(["MRO/CTX/0000000000:000"], ISDS)
    twin = tmp_path / "twin.json"
    twin.write_bytes(ISDS[0].read_bytes())
    with pytest.raises(InputError, match="same clock count"):
        images_for_serials([], [ISDS[0], twin])
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"naif_keywords": {"BODY499_RADII": [3396.19, 3396.19, 3376.2]}}))
    with pytest.raises(FileFormatError, match="0 clock counts"):
        isd_clock_count(bare)


def test_every_field_round_trips_and_encodes_as_the_wire_format_says(tmp_path):
    log = (LogData(double_data_type=-1, double_data_value=2.5), LogData(bool_data_type=1, bool_data_value=False))
    measure = ControlMeasure(
        "MRO/CTX/1:2",
        MeasureType.MANUAL,
        sample=1.5,
        line=2.5,
        chooser_name="me",
        datetime="2020-01-01T00:00:00",
        edit_lock=True,
        ignore=False,
        jigsaw_rejected=True,
        diameter=3.0,
        apriori_sample=1.0,
        apriori_line=2.0,
        sample_sigma=0.25,
        line_sigma=0.5,
        log=log,
        unknown_fields=(b"\xf8\x01\x07",),
    )  # field 31, varint 7
    points = tuple(
        ControlPoint(
            f"p{kind.value}",
            kind,
            edit_lock=True,
            ignore=True,
            jigsaw_rejected=False,
            reference_index=0,
            apriori_surf_point_source=AprioriSource.DEM,
            apriori_surf_point_source_file="dem.cub",
            apriori_radius_source=AprioriSource.ELLIPSOID,
            apriori_radius_source_file="r.cub",
            latitude_constrained=True,
            longitude_constrained=True,
            radius_constrained=False,
            apriori_x=1.0,
            apriori_y=-2.0,
            apriori_z=3e6,
            apriori_covar=(4.0, 0.1, 0.2, 5.0, 0.3, 6.0),
            adjusted_x=1.5,
            adjusted_y=-2.5,
            adjusted_z=3.5e6,
            adjusted_covar=(1, 0, 0, 1, 0, 1),
            log=log,
            measures=(measure, dataclasses.replace(measure, serial_number="MRO/CTX/3:4")),
        )
        for kind in PointType
    )
    header = ControlNetHeader(
        "net",
        "Mars",
        "c",
        "m",
        "a description",
        "user",
        num_points=5,
        serial_numbers=("MRO/CTX/1:2",),
        target_radii=(3396190.0, 3396190.0, 3376200.0),
    )
    network = ControlNetwork(header, points)
    back = read_control_network(write_control_network(tmp_path / "all.net", network))
    assert back == network
    assert back.points[0].type == PointType.OBSOLETE_TIE and back.points[0].apriori_covariance[0, 1] == 0.1
    # the first point's bytes, assembled from the protobuf encoding rules
    core, _ = _layout(tmp_path / "all.net")
    data = (tmp_path / "all.net").read_bytes()
    start = core["PointsStartByte"] + 4
    expected_start = (
        b"\x0a\x02p0"
        b"\x10\x00"
        b"\x28\x01"
        b"\x30\x01"
        b"\x38\x00"
        b"\x40\x00"
        b"\x48\x05"
        b"\x52\x07dem.cub"
        b"\x58\x04"
        b"\x62\x05r.cub"
        b"\x68\x01"
        b"\x70\x01"
        b"\x78\x00"
        + b"\x81\x01"
        + struct.pack("<d", 1.0)
        + b"\x89\x01"
        + struct.pack("<d", -2.0)
        + b"\x91\x01"
        + struct.pack("<d", 3e6)
        + b"\x9a\x01\x30"
        + struct.pack("<6d", 4.0, 0.1, 0.2, 5.0, 0.3, 6.0)
    )
    assert data[start : start + len(expected_start)] == expected_start
    negative_log = b"\x08" + b"\xff" * 9 + b"\x01" + b"\x11" + struct.pack("<d", 2.5)  # int32 -1: ten bytes
    assert b"\xc2\x01" + bytes([len(negative_log)]) + negative_log in data  # field 24 (point log)
    assert b"\xf8\x01\x07" in data
    assert data[65536 : 65536 + 5] == b"\x0a\x03net"


def test_a_covariance_of_other_than_six_values_is_refused(network, tmp_path):
    bad = dataclasses.replace(network.points[0], adjusted_covar=(1.0, 2.0))
    with pytest.raises(InputError, match="6 values"):
        write_control_network(tmp_path / "bad.net", ControlNetwork(network.header, (bad,)))


# --- malformed files: every one a FileFormatError naming the place --------------------------------


def _first_point_apriori_x_tag(data: bytes, rows) -> int:
    """Offset of the tag of field 16 (aprioriX, wire type 1: 0x81 0x01) of the first point."""
    at = data.index(b"\x81\x01" + struct.pack("<d", float(rows[0]["apriori_x"])), POINTS_START)
    assert at < POINTS_START + 4 + struct.unpack_from("<I", data, POINTS_START)[0]
    return at


def _patched(tmp_path: Path, data: bytes, at: int, new: bytes) -> Path:
    path = tmp_path / "bad.net"
    path.write_bytes(data[:at] + new + data[at + len(new) :])
    return path


FIRST_ID = "point 0 \\(id 'P15_006844_2009_XN_20N286W_bndry_1'\\)"


def test_truncated_file(tmp_path):
    path = tmp_path / "short.net"
    path.write_bytes(NET.read_bytes()[:-100])
    with pytest.raises(FileFormatError, match="truncated: .*65621-267780, the file has 267680 bytes"):
        read_control_network(path)


@pytest.mark.parametrize(
    "tag, expected",
    [
        (b"\x83", r"field 16 has wire type 3 \(start group\)"),
        (b"\x80", r"field 16 \(aprioriX\) has wire type 0 \(varint\), expected 1"),
        (b"\x87", r"field 16 has wire type 7 \(invalid\)"),
    ],
)
def test_corrupt_tag(tmp_path, rows, tag, expected):
    data = NET.read_bytes()
    at = _first_point_apriori_x_tag(data, rows)
    with pytest.raises(FileFormatError, match=f"{FIRST_ID}, message at byte 65625, byte {at}: {expected}"):
        read_control_network(_patched(tmp_path, data, at, tag))


def test_corrupt_tag_inside_a_measure(tmp_path):
    data = NET.read_bytes()
    at = data.index(b"\x19" + struct.pack("<d", 850.0), POINTS_START)  # the first measure's sample (field 3)
    with pytest.raises(
        FileFormatError, match=rf"{FIRST_ID}.*byte {at}: measures\[0\]: field 3 \(sample\) has wire type 0"
    ):
        read_control_network(_patched(tmp_path, data, at, b"\x18"))


def test_truncated_message_and_lengths_past_the_end(tmp_path):
    data = NET.read_bytes()
    (size,) = struct.unpack_from("<I", data, POINTS_START)
    shorter = _patched(tmp_path, data, POINTS_START, struct.pack("<I", size - 1))
    with pytest.raises(FileFormatError, match=f"{FIRST_ID}.*length \\d+ runs past the end of its message"):
        read_control_network(shorter)
    longer = _patched(tmp_path, data, POINTS_START, struct.pack("<I", 10**6))
    with pytest.raises(
        FileFormatError,
        match="point 0 at byte 65621: its length 1000000 runs past the end of the "
        "points \\(byte 267780, PointsBytes\\)",
    ):
        read_control_network(longer)


def test_unknown_enum_value_and_missing_required_field(tmp_path, rows):
    data = NET.read_bytes()
    at = POINTS_START + 4 + 2 + len(rows[0]["point_id"])  # behind the id: field 2 (type), 0x10 0x02 = Free
    assert data[at : at + 2] == b"\x10\x02"
    with pytest.raises(FileFormatError, match=f"{FIRST_ID}.*byte {at}: field 2 \\(type\\) = 9 is not a PointType"):
        read_control_network(_patched(tmp_path, data, at, b"\x10\x09"))
    assert data[65536] == 0x0A  # the header's networkId (field 1); as field 9 it is unknown, and 1 is missing
    with pytest.raises(FileFormatError, match="header message .*required field 1 \\(networkId\\) is missing"):
        read_control_network(_patched(tmp_path, data, 65536, b"\x4a"))


@pytest.mark.parametrize(
    "old, new, expected",
    [
        (b"Object = ProtoBuffer", b"Object = ProtoBuffed", "not an ISIS binary control network"),
        (b"Object = ProtoBuffer", b"Object = ControlNetwork", r"PVL \(text\) control network"),
        (b"Version          = 5", b"Version          = 2", "version '2': only version 5"),
        (b"HeaderBytes     = 85", b"HeaderBytez     = 85", "lacks ProtoBuffer > Core > HeaderBytes"),
        (b"PointsStartByte = 65621", b"PointsStartByte = 65622", "PointsStartByte 65622 is not"),
        (b"NumberOfPoints   = 449", b"NumberOfPoints   = 448", "NumberOfPoints = 448, the file holds 449"),
        (b"HeaderBytes     = 85", b"HeaderBytes     = x5", "'x5' is not an integer"),
    ],
)
def test_wrong_label(tmp_path, old, new, expected):
    path = tmp_path / "label.net"
    path.write_bytes(NET.read_bytes().replace(old, new, 1))
    with pytest.raises(FileFormatError, match=expected) as info:
        read_control_network(path)
    assert str(path) in str(info.value)


def test_not_a_file(tmp_path):
    with pytest.raises(FileFormatError, match="cannot read"):
        read_control_network(tmp_path / "missing.net")
