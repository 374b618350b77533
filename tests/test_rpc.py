"""RPC00B: every reader on real files, the files' own corners, partials, and the RPC error model."""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from gtsam_mig.geometry.observations import rpc_observation
from gtsam_mig.io import datasets
from gtsam_mig.plumbing import compiled
from gtsam_mig.plumbing.errors import (
    ConvergenceError,
    DegenerateGeometryError,
    FileFormatError,
    OutsideImageError,
    UnknownAccuracyError,
)
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.rpc import RPCCoefficients, RPCModel, RPCValidityWarning
from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning, BiasedRPCModel
from gtsam_mig.sensors.rpc_readers import read_rpc

DATA = Path(__file__).parent / "data" / "rpc"
FILES = {
    "rpc_IKONOS.txt": "rpc_text", "rpc_PLANET_L1A.txt": "rpc_text", "rpc_PLANET_L1B.txt": "rpc_text",
    "20191015_073816_ssc1d3_0011_basic_l1a_panchromatic_dn_RPC.TXT": "rpc_text",
    "rpc_PLEIADES.xml": "dimap", "rpc_SPOT6.xml": "dimap", "rpc_WV2.xml": "digitalglobe_isd",
    "rpc_unsupported.xml": "gdal_vrt", "JAX_068_001_RGB.json": "json", "enmap_l1b_metadata.xml.xz": "enmap",
}


@pytest.mark.parametrize("name, kind", FILES.items())
def test_every_format_reads_and_round_trips(name, kind):
    rpc = read_rpc(DATA / name)
    assert rpc.format == kind
    model = rpc.model
    c = model.coefficients
    centre = np.array([c.samp_offset, c.line_offset])
    ground = model.image_to_ground(centre + [10.3, -7.9], c.height_offset + 0.3 * c.height_scale)
    np.testing.assert_allclose(model.ground_to_image(ground), centre + [10.3, -7.9], atol=1e-6)


@pytest.mark.parametrize("path", [datasets.data_path(f) for f in datasets.WORLDVIEW1_FILES] + [DATA / "rpc_WV2.xml"], ids=lambda p: p.name)
def test_digitalglobe_corners(path):
    """The IMD corner coordinates land on the image corners: normalisation and term order hold."""
    rpc = read_rpc(path)
    image, ground = rpc.corners
    np.testing.assert_allclose(rpc.model.ground_to_image(ground), image, atol=0.15)


def test_enmap_corners():
    """EnMAP's scene corners (no heights given: at the RPC's mean height) land on the corner pixels
    of the VNIR band to about a pixel of 30 m; a SWIR band sits 20 lines away (another detector)."""
    vnir = read_rpc(DATA / "enmap_l1b_metadata.xml.xz", band=1)
    image, ground = vnir.corners
    np.testing.assert_allclose(vnir.model.ground_to_image(ground), image, atol=1.5)
    swir = read_rpc(DATA / "enmap_l1b_metadata.xml.xz", band=200)
    assert np.mean(swir.model.ground_to_image(ground)[:, 1] - image[:, 1]) == pytest.approx(-20.0, abs=1.5)
    with pytest.raises(FileFormatError, match="band 999"):
        read_rpc(DATA / "enmap_l1b_metadata.xml.xz", band=999)


def _dimap_direct(path: Path, col: float, row: float, height: float) -> np.ndarray:
    """Airbus' own image-to-ground polynomial (the Direct_Model), 1-based pixels."""
    root = ET.parse(path).getroot()
    direct = root.find(".//Direct_Model")
    v = root.find(".//RFM_Validity")
    get = lambda t: float(v.findtext(t))  # noqa: E731
    x = (col - get("SAMP_OFF")) / get("SAMP_SCALE")
    y = (row - get("LINE_OFF")) / get("LINE_SCALE")
    h = (height - get("HEIGHT_OFF")) / get("HEIGHT_SCALE")
    from gtsam_mig.sensors.rpc import _terms

    terms = _terms(np.array([x]), np.array([y]), np.array([h]))[:, 0]
    coef = lambda n: np.array([float(direct.findtext(f"{n}_{k}")) for k in range(1, 21)])  # noqa: E731
    lon = coef("SAMP_NUM_COEFF") @ terms / (coef("SAMP_DEN_COEFF") @ terms) * get("LONG_SCALE") + get("LONG_OFF")
    lat = coef("LINE_NUM_COEFF") @ terms / (coef("LINE_DEN_COEFF") @ terms) * get("LAT_SCALE") + get("LAT_OFF")
    return np.array([lon, lat])


@pytest.mark.parametrize("path", [DATA / "rpc_PLEIADES.xml"] + [datasets.data_path(f) for f in datasets.PLEIADES_TRIPLET], ids=lambda p: p.parent.name + p.name)
def test_dimap_inverse_agrees_with_its_direct_model(path):
    """Our zero-based reading of the Inverse_Model inverts Airbus' 1-based Direct_Model."""
    model = read_rpc(path).model
    c = model.coefficients
    for dx, dy, dh in ((0, 0, 0), (300, -200, 40), (-250, 400, -50)):
        col0, row0 = c.samp_offset + dx, c.line_offset + dy
        lonlat = _dimap_direct(path, col0 + 1.0, row0 + 1.0, c.height_offset + dh)
        back = model.ground_to_image([lonlat[0], lonlat[1], c.height_offset + dh])
        np.testing.assert_allclose(back, [col0, row0], atol=0.05)


def test_pleiades_triplet_sees_the_config_centre():
    """The s2p configs' ground-box centre (43.2617 N 5.4429 E) lands near pixel (510, 500) in all
    three at Marseille's terrain height (~100 m; the stereo base moves it ~0.2 px per metre)."""
    for f in datasets.PLEIADES_TRIPLET:
        model = read_rpc(datasets.data_path(f)).model
        np.testing.assert_allclose(model.ground_to_image([5.4429, 43.2617, 100.0]), [510, 500], atol=40)


def test_planet_l1b_is_l1a_rescaled():
    """Same polynomials, other image offsets and scales: L1B = (L1A - off_A) scale_B / scale_A + off_B."""
    a, b = read_rpc(DATA / "rpc_PLANET_L1A.txt").model, read_rpc(DATA / "rpc_PLANET_L1B.txt").model
    ca, cb = a.coefficients, b.coefficients
    ground = [[151.7593, -32.85, 31.0], [151.77, -32.84, 300.0]]
    off_a, off_b = np.array([ca.samp_offset, ca.line_offset]), np.array([cb.samp_offset, cb.line_offset])
    ratio = np.array([cb.samp_scale / ca.samp_scale, cb.line_scale / ca.line_scale])
    np.testing.assert_allclose(b.ground_to_image(ground), (a.ground_to_image(ground) - off_a) * ratio + off_b, atol=1e-9)


def test_analytic_partials_match_numerical_derivatives():
    model = read_rpc(DATA / "rpc_IKONOS.txt").model
    c = model.coefficients
    point = np.array([c.lon_offset + 0.01, c.lat_offset - 0.02, c.height_offset + 30.0])
    numeric = numericalDerivative11(lambda x: model.ground_to_image(x), point, 1e-6)
    np.testing.assert_allclose(model.project(point[None, :]).ground_partials[0], numeric, rtol=1e-6, atol=1e-6)


def _random_rpc(seed: int = 5) -> RPCCoefficients:
    """All 20 terms non-zero (real files leave some, e.g. H^3, at zero, which would hide a wrong
    derivative of them); denominators 1 + small terms stay far from zero over the box."""
    rng = np.random.default_rng(seed)
    den = lambda: np.concatenate([[1.0], rng.normal(0, 0.02, 19)])  # noqa: E731
    return RPCCoefficients(rng.normal(0, 1, 20), den(), rng.normal(0, 1, 20), den(), 5000.0, 5000.0, 6000.0, 6000.0,
                           36.0, 0.05, -117.5, 0.06, 1700.0, 500.0)


@pytest.mark.parametrize("name", ["random", "rpc_IKONOS.txt", "rpc_WV2.xml", "rpc_PLEIADES.xml"])
def test_analytic_partials_over_the_whole_validity_box(name):
    """Every one of the 20 terms' derivatives matters somewhere: a wrong third-order term hides at
    the box centre (where the cubes vanish) and is 40x over tolerance at a corner. Central
    differences on a 5 x 5 x 5 grid of the box (|L|, |P|, |H| <= 1.1, corners included)."""
    c = _random_rpc() if name == "random" else read_rpc(DATA / name).model.coefficients
    model = RPCModel(c, validity="ignore")
    axis = np.linspace(-1.1, 1.1, 5)
    normal = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    offset, scale = np.array([c.lon_offset, c.lat_offset, c.height_offset]), np.array([c.lon_scale, c.lat_scale, c.height_scale])
    ground = offset + normal * scale
    analytic = model.project(ground).ground_partials
    step = 1e-4 * scale  # in normalised units 1e-4: the cubic's truncation error ~1e-9 of the partial
    numeric = np.stack([(model.ground_to_image(ground + step * e) - model.ground_to_image(ground - step * e)) / (2 * step @ e)
                        for e in np.eye(3)], axis=-1)
    row_scale = np.abs(numeric).max(axis=(0, 2))  # per image coordinate, over the box
    np.testing.assert_allclose(analytic / row_scale[:, None], numeric / row_scale[:, None], rtol=0, atol=1e-7)


def test_error_fields_and_unknowns():
    ikonos = read_rpc(DATA / "rpc_IKONOS.txt").model
    assert (ikonos.coefficients.err_bias, ikonos.coefficients.err_rand) == (3.31, 0.5)
    pleiades = read_rpc(DATA / "rpc_PLEIADES.xml").model
    assert pleiades.coefficients.err_bias is None  # DIMAP fit residuals are not accuracies
    with pytest.raises(UnknownAccuracyError, match="not taken as zero"):
        BiasedRPCModel(pleiades)
    with pytest.warns(AssumedAccuracyWarning) as caught:
        model = BiasedRPCModel(pleiades, assumed_bias_m=4.0, assumed_rand_m=0.2)
    assert ["ERR_BIAS" in str(w.message) and "assuming 4" in str(w.message) for w in caught][0]
    assert "assumed" in model.error_source
    text = (DATA / "rpc_IKONOS.txt").read_text().replace("ERR_BIAS: 0003.31", "ERR_BIAS: -1")
    path = Path(pytest.importorskip("tempfile").mkdtemp()) / "minus_one.txt"
    path.write_text(text)
    assert read_rpc(path).model.coefficients.err_bias is None


def test_biased_model_partials_and_prior():
    rpc = read_rpc(DATA / "rpc_IKONOS.txt").model
    model = BiasedRPCModel(rpc, affine=True, parameters=[0.5, -0.3, 0.01, -0.02, 0.03, 0.005])
    c = rpc.coefficients
    point = np.array([c.lon_offset + 0.005, c.lat_offset + 0.01, c.height_offset])
    projection = model.project(point[None, :])
    b = numericalDerivative11(lambda x: model.ground_to_image(x), point, 1e-6)
    a = numericalDerivative11(lambda p: model.ground_to_image(point, p), np.zeros(6), 1e-3)
    np.testing.assert_allclose(projection.ground_partials[0], b, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(projection.sensor_partials[0], a, atol=1e-9)
    np.testing.assert_allclose(model.image_to_ground(projection.image[0], point[2]), point, atol=1e-9)
    # ERR_BIAS 3.31 m per axis at IKONOS' ~0.82 m GSD: a few pixels of prior bias
    sigma_px = np.sqrt(np.diag(model.parameter_covariance)[:2])
    assert np.all((2.0 < sigma_px) & (sigma_px < 6.0))
    obs = rpc_observation(model, projection.image[0], pixel_sigma=0.2)
    assert np.all(np.diag(obs.measurement_covariance) > 0.04)


def test_parameter_covariance_replaced():
    """with_parameter_covariance: C_p replaced (checked), ERR_RAND's part kept and the source said."""
    from gtsam_mig.plumbing.errors import CovarianceError, ShapeError

    model = BiasedRPCModel(read_rpc(DATA / "rpc_IKONOS.txt").model)
    prior = model.parameter_covariance.copy()
    posterior = np.array([[3.0, 0.4], [0.4, 1.5]])
    replaced = model.with_parameter_covariance(posterior, "a bundle's posterior")
    np.testing.assert_array_equal(replaced.parameter_covariance, posterior)
    np.testing.assert_array_equal(replaced.random_covariance, model.random_covariance)
    assert replaced.error_source.startswith("C_p from a bundle's posterior; ") and "ERR_RAND" in replaced.error_source
    np.testing.assert_array_equal(model.parameter_covariance, prior)  # the original is untouched
    with pytest.raises(ShapeError):
        model.with_parameter_covariance(np.eye(3), "x")
    with pytest.raises(CovarianceError):
        model.with_parameter_covariance([[1.0, 2.0], [2.0, 1.0]], "x")


@pytest.mark.parametrize("affine", [False, True])
def test_image_to_ground_with_partials_is_image_to_ground_and_project_there(affine):
    """The Newton iteration's last evaluation is at the point it returns: the same point as
    image_to_ground one by one, and the partials of project() there, for the plain RPC, the
    biased model (affine terms too) and the interface's default (image-to-ground, then project)."""
    rpc = read_rpc(DATA / "rpc_IKONOS.txt").model
    model = BiasedRPCModel(rpc, affine=affine, parameters=[0.5, -0.3, 0.01, -0.02, 0.03, 0.005] if affine else [0.5, -0.3])
    c = rpc.coefficients
    rng = np.random.default_rng(4)
    images = np.column_stack([c.samp_offset + rng.uniform(-0.9, 0.9, 20) * c.samp_scale,
                              c.line_offset + rng.uniform(-0.9, 0.9, 20) * c.line_scale])
    height = c.height_offset + 120.0
    for sensor in (rpc, model):
        ground, partials = sensor.image_to_ground_many_with_partials(images, height)
        np.testing.assert_allclose(ground, [sensor.image_to_ground(x, height) for x in images], rtol=0, atol=1e-9)
        np.testing.assert_allclose(partials, sensor.project(ground).ground_partials, rtol=1e-12, atol=0)
        np.testing.assert_allclose(sensor.ground_to_image(ground), images, atol=1e-5)
        default = SensorModel.image_to_ground_many_with_partials(sensor, images, height)
        np.testing.assert_allclose(default[1], partials, rtol=1e-12, atol=0)
    ground, partials = rpc.image_to_ground_many_with_partials(np.empty((0, 2)), height)
    assert ground.shape == (0, 3) and partials.shape == (0, 2, 3)


def test_validity_box_and_denominators():
    rpc = read_rpc(DATA / "rpc_IKONOS.txt").model
    c = rpc.coefficients
    far = [c.lon_offset + 2 * c.lon_scale, c.lat_offset, c.height_offset]
    with pytest.warns(RPCValidityWarning, match="outside the RPC validity box"):
        rpc.ground_to_image(far)
    strict = RPCModel(c, validity="raise")
    with pytest.raises(OutsideImageError, match="validity box"):
        strict.ground_to_image(far)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RPCModel(c, validity="ignore").ground_to_image(far)
    zero_den = np.zeros(20)
    zero_den[1] = 1.0  # Den = L: zero on the central meridian of the box
    singular = RPCModel(RPCCoefficients(c.line_num, zero_den, c.samp_num, c.samp_den, c.line_offset, c.line_scale,
                                        c.samp_offset, c.samp_scale, c.lat_offset, c.lat_scale, c.lon_offset,
                                        c.lon_scale, c.height_offset, c.height_scale))
    with pytest.raises(DegenerateGeometryError, match="denominator"):
        singular.ground_to_image([c.lon_offset, c.lat_offset, c.height_offset])


@pytest.mark.parametrize(
    "content, message",
    [
        ("LINE_NUM_COEFF_1: 1\nNOT A PAIR\n", "expected 'KEY: value'"),
        ("LINE_OFF: 1\nLINE_NUM_COEFF_1: 2\n", "incomplete"),
        ("<isd><IMD/></isd>", "without an RPB"),
        ("<Dimap_Document/>", "without Global_RFM"),
        ("<VRTDataset/>", "Metadata domain"),
        ("<other/>", "unknown RPC XML format"),
        ("{\"rpc\": {}}", "without the field"),
        ("<isd><RPB>", "malformed or truncated"),
        ("hello", "unknown RPC format"),
    ],
)
def test_malformed_rpc_files(tmp_path, content, message):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=message):
        read_rpc(path)


def test_mig_on_the_pleiades_triplet_folded_and_explicit(tmp_path, capsys):
    """MIG on three real RPCs with assumed accuracies: both factor forms, and `locate` on JSON."""
    import json

    from gtsam_mig.cli import main
    from gtsam_mig.estimation.mig import geoposition

    with pytest.warns(AssumedAccuracyWarning):
        models = [BiasedRPCModel(read_rpc(datasets.data_path(f)).model, assumed_bias_m=4.0, assumed_rand_m=0.3)
                  for f in datasets.PLEIADES_TRIPLET]
    truth = np.array([5.4429, 43.2617, 100.0])
    observations = [rpc_observation(m, m.ground_to_image(truth), pixel_sigma=0.2) for m in models]
    folded = geoposition(observations)
    explicit = geoposition(observations, factor="explicit")
    np.testing.assert_allclose(folded.point, truth, atol=1e-7)
    np.testing.assert_allclose(explicit.covariance_enu, folded.covariance_enu, rtol=1e-6)
    assert folded.sigmas_enu[2] > 3 * folded.sigmas_enu[0]  # a narrow along-track triplet: height is weak
    document = {
        "format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979",
        "images": [
            {"id": f"v{k}", "measurement": obs.measurement.tolist(),
             "sensor": {"type": "rpc", "path": str(datasets.data_path(f)), "assumed_bias_m": 4.0, "assumed_rand_m": 0.3}}
            for k, (f, obs) in enumerate(zip(datasets.PLEIADES_TRIPLET, observations))
        ],
    }
    path = tmp_path / "triplet.json"
    path.write_text(json.dumps(document))
    assert main(["locate", str(path), "--json"]) == 0
    printed = capsys.readouterr()
    assert "gtsam-mig: warning: ERR_BIAS of rpc_01.xml is unknown; assuming 4 m" in printed.err  # worded, not raised
    result = json.loads(printed.out)
    np.testing.assert_allclose(result["point"], truth, atol=1e-7)
    assert result["n_images"] == 3


@pytest.mark.parametrize("route", ["numpy", "compiled"])
def test_image_to_ground_with_singular_horizontal_partials_is_a_convergence_error(route, monkeypatch):
    """Sample and line both vary with longitude alone: Newton's 2x2 step divides by a zero
    determinant, and both routes (the compiled step divides as numpy does) report the pixels as
    unreachable instead of raising ZeroDivisionError or returning non-finite points."""
    if route == "compiled" and not compiled.available():
        pytest.skip("needs numba")
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1" if route == "compiled" else "0")
    c = read_rpc(DATA / "rpc_IKONOS.txt").model.coefficients
    along, twice, one = np.zeros(20), np.zeros(20), np.zeros(20)
    along[1], twice[1], one[0] = 1.0, 2.0, 1.0  # line = L, sample = 2 L (L: normalised longitude)
    degenerate = RPCModel(RPCCoefficients(along, one, twice, one, c.line_offset, c.line_scale, c.samp_offset,
                                          c.samp_scale, c.lat_offset, c.lat_scale, c.lon_offset, c.lon_scale,
                                          c.height_offset, c.height_scale))
    targets = np.array([[c.samp_offset + 10.0, c.line_offset + 30.0], [c.samp_offset - 5.0, c.line_offset + 7.0]])
    with np.errstate(divide="ignore", invalid="ignore"), pytest.raises(ConvergenceError, match="diverged"):
        degenerate.image_to_ground_many_with_partials(targets, c.height_offset)
