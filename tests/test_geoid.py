"""DEMs on the geoid: orthometric heights become ellipsoidal (h = H + N) through pyproj; SRTM tiles open directly."""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np
import pyproj
import pytest
from pyproj import CRS, Transformer

from gtsam_mig.geodesy.geoid import GeoidModel
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.plumbing.errors import InputError

GEOID_DIR = Path(__file__).parent / "data" / "geoid"
GRID = GEOID_DIR / "egm96_15.gtx"  # a crop: 38..45 N, 1 W..7 E (tests/data/geoid/make_crop.py)
SHARED_GRID = Path("/work/shared/data/geoid/egm96_15.gtx")
SHARED_TILE = Path("/work/shared/data/dem/N43E005.hgt.zip")
DSM = Path(__file__).parent / "data" / "pleiades" / "triplet" / "s2p_dsm.tif"
MARSEILLE = (5.4429, 43.2617)
pytestmark = pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")


@pytest.fixture
def grid_in_proj_data_dir():
    """The crop in PROJ's search path for one test (PROJ finds egm96_15.gtx as us_nga_egm96_15.tif's old name)."""
    before = pyproj.datadir.get_data_dir()
    pyproj.datadir.append_data_dir(str(GEOID_DIR))
    yield
    pyproj.datadir.set_data_dir(before)


def proj_finds_an_egm96_grid() -> bool:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        group = pyproj.transformer.TransformerGroup(CRS("EPSG:4326+5773"), CRS("EPSG:4979"), always_xy=True)
    return any("ballpark vertical" not in t.description.lower() for t in group.transformers)


def test_undulation_equals_ngas_published_egm96_value():
    """NGA's EGM96 test point (outintpt.dat of the EGM96 distribution): N = 50.066 m at 38.6254730 N, 359.9995 E.
    The 15' grid interpolated bilinearly agrees to a few cm in this smooth area."""
    n = GeoidModel.of("EPSG:5773", GRID).undulation(np.array([-0.0005]), np.array([38.625473]))
    assert abs(n[0] - 50.066) < 0.06


@pytest.mark.skipif(not SHARED_GRID.exists(), reason="the full EGM96 grid is not here")
def test_the_committed_crop_holds_the_full_grids_values():
    lon, lat = np.array([5.4429, -0.0005, 5.01, 6.99, 0.3]), np.array([43.2617, 38.625473, 44.3, 38.1, 44.9])
    full = GeoidModel.of("EPSG:5773", SHARED_GRID).undulation(lon, lat)
    assert np.allclose(GeoidModel.of("EPSG:5773", GRID).undulation(lon, lat), full, atol=1e-6)
    assert abs(full[0] - 49.348) < 1e-3  # the value the grid's SOURCE.txt states for Marseille


def write_geotiff(path, heights, transform, crs):
    rasterio = pytest.importorskip("rasterio")
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=heights.shape[1],
        height=heights.shape[0],
        count=1,
        dtype="float32",
        crs=rasterio.crs.CRS.from_wkt(CRS(crs).to_wkt()),
        transform=transform,
        nodata=np.nan,
    ) as dst:
        dst.write(heights.astype(np.float32), 1)


def test_a_geotiff_on_egm96_gives_orthometric_plus_the_undulation_pyproj_computes(tmp_path, grid_in_proj_data_dir):
    rasterio = pytest.importorskip("rasterio")
    rng = np.random.default_rng(3)
    orthometric = rng.uniform(50, 300, (12, 14))
    orthometric[3, 4] = np.nan  # a hole stays a hole
    transform = rasterio.transform.from_origin(5.40, 43.30, 0.004, 0.003)
    write_geotiff(tmp_path / "egm96.tif", orthometric, transform, "EPSG:4326+5773")
    lon = 5.40 + 0.004 * (np.arange(14) + 0.5)
    lat = 43.30 - 0.003 * (np.arange(12) + 0.5)
    lon, lat = np.meshgrid(lon, lat)
    # pyproj's own CRS-to-CRS operation (it finds the grid in its data directory), not DEM's route
    expected = Transformer.from_crs("EPSG:4326+5773", "EPSG:4979", always_xy=True).transform(lon, lat, orthometric)[2]
    assert np.nanmax(np.abs(expected - orthometric)) > 45  # the undulation is ~49 m here: not a no-op
    for geoid in (GRID, None):  # the grid given, or found in PROJ's data directory
        dem = DEM.open(tmp_path / "egm96.tif", sigma=1.0, geoid=geoid)
        assert np.allclose(dem.heights, expected, atol=1e-4, equal_nan=True) and np.isnan(dem.heights[3, 4])
        assert "EGM96" in dem.geoid and not dem.crs.is_vertical
        sampled = dem.height_at(np.column_stack([lon[5], lat[5]]))[1:-1]  # posts inside the grid's cells
        assert np.allclose(sampled, expected[5, 1:-1], atol=1e-4)


def test_ellipsoidal_heights_are_left_alone(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    heights = np.full((4, 4), 120.0)
    for crs in ("EPSG:4326", "EPSG:4979"):
        write_geotiff(tmp_path / "h.tif", heights, rasterio.transform.from_origin(5.40, 43.30, 0.004, 0.003), crs)
        dem = DEM.open(tmp_path / "h.tif", sigma=1.0, geoid=GRID)
        assert dem.geoid == "" and np.all(dem.heights == 120.0)


def write_hgt(folder: Path, heights: np.ndarray) -> Path:
    """An SRTM3 tile N43E005 as NASA writes it: 1201 x 1201 big-endian int16, row 0 at 44 N, posts on whole arc-seconds."""
    path = folder / "N43E005.hgt"
    heights.astype(">i2").tofile(path)
    with zipfile.ZipFile(folder / "N43E005.hgt.zip", "w", zipfile.ZIP_DEFLATED) as archive:
        archive.write(path, "N43E005.hgt")
    return path


def test_srtm_hgt_and_zipped_tiles_open_as_egm96_heights(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    rows, cols = np.mgrid[0:1201, 0:1201]
    heights = (rows * 7 + cols * 3) % 900 - 20  # every post distinct enough to catch a shift of one
    path = write_hgt(tmp_path, heights)
    bounds = (5.43, 43.25, 5.46, 43.27)
    lon, lat = 5 + np.array([520, 530, 541]) / 1200, 44 - np.array([880, 890, 899]) / 1200  # posts inside `bounds`
    n = GeoidModel.of("EPSG:5773", GRID).undulation(lon, lat)
    expected = heights[[880, 890, 899], [520, 530, 541]] + n
    opened = [DEM.open(p, sigma=5.0, bounds=bounds, geoid=GRID) for p in (path, tmp_path / "N43E005.hgt.zip")]
    for dem in opened:
        assert np.allclose(dem.height_at(np.column_stack([lon, lat])), expected, atol=1e-6)
        assert "EGM96" in dem.geoid
    assert np.array_equal(opened[0].heights, opened[1].heights)
    # the same tile as a GeoTIFF declaring EGM96 (pixel-is-area corners half a post out) reads the same
    step = 1 / 1200
    write_geotiff(
        tmp_path / "tile.tif",
        heights.astype(float),
        rasterio.transform.from_origin(5 - step / 2, 44 + step / 2, step, step),
        "EPSG:4326+5773",
    )
    tif = DEM.open(tmp_path / "tile.tif", sigma=5.0, bounds=bounds, geoid=GRID)
    assert np.allclose(tif.transform, opened[0].transform, rtol=0, atol=1e-12)
    assert np.allclose(tif.heights, opened[0].heights, atol=1e-4)


@pytest.mark.skipif(not SHARED_TILE.exists(), reason="the shared SRTM tile is not here")
def test_the_real_srtm_tile_over_the_triplet():
    pytest.importorskip("rasterio")
    srtm = DEM.open(SHARED_TILE, sigma=10.0, bounds=(5.43, 43.25, 5.46, 43.27), geoid=GRID)
    assert abs(srtm.height_at([MARSEILLE])[0] - 217.7) < 0.1  # H 168.4 m + N 49.35 m (the tile's SOURCE.txt)
    # against s2p's DSM (ellipsoidal): SRTM is coarse on this hillside, but the 49 m undulation is in, not out or doubled
    dsm = DEM.open(DSM, sigma=1.0)
    rows, cols = np.mgrid[0:320:8, 0:320:8]
    t = dsm.transform
    lon, lat = Transformer.from_crs(dsm.crs, "EPSG:4326", always_xy=True).transform(
        t[0] + t[1] * (cols.ravel() + 0.5), t[3] + t[5] * (rows.ravel() + 0.5)
    )
    lonlat = np.column_stack([lon, lat])
    d = dsm.height_at(lonlat)
    ok = np.isfinite(d)
    assert ok.sum() > 500 and abs(np.median(srtm.height_at(lonlat)[ok] - d[ok])) < 20


def test_no_grid_is_a_clear_error(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    write_geotiff(
        tmp_path / "egm96.tif",
        np.full((4, 4), 100.0),
        rasterio.transform.from_origin(5.40, 43.30, 0.004, 0.003),
        "EPSG:4326+5773",
    )
    if proj_finds_an_egm96_grid():
        pytest.skip("this PROJ installation has an EGM96 grid of its own")
    with pytest.raises(InputError, match=r"EGM96 height.*need a geoid grid.*us_nga_egm96_15\.tif.*--geoid"):
        DEM.open(tmp_path / "egm96.tif", sigma=1.0)
    with pytest.raises(InputError, match="does not exist"):
        DEM.open(tmp_path / "egm96.tif", sigma=1.0, geoid=tmp_path / "missing.gtx")
    (tmp_path / "bad.gtx").write_bytes(b"not a grid")
    with pytest.raises(InputError, match="cannot read the geoid grid"):
        DEM.open(tmp_path / "egm96.tif", sigma=1.0, geoid=tmp_path / "bad.gtx")
    write_geotiff(
        tmp_path / "north.tif",
        np.full((4, 4), 100.0),
        rasterio.transform.from_origin(5.40, 50.0, 0.004, 0.003),
        "EPSG:4326+5773",
    )
    with pytest.raises(InputError, match="does not cover lon 5.40"):
        DEM.open(tmp_path / "north.tif", sigma=1.0, geoid=GRID)  # the crop ends at 45 N


def test_an_undeclared_nodata_value_is_named_as_such():
    heights = np.full((3, 3), 100.0)
    heights[1, 2] = -3.4028235e38  # GDAL's float32 nodata, written without declaring it
    with pytest.raises(InputError, match=r"-3.40282e\+38 m at row 1, col 2\): an undeclared nodata value"):
        DEM(heights, np.array([698000.0, 1, 0, 4793000.0, 0, -1.0]), CRS.from_epsg(32631), sigma=1.0)


@pytest.mark.parametrize(
    "command",
    [["match", "a.tif", "--out", "t.csv"], ["bundle", "a.tif", "--ties", "t.csv"], ["landsat-filter", "cp.csv"]],
)
def test_every_command_with_dem_takes_geoid(command):
    from gtsam_mig.cli.main import _parser

    args = _parser().parse_args([*command, "--dem", "srtm.hgt", "--geoid", "egm96_15.gtx"])
    assert args.geoid == Path("egm96_15.gtx")


def test_files_that_declare_no_vertical_crs(tmp_path):
    """A Copernicus DEM tile (by its product name) holds EGM2008 heights; vertical_crs declares another file's."""
    rasterio = pytest.importorskip("rasterio")
    transform = rasterio.transform.from_origin(5.40, 43.30, 0.004, 0.003)
    write_geotiff(
        tmp_path / "Copernicus_DSM_COG_10_N43_00_E005_00_DEM.tif", np.full((4, 4), 100.0), transform, "EPSG:4326"
    )
    if not proj_finds_an_egm96_grid():  # no EGM2008 grid either: the refusal names it
        with pytest.raises(InputError, match=r"EGM2008 height.*need a geoid grid"):
            DEM.open(tmp_path / "Copernicus_DSM_COG_10_N43_00_E005_00_DEM.tif", sigma=1.0)
    write_geotiff(tmp_path / "plain.tif", np.full((4, 4), 100.0), transform, "EPSG:4326")
    assert DEM.open(tmp_path / "plain.tif", sigma=1.0).geoid == ""  # ellipsoidal unless told
    told = DEM.open(tmp_path / "plain.tif", sigma=1.0, vertical_crs="EPSG:5773", geoid=GRID)
    n = GeoidModel.of("EPSG:5773", GRID).undulation(np.array([5.402]), np.array([43.2985]))
    assert "EGM96" in told.geoid and told.heights[0, 0] == pytest.approx(100.0 + n[0], abs=1e-6)
    with pytest.raises(InputError, match="must be a vertical CRS"):
        DEM.open(tmp_path / "plain.tif", sigma=1.0, vertical_crs="EPSG:4326")
    write_geotiff(tmp_path / "declared.tif", np.full((4, 4), 100.0), transform, "EPSG:4326+5773")
    with pytest.raises(InputError, match="declares its vertical CRS"):
        DEM.open(tmp_path / "declared.tif", sigma=1.0, vertical_crs="EPSG:3855", geoid=GRID)
