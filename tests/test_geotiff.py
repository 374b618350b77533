"""GeoTIFF RPCs through GDAL: pixel convention against DIMAP and GDAL, windows, RPC writers, bias folding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

rasterio = pytest.importorskip("rasterio")

from gtsam_mig.io import datasets  # noqa: E402
from gtsam_mig.io.geotiff import open_geotiff  # noqa: E402
from gtsam_mig.io.rpc_writer import same_coefficients, write_rpc_text, write_rpc_vrt  # noqa: E402
from gtsam_mig.plumbing.errors import FileFormatError  # noqa: E402
from gtsam_mig.sensors.rpc_error import BiasedRPCModel, fold_parameters  # noqa: E402
from gtsam_mig.sensors.rpc_readers import read_rpc  # noqa: E402

DATA = Path(__file__).parent / "data" / "pleiades"
pytestmark = pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
#: Window origins of the crops (tests/data/pleiades/SOURCE.md).
TRIPLET_WINDOWS = {1: (338, 378), 2: (338, 338), 3: (333, 288)}


@pytest.mark.parametrize("k", [1, 2, 3])
def test_geotiff_rpc_is_the_dimap_rpc_shifted_to_zero_based(k):
    """The crop's tags = DIMAP (1-based) - 1 - window origin: the same ground lands on the same pixel."""
    crop = open_geotiff(DATA / "triplet" / f"img_0{k}.tif")
    dimap = read_rpc(datasets.data_path(datasets.PLEIADES_TRIPLET[k - 1])).model  # read_rpc shifts DIMAP by -1
    col0, row0 = TRIPLET_WINDOWS[k]
    assert crop.rpc.coefficients.samp_offset == dimap.coefficients.samp_offset - col0
    assert crop.rpc.coefficients.line_offset == dimap.coefficients.line_offset - row0
    raw = Path(datasets.data_path(datasets.PLEIADES_TRIPLET[k - 1])).read_text()
    assert f"<LINE_OFF>{dimap.coefficients.line_offset + 1}</LINE_OFF>" in raw  # the file itself is 1-based
    ground = np.array([[5.4429, 43.2617, 200.0], [5.4420, 43.2625, 150.0]])
    assert np.allclose(crop.rpc.ground_to_image(ground) + [col0, row0], dimap.ground_to_image(ground), atol=1e-9)


def test_gdal_puts_pixel_centres_half_a_pixel_from_ours():
    """GDAL's RPC transformer (corner-based pixel space) = our 0-based pixel-centre coordinates + 0.5."""
    from rasterio.transform import RPCTransformer

    path = DATA / "triplet" / "img_02.tif"
    image = open_geotiff(path)
    with rasterio.open(path) as dataset, RPCTransformer(dataset.rpcs) as gdal:
        lon, lat, h = np.array([5.4425, 5.4431]), np.array([43.2615, 43.2620]), np.array([180.0, 220.0])
        rows, cols = gdal.rowcol(lon, lat, zs=h, op=lambda v: v)
    ours = image.rpc.ground_to_image(np.column_stack([lon, lat, h]))
    assert np.allclose(np.column_stack([cols, rows]), ours + 0.5, atol=1e-6)


def test_windows_read_only_what_is_asked():
    image = open_geotiff(DATA / "pair" / "img_01.tif")
    with rasterio.open(image.path) as dataset:
        whole = dataset.read(1)
    assert image.size == (320, 320) and image.dtype == "uint16"
    assert np.array_equal(image.read_window(10, 20, 30, 5), whole[20:25, 10:40])
    assert np.array_equal(image.read_window(-5, 310, 20, 20), whole[310:, :15])  # clipped at the edges


def test_image_without_rpc_is_refused(tmp_path):
    path = tmp_path / "plain.tif"
    with rasterio.open(path, "w", driver="GTiff", width=8, height=8, count=1, dtype="uint8") as dst:
        dst.write(np.zeros((8, 8), np.uint8), 1)
    with pytest.raises(FileFormatError, match="no RPC"):
        open_geotiff(path)
    with pytest.raises(FileFormatError, match="GDAL cannot read"):
        open_geotiff(tmp_path / "missing.tif")


def test_written_rpcs_are_read_back_by_read_rpc_and_gdal(tmp_path):
    image = open_geotiff(DATA / "triplet" / "img_01.tif")
    c = image.rpc.coefficients
    text = write_rpc_text(tmp_path / "adjusted_rpc.txt", c)
    vrt = write_rpc_vrt(tmp_path / "adjusted.vrt", c, image.path, image.size, image.dtype)
    assert same_coefficients(read_rpc(text).model.coefficients, c)
    assert same_coefficients(read_rpc(vrt).model.coefficients, c)
    assert read_rpc(text).model.coefficients.err_bias is None  # -1 stays "unknown"
    with rasterio.open(vrt) as dataset:  # GDAL sees the VRT's RPC and the original pixels
        assert dataset.rpcs.line_off == c.line_offset and dataset.rpcs.samp_num_coeff == list(c.samp_num)
        assert np.array_equal(dataset.read(1, window=((0, 3), (0, 4))), image.read_window(0, 0, 4, 3))
    # GDAL reads `<name>_rpc.txt` as the RPC of `<name>.tif`
    with rasterio.open(tmp_path / "adjusted.tif", "w", driver="GTiff", width=4, height=4, count=1, dtype="uint8") as dst:
        dst.write(np.zeros((4, 4), np.uint8), 1)
    with rasterio.open(tmp_path / "adjusted.tif") as dataset:
        assert dataset.rpcs.samp_off == c.samp_offset and dataset.rpcs.height_scale == c.height_scale


def _biased(affine: bool, parameters) -> BiasedRPCModel:
    rpc = open_geotiff(DATA / "triplet" / "img_01.tif").rpc
    return BiasedRPCModel(rpc, affine=affine, assumed_bias_m=4.0, assumed_rand_m=0.3, parameters=parameters)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("affine, parameters, exact", [
    (False, [0.62, -0.21], True),
    (True, [0.62, -0.21, 0.4, 0.0, 0.0, -0.3], True),
    (True, [0.62, -0.21, 0.0, 0.2, -0.1, 0.0], False),
])
def test_folding_the_bias_into_the_rpc(affine, parameters, exact):
    from gtsam_mig.sensors.rpc import RPCModel

    model = _biased(affine, parameters)
    folded = fold_parameters(model)
    assert folded.exact == exact
    rng = np.random.default_rng(1)
    c = model.rpc.coefficients
    ground = np.column_stack([c.lon_offset + rng.uniform(-0.9, 0.9, 50) * c.lon_scale,
                              c.lat_offset + rng.uniform(-0.9, 0.9, 50) * c.lat_scale,
                              c.height_offset + rng.uniform(-0.9, 0.9, 50) * c.height_scale])
    difference = RPCModel(folded.coefficients).ground_to_image(ground) - model.ground_to_image(ground)
    if exact:
        assert np.abs(difference).max() < 1e-6 and folded.max_error == 0.0
    else:  # refitted: the cross term is not an RPC00B ratio, and the report says how far off the fit is
        assert "refitted" in folded.note and 0 < folded.max_error < 0.05
        assert np.abs(difference).max() < 5 * folded.max_error



def _with_tag(tmp_path, **changes) -> Path:
    """The pair's img_01 crop with its RPC tags (binary doubles in the TIFF) changed through GDAL."""
    import shutil

    path = tmp_path / "tagged.tif"
    shutil.copy(DATA / "pair" / "img_01.tif", path)
    path.chmod(0o644)
    with rasterio.open(path, "r+") as dataset:
        dataset.update_tags(ns="RPC", **changes)
    return path


def _with_sidecar(tmp_path, **changes) -> Path:
    """A plain TIFF whose RPC is an ``_rpc.txt`` sidecar (text, which GDAL reads) of the crop's tags, changed."""
    with rasterio.open(DATA / "pair" / "img_01.tif") as dataset:
        tags = dataset.tags(ns="RPC") | changes
    lines = []
    for key, value in tags.items():
        lines += [f"{key}_{k + 1}: {v}" for k, v in enumerate(value.split())] if "COEFF" in key else [f"{key}: {value}"]
    path = tmp_path / "sidecar.tif"
    with rasterio.open(path, "w", driver="GTiff", width=8, height=8, count=1, dtype="uint8") as dst:
        dst.write(np.zeros((8, 8), np.uint8), 1)
    (tmp_path / "sidecar_rpc.txt").write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("where, changes, message", [
    (_with_sidecar, {"LAT_OFF": "abc"}, r"LAT_OFF is not numeric: 'abc'"),  # GDAL's parser reads it as 0
    (_with_sidecar, {"ERR_BIAS": "n/a"}, r"ERR_BIAS is not a number"),
    (_with_tag, {"LAT_OFF": "95"}, r"lat_offset 95.0 is outside \[-90, 90\]"),
    (_with_tag, {"LONG_OFF": "-181"}, r"lon_offset -181.0 is outside \[-180, 180\]"),
    (_with_tag, {"LINE_NUM_COEFF": "1 " * 19}, r"LINE_NUM_COEFF is all zeros: GDAL writes zeros"),  # GDAL: 20 zeros
])
def test_every_rpc_tag_is_validated(tmp_path, where, changes, message):
    path = where(tmp_path, **changes)
    with pytest.raises(FileFormatError, match=message) as info:
        open_geotiff(path)
    assert path.name in str(info.value)


def test_tags_read_as_text_give_gdals_numbers(tmp_path):
    for path in (_with_tag(tmp_path), _with_sidecar(tmp_path, SAMP_SCALE="512 pixels")):  # units after the number
        with rasterio.open(path) as dataset:
            gdal = dataset.rpcs
        c = open_geotiff(path).rpc.coefficients
        assert (c.lat_offset, c.lon_offset, c.samp_scale, c.height_offset) == (gdal.lat_off, gdal.long_off, gdal.samp_scale, gdal.height_off)
        assert np.array_equal(c.samp_num, gdal.samp_num_coeff) and np.array_equal(c.line_den, gdal.line_den_coeff)
