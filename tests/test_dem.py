"""DEM geopositioning: ray-surface intersection, its covariance (closed form, Monte Carlo), CRS handling, holes."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from pyproj import CRS, Transformer

from gtsam_mig.estimation.dem_location import locate_on_dem
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.geometry.dem_height import DemHeightModel
from gtsam_mig.geometry.observations import rpc_observation
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import GeometryError, InputError, OutsideImageError
from gtsam_mig.sensors.rpc_error import BiasedRPCModel
from gtsam_mig.sensors.rpc_readers import read_rpc

DATA = Path(__file__).parent / "data" / "pleiades" / "triplet"
pytestmark = [pytest.mark.filterwarnings("ignore::PendingDeprecationWarning"),  # rasterio's own window arithmetic
              pytest.mark.filterwarnings("ignore:Dataset has no geotransform")]
UTM = CRS.from_epsg(32631)
CENTRE_UTM = (698269.3, 4792770.3)  # the s2p DSM's centre


@pytest.fixture(scope="module")
def model():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return BiasedRPCModel(read_rpc(datasets.data_path(datasets.PLEIADES_TRIPLET[1])).model, assumed_bias_m=4.0, assumed_rand_m=0.3)


def plane_dem(slope=(0.3, -0.2), height=200.0, crs=UTM, sigma=1.0, posts=81, spacing=2.0, horizontal_sigma=0.0, offset_sigma=0.0) -> DEM:
    """A plane h = height + s_e (x - x0) + s_n (y - y0) in UTM metres, sampled on a grid in `crs`."""
    x0, y0 = CENTRE_UTM
    half = posts * spacing / 2
    to_utm = Transformer.from_crs(crs, UTM, always_xy=True)
    if CRS.from_user_input(crs).is_geographic:
        lon0, lat0 = Transformer.from_crs(UTM, crs, always_xy=True).transform(x0, y0)
        step = spacing / 111_000.0
        transform = np.array([lon0 - posts / 2 * step, step, 0.0, lat0 + posts / 2 * step, 0.0, -step])
    else:
        transform = np.array([x0 - half, spacing, 0.0, y0 + half, 0.0, -spacing])
    cols, rows = np.meshgrid(np.arange(posts) + 0.5, np.arange(posts) + 0.5)
    gx, gy = transform[0] + transform[1] * cols, transform[3] + transform[5] * rows
    x, y = to_utm.transform(gx, gy)
    return DEM(height + slope[0] * (np.asarray(x) - x0) + slope[1] * (np.asarray(y) - y0), transform, crs, sigma,
               horizontal_sigma=horizontal_sigma, offset_sigma=offset_sigma)


def pixel_at_centre(model, height=200.0):
    lon, lat = Transformer.from_crs(UTM, CRS.from_epsg(4326), always_xy=True).transform(*CENTRE_UTM)
    return model.rpc.ground_to_image(np.array([lon, lat, height]))


def test_bilinear_heights_reproduce_a_plane():
    dem = plane_dem()
    to_lonlat = Transformer.from_crs(UTM, CRS.from_epsg(4326), always_xy=True)
    x = CENTRE_UTM[0] + np.array([-30.3, 12.7, 55.1])
    y = CENTRE_UTM[1] + np.array([10.1, -40.2, 3.3])
    lon, lat = to_lonlat.transform(x, y)
    expected = 200.0 + 0.3 * (x - CENTRE_UTM[0]) - 0.2 * (y - CENTRE_UTM[1])
    assert np.allclose(dem.height_at(np.column_stack([lon, lat])), expected, atol=1e-6)
    assert np.isnan(dem.height_at([[lon[0] + 0.01, lat[0]]]))[0]  # off the grid


def test_intersection_lies_on_the_ray_and_on_the_surface(model):
    dem = plane_dem()
    pixel = pixel_at_centre(model) + [7.0, -5.0]
    located = locate_on_dem(rpc_observation(model, pixel, 0.3), dem)
    assert np.allclose(model.ground_to_image(located.point_geodetic), pixel, atol=1e-4)
    assert abs(located.point_geodetic[2] - dem.height_at(located.point_geodetic[None, :2])[0]) < 1e-3
    # the slope in ENU: the UTM grid is rotated (meridian convergence, ~1.7 deg here) and scaled
    frame = LocalFrame.at(located.point_geodetic, GEODETIC)
    grid_per_enu = frame.jacobian_to_crs(np.zeros(3), CRS.from_user_input("EPSG:32631").to_3d())[:2, :2]
    assert located.crossings == 1 and np.allclose(located.dem_gradient, np.array([0.3, -0.2]) @ grid_per_enu, atol=1e-4)


def test_flat_exact_dem_gives_the_known_height_covariance(model):
    """sigma_d -> 0 on flat ground: C_X's horizontal block is mono's (B_h' W B_h)^-1."""
    dem = plane_dem(slope=(0.0, 0.0), sigma=1e-4)
    observation = rpc_observation(model, pixel_at_centre(model), 0.3)
    located = locate_on_dem(observation, dem)
    mono = locate_at_height(observation, located.point_geodetic[2])
    assert np.allclose(located.covariance_enu[:2, :2], mono.covariance_horizontal, rtol=1e-6)
    assert abs(located.covariance_enu[2, 2] - 1e-8) < 1e-10 and np.isclose(located.ce90, mono.ce90, rtol=1e-5)


def test_covariance_matches_monte_carlo_on_a_slope(model):
    """Pixel errors ~ N(0, C_m + C_p), a DEM offset ~ N(0, sigma_d^2) and a horizontal DEM shift ~ N(0, sigma_xy^2 I):
    the located points scatter as C_X."""
    sigma_d, sigma_xy, slope = 1.5, 2.0, np.array([0.4, 0.25])
    dem = plane_dem(slope=tuple(slope), sigma=sigma_d, horizontal_sigma=sigma_xy)
    pixel = pixel_at_centre(model)
    observation = rpc_observation(model, pixel, 0.3)
    predicted = locate_on_dem(observation, dem)
    frame = LocalFrame.at(predicted.point_geodetic, GEODETIC)
    rng = np.random.default_rng(7)
    image_cov = observation.measurement_covariance + model.parameter_covariance
    errors = []
    for _ in range(100):
        # a plane moved by d horizontally is the plane lowered by slope . d
        shift = rng.normal(0, sigma_d) - slope @ rng.normal(0, sigma_xy, 2)
        shifted = DEM(dem.heights + shift, dem.transform, dem.crs, sigma_d)
        noisy = rpc_observation(model, pixel + rng.multivariate_normal(np.zeros(2), image_cov), 0.3)
        errors.append(frame.from_crs(locate_on_dem(noisy, shifted).point_geodetic, GEODETIC))
    errors = np.array(errors)
    whitened = np.einsum("ni,ij,nj->n", errors, np.linalg.inv(predicted.covariance_enu), errors)
    assert 2.4 < whitened.mean() < 3.6  # chi-square with 3 dof; its mean's sd here is 0.25
    assert np.allclose(np.var(errors, axis=0), np.diag(predicted.covariance_enu), rtol=0.3)
    assert predicted.covariance_enu[2, 2] > sigma_d**2  # the slope carries horizontal error into height
    flat_registration = locate_on_dem(observation, plane_dem(slope=tuple(slope), sigma=sigma_d))
    assert predicted.covariance_enu[2, 2] > flat_registration.covariance_enu[2, 2]


def test_a_geographic_dem_gives_the_same_point_as_a_projected_one(model):
    pixel = pixel_at_centre(model) + [3.0, 4.0]
    observation = rpc_observation(model, pixel, 0.3)
    in_utm = locate_on_dem(observation, plane_dem())
    in_degrees = locate_on_dem(observation, plane_dem(crs=CRS.from_epsg(4326)))
    frame = LocalFrame.at(in_utm.point_geodetic, GEODETIC)
    assert np.linalg.norm(frame.from_crs(in_degrees.point_geodetic, GEODETIC)) < 0.01
    assert np.allclose(in_degrees.covariance_enu, in_utm.covariance_enu, rtol=0.01)


def test_occlusion_returns_the_first_crossing_from_the_sensor(model):
    """A wall between the sensor and the ground: the ray crosses the surface three times; the first is kept."""
    dem = plane_dem(slope=(0.0, 0.0))
    pixel = pixel_at_centre(model)
    ground = locate_on_dem(rpc_observation(model, pixel, 0.3), dem)
    heights = dem.heights.copy()
    col, row = (np.array(dem._grid_xy(ground.point_geodetic[None, :2])).ravel() + 0.5).astype(int)
    heights[row - 3:row + 4, col - 3:col + 4] = 215.0  # a 15 m block on the point
    blocked = locate_on_dem(rpc_observation(model, pixel, 0.3), DEM(heights, dem.transform, dem.crs, 1.0))
    assert abs(blocked.point_geodetic[2] - 215.0) < 1e-3 and blocked.crossings >= 1


def test_real_dsm_intersections_and_holes(model):
    pytest.importorskip("rasterio")
    from gtsam_mig.io.geotiff import open_geotiff

    image = open_geotiff(DATA / "img_02.tif")
    dsm = DEM.open(DATA / "s2p_dsm.tif", sigma=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        biased = BiasedRPCModel(image.rpc, assumed_bias_m=4.0, assumed_rand_m=0.3)
    found = holes = 0
    for col in range(65, 260, 30):
        for row in range(65, 260, 30):
            try:
                located = locate_on_dem(rpc_observation(biased, [col, row], 0.3), dsm)
            except GeometryError as exc:
                assert "hole" in str(exc)
                holes += 1
                continue
            found += 1
            assert abs(located.point_geodetic[2] - dsm.height_at(located.point_geodetic[None, :2])[0]) < 1e-3
            assert np.allclose(biased.ground_to_image(located.point_geodetic), [col, row], atol=1e-4)
            assert located.le90 > 1.6 * 1.0  # at least the DSM's own sigma
    assert found > 25 and holes > 2  # 18% of this DSM piece is NaN
    with pytest.raises(OutsideImageError, match="does not pass over the DEM"):
        locate_on_dem(rpc_observation(biased, [0.0, 0.0], 0.3), dsm)  # the crop's corner is beyond the DSM piece


def test_dem_files_refused_clearly(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    with pytest.raises(InputError, match="no CRS"):
        path = tmp_path / "nocrs.tif"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with rasterio.open(path, "w", driver="GTiff", width=4, height=4, count=1, dtype="float32") as dst:
                dst.write(np.zeros((4, 4), np.float32), 1)
        DEM.open(path, sigma=1.0)
    with pytest.raises(InputError, match="does not cover"):
        DEM.open(DATA / "s2p_dsm.tif", sigma=1.0, bounds=(5.0, 43.0, 5.01, 43.01))
    part = DEM.open(DATA / "s2p_dsm.tif", sigma=1.0, bounds=(5.4425, 43.2615, 5.4430, 43.2620))
    assert part.heights.shape[0] < 320 and part.heights.shape[1] < 320  # only the window is read
    with pytest.raises(InputError, match="vertical datum"):
        plane_dem(crs=CRS.from_user_input("EPSG:32631+5773"))
    with pytest.raises(InputError, match="sigma"):
        DEM(np.zeros((3, 3)), np.array([0, 1, 0, 0, 0, -1.0]), UTM, sigma=0.0)
    with pytest.raises(InputError, match="no valid height"):
        DEM(np.full((3, 3), np.nan), np.array([0, 1, 0, 0, 0, -1.0]), UTM, sigma=1.0)


def test_dem_height_model_partials_are_its_derivatives():
    """Ground and shift partials of the DEM height measurement against numerical derivatives (inside one cell)."""
    from gtsam.utils.numerical_derivative import numericalDerivative11

    dem = plane_dem(slope=(0.3, -0.2), sigma=1.0, horizontal_sigma=2.0, offset_sigma=0.5)
    model = DemHeightModel(dem)
    lon, lat = Transformer.from_crs(UTM, CRS.from_epsg(4326), always_xy=True).transform(CENTRE_UTM[0] + 0.3, CENTRE_UTM[1] + 0.4)
    ground = np.array([lon, lat, 203.0])
    shift = np.array([0.2, -0.1, 0.3])
    projection = model.project(ground[None, :], shift)
    b = numericalDerivative11(lambda x: model.project(x[None, :], shift).image[0], ground, 1e-8)
    a = numericalDerivative11(lambda p: model.project(ground[None, :], p).image[0], shift, 1e-4)
    assert np.allclose(projection.ground_partials[0], b, rtol=1e-5, atol=1e-4)
    assert np.allclose(projection.sensor_partials[0], a, rtol=1e-5, atol=1e-7)
    assert projection.image[0, 1] == 0 and np.all(projection.ground_partials[0, 1] == 0)  # the unused row
    # the residual: height above the shifted plane
    expected = 203.0 - (200.0 + 0.3 * (0.3 - 0.2) - 0.2 * (0.4 + 0.1)) - 0.3
    assert abs(projection.image[0, 0] - expected) < 2e-3  # UTM grid vs ENU shift: ~1.7 deg rotation, mm here
    assert np.allclose(model.parameter_covariance, np.diag([4.0, 4.0, 0.25]))
    assert DemHeightModel(plane_dem()).n_parameters == 0  # exact registration: nothing to adjust
    with pytest.raises(OutsideImageError, match="off the DEM"):
        model.project(np.array([[lon + 0.01, lat, 200.0]]))  # ~800 m: beyond the grid and its padding


SHARED_TRIPLET = Path("/work/shared/data/images/pleiades_triplet")


def _crossings_next_to_holes(folder: Path, offset: tuple[float, float]):
    """img_01 pixels whose ray stays above valid surface for 10-26 m of height, then crosses a valid
    cell on the near side of a hole (issue 19): located on that cell, the first crossing from the top."""
    pytest.importorskip("rasterio")
    from gtsam_mig.estimation.dem_location import _ray_point
    from gtsam_mig.io.geotiff import open_geotiff

    dsm = DEM.open(folder / "s2p_dsm.tif", sigma=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        biased = BiasedRPCModel(open_geotiff(folder / "img_01.tif").rpc, assumed_bias_m=4.0, assumed_rand_m=0.3)
    pixels = [(510, 860), (638.6, 560), (831.4, 260), (220.2, 654.0)]
    located = 0
    for pixel in np.array(pixels) - offset:
        if not (0 <= pixel[0] < 320 or folder == SHARED_TRIPLET) or not (0 <= pixel[1] < 320 or folder == SHARED_TRIPLET):
            continue  # outside the crop
        found = locate_on_dem(rpc_observation(biased, pixel, 0.3), dsm)
        h = found.point_geodetic[2]
        assert abs(h - dsm.height_at(found.point_geodetic[None, :2])[0]) < 1e-3  # on a valid cell
        assert np.allclose(biased.ground_to_image(found.point_geodetic), pixel, atol=1e-4)
        # the ray sampled every 10 cm from the grid's top down to the point is never below a valid surface
        heights = np.arange(dsm.height_range()[1] + 1.0, h + 0.005, -0.1)
        ray = np.array([_ray_point(biased, pixel, z, dsm) for z in heights])
        gap = heights - dsm.height_at(ray[:, :2])
        assert np.all(gap[np.isfinite(gap)] > -1e-3)
        beyond = np.array([_ray_point(biased, pixel, z, dsm) for z in h - np.arange(0.05, 2.0, 0.05)])
        assert np.isnan(dsm.height_at(beyond[:, :2])).any()  # the hole the sweep's next sample fell in
        assert found.crossings >= 1
        located += 1
    return located


def test_a_crossing_next_to_a_hole_is_bracketed_on_the_crop():
    assert _crossings_next_to_holes(DATA, (338, 378)) == 1  # (638.6, 560): the one inside the crops


@pytest.mark.skipif(not SHARED_TRIPLET.exists(), reason="the full triplet is not here")
def test_crossings_next_to_holes_on_the_full_triplet_dsm():
    assert _crossings_next_to_holes(SHARED_TRIPLET, (0, 0)) == 4


def test_height_variance_is_the_variance_of_the_shifted_surface():
    """s^2 - sigma_d^2 - sigma_z^2 is the variance of D at a place when the grid is shifted by (dE, dN) ~ N(0, sigma_xy^2 I):
    on a plane the four shifts +-sqrt(2) sigma_xy along E and N have that covariance exactly (kills sigma_xy for sigma_xy^2)."""
    sigma_xy = 3.0
    dem = plane_dem(slope=(0.3, -0.2), sigma=1.5, horizontal_sigma=sigma_xy, offset_sigma=0.7)
    lon, lat = Transformer.from_crs(UTM, CRS.from_epsg(4326), always_xy=True).transform(*CENTRE_UTM)
    frame = LocalFrame.at(np.array([lon, lat, 200.0]), GEODETIC)
    shifts = np.sqrt(2.0) * sigma_xy * np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    heights = dem.height_at(frame.to_crs(shifts, GEODETIC)[:, :2])  # D(p + d): the grid moved by -d
    registration = np.mean((heights - np.mean(heights)) ** 2)
    gradient = dem.gradient_enu(frame, np.zeros(3))
    assert registration > 1.0  # 0.13 |grad|^2 x 9 m^2: not negligible
    assert dem.height_variance(gradient)[0] == pytest.approx(1.5**2 + 0.7**2 + registration, rel=1e-6)
