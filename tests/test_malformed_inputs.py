"""A small fuzzer: malformed files and arguments must raise the project's own errors.

Every case below once escaped as a generic Python exception (ValueError, LinAlgError,
ZeroDivisionError, IndexError...) or, worse, was accepted and produced a wrong answer. Each must
now raise a :class:`~gtsam_mig.plumbing.errors.MigError` subclass -- never succeed, never raise anything
else -- and the file errors must name the file and the field.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.experiments.synthetic import SyntheticTestbed
from gtsam_mig.geometry.observations import ImageObservation, rpc_observation
from gtsam_mig.io import datasets
from gtsam_mig.io.observation_file import observation_document, read_observation_file
from gtsam_mig.io.projector_log import REFERENCE_CRS, read_projector_log
from gtsam_mig.plumbing.errors import CovarianceError, FileFormatError, InputError, MigError, NonFiniteError
from gtsam_mig.sensors.base import Projection, SensorModel
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.linearized import LinearizedSensorModel
from gtsam_mig.sensors.rpc_error import BiasedRPCModel
from gtsam_mig.sensors.rpc_readers import read_rpc

RPC_DATA = Path(__file__).parent / "data" / "rpc"
ISD_2017 = datasets.data_path(datasets.WORLDVIEW1_FILES[0])
ISD_WV2 = RPC_DATA / "rpc_WV2.xml"  # an ISD with only the RPB section


def _mutate(tmp_path: Path, source: Path, old: str, new: str, name: str | None = None) -> Path:
    text = source.read_text()
    assert re.search(old, text), f"{old!r} is not in {source.name}"
    path = tmp_path / (name or source.name)
    path.write_text(re.sub(old, new, text, count=1))
    return path


def _refused(read, path: Path, *fields: str) -> MigError:
    """`read(path)` raises a MigError whose message names the file and every one of `fields`."""
    with pytest.raises(MigError) as caught:
        read(path)
    message = str(caught.value)
    assert path.name in message, message
    for field in fields:
        assert field in message, message
    return caught.value


# --- accuracy fields: every reader says the same about the same malformed field ---------------

ERR_CASES = [("<ERRBIAS></ERRBIAS>", "ERRBIAS"), ("<ERRBIAS>n/a</ERRBIAS>", "ERRBIAS"), ("<ERRRAND> </ERRRAND>", "ERRRAND")]


@pytest.mark.parametrize("replacement, field", ERR_CASES)
def test_malformed_isd_accuracy_fields_are_refused_by_both_readers(tmp_path, replacement, field):
    tag = field
    for source in (ISD_2017, ISD_WV2):
        path = _mutate(tmp_path, source, f"<{tag}>[^<]*</{tag}>", replacement)
        assert isinstance(_refused(read_rpc, path, field), FileFormatError)
    path = _mutate(tmp_path, ISD_2017, f"<{tag}>[^<]*</{tag}>", replacement)
    assert isinstance(_refused(read_digitalglobe_isd, path, field), FileFormatError)


@pytest.mark.parametrize("value", ["", "n/a", "nan"])
def test_malformed_text_and_vrt_accuracy_fields(tmp_path, value):
    text = _mutate(tmp_path, RPC_DATA / "rpc_IKONOS.txt", r"ERR_BIAS: 0003.31 meters", f"ERR_BIAS: {value}")
    _refused(read_rpc, text, "ERR_BIAS")
    vrt = _mutate(tmp_path, RPC_DATA / "rpc_unsupported.xml", r'<MDI key="LINE_OFF">', f'<MDI key="ERR_RAND">{value}</MDI><MDI key="LINE_OFF">')
    _refused(read_rpc, vrt, "ERR_RAND")


def test_unknown_accuracy_is_still_unknown(tmp_path):
    """-1 or an absent field means unknown (None) in every reader, never an error and never zero."""
    for source in (ISD_2017, ISD_WV2):
        assert read_rpc(_mutate(tmp_path, source, r"<ERRBIAS>[^<]*</ERRBIAS>", "<ERRBIAS>-1</ERRBIAS>")).model.coefficients.err_bias is None
        assert read_rpc(_mutate(tmp_path, source, r"<ERRBIAS>[^<]*</ERRBIAS>", "")).model.coefficients.err_bias is None
    isd = read_digitalglobe_isd(_mutate(tmp_path, ISD_2017, r"<ERRBIAS>[^<]*</ERRBIAS>", "<ERRBIAS>-1.0</ERRBIAS>"))
    assert isd.err_bias is None and isd.err_rand == 0.26


# --- RPC files --------------------------------------------------------------------------------

RPC_MUTATIONS = [
    ("rpc_IKONOS.txt", r"LINE_SCALE: \+005124.00 pixels", "LINE_SCALE: +005124.00 pixels\nLINE_SCALE: 1", "given twice"),
    ("rpc_IKONOS.txt", r"SAMP_NUM_COEFF_1: \S+", "SAMP_NUM_COEFF_1: 1\nSAMP_NUM_COEFF_1: 2", "given twice"),
    ("rpc_unsupported.xml", r'<MDI key="LINE_OFF">', '<MDI key="LINE_OFF">1</MDI><MDI key="LINE_OFF">', "given twice"),
    ("rpc_unsupported.xml", r'rasterXSize="3199"', 'rasterXSize="wide"', "rasterXSize"),
    ("rpc_unsupported.xml", r'rasterYSize="1349"', 'rasterYSize="1349.5"', "rasterYSize"),
    ("rpc_WV2.xml", r"<NUMROWS>20289</NUMROWS>", "<NUMROWS>many</NUMROWS>", "NUMROWS"),
    ("rpc_WV2.xml", r"<LINEOFFSET>", "<LINEOFFSET>1</LINEOFFSET><LINEOFFSET>", "appears 2 times"),
    ("rpc_WV2.xml", r"<SAMPNUMCOEF>[^<]*</SAMPNUMCOEF>", "<SAMPNUMCOEF>" + " 0" * 20 + "</SAMPNUMCOEF>", "all zero"),
    ("rpc_WV2.xml", r"<LINEDENCOEF>[^<]*</LINEDENCOEF>", "<LINEDENCOEF>" + " 0.0" * 20 + "</LINEDENCOEF>", "all zero"),
    ("JAX_068_001_RGB.json", r'"height": 815', '"height": "tall"', "height"),
    ("JAX_068_001_RGB.json", r'"width": 746', '"width": 746, "width": 747', "given twice"),
    ("JAX_068_001_RGB.json", r'"row_offset": \S+', '"row_offset": "n/a",', "LINE_OFF"),
    ("rpc_PLEIADES.xml", r"<FIRST_COL>[^<]*</FIRST_COL>", "<FIRST_COL>one</FIRST_COL>", "FIRST_COL"),
]


@pytest.mark.parametrize("name, old, new, field", RPC_MUTATIONS, ids=[f"{m[0]}:{m[3]}" for m in RPC_MUTATIONS])
def test_malformed_rpc_files(tmp_path, name, old, new, field):
    _refused(read_rpc, _mutate(tmp_path, RPC_DATA / name, old, new), field)


def test_unreadable_rpc_files(tmp_path):
    truncated = tmp_path / "truncated.xml.xz"
    truncated.write_bytes((RPC_DATA / "enmap_l1b_metadata.xml.xz").read_bytes()[:5000])
    _refused(read_rpc, truncated, "cannot read")
    deep = tmp_path / "deep.json"
    deep.write_text('{"rpc": ' * 100_000 + "1" + "}" * 100_000)
    _refused(read_rpc, deep, "nested too deeply")


# --- ISD physical model -----------------------------------------------------------------------

ISD_MUTATIONS = [
    (r"<AVGLINERATE>[^<]*</AVGLINERATE>", "<AVGLINERATE>0</AVGLINERATE>", "AVGLINERATE"),
    (r"<AVGLINERATE>[^<]*</AVGLINERATE>", "<AVGLINERATE>-24000</AVGLINERATE>", "AVGLINERATE"),
    (r"<TLCLIST>[^<]*</TLCLIST>", "<TLCLIST>0.0</TLCLIST>", "TLCLIST"),
    (r"<TLCLIST>[^<]*</TLCLIST>", "<TLCLIST>zero zero</TLCLIST>", "TLCLIST"),
    (r"<QCS4>[^<]*</QCS4>", "<QCS4>0.0</QCS4>", "CAMERA_ATTITUDE"),
    (r"<NUMROWS>26828</NUMROWS>", "<NUMROWS>26828.5</NUMROWS>", "NUMROWS"),
    (r"<NUMPOINTS>1036</NUMPOINTS>", "<NUMPOINTS>many</NUMPOINTS>", "NUMPOINTS"),
    (r"<AVGLINERATE>", "<AVGLINERATE>12000</AVGLINERATE><AVGLINERATE>", "appears 2 times"),
    (r"<LINENUMCOEF>[^<]*</LINENUMCOEF>", "<LINENUMCOEF>" + " 0" * 20 + "</LINENUMCOEF>", "all zero"),
]


@pytest.mark.parametrize("old, new, field", ISD_MUTATIONS, ids=[m[2] + ":" + m[1][:24] for m in ISD_MUTATIONS])
def test_malformed_isd_files(tmp_path, old, new, field):
    assert isinstance(_refused(read_digitalglobe_isd, _mutate(tmp_path, ISD_2017, old, new), field), FileFormatError)


# --- projector logs ---------------------------------------------------------------------------

LOG = datasets.data_path("hourmig10.txt")


@pytest.mark.parametrize(
    "old, new, field",
    [
        (r"HOURMIG IPXY\t30511.2450000000", "HOURMIG IPXY\t1e300", "IPXY"),  # RES no longer IPXY - G2IXY
        (r"HOURMIG IPXY\t30511.2450000000", "HOURMIG IPXY\t30521.2450000000", "corrupt"),
        (r"HOURMIG IPXY\t30511.2450000000", "HOURMIG IPXY\tnan", "NaN"),
        (r"HOURMIG IPXY\t30511.2450000000", "HOURMIG IPXY\t30511.0 7271.0\nHOURMIG IPXY\t30511.2450000000", "second IPXY"),
        (r"HOURMIG NIMG\t10", "HOURMIG NIMG\t10\nHOURMIG NIMG\t11", "second HOURMIG NIMG"),
    ],
)
def test_malformed_projector_logs(tmp_path, old, new, field):
    _refused(read_projector_log, _mutate(tmp_path, LOG, old, new), field)


def test_projector_log_indices_and_passes():
    log = read_projector_log(LOG)
    for evaluation in (-1, 3, 1.0, True):
        with pytest.raises(InputError, match="evaluation"):
            log.observations(evaluation=evaluation)
    for indices in ([-1], [10], [0.5], [True, False]):
        with pytest.raises(InputError):
            log.observations(indices)
        with pytest.raises(InputError):
            log.ray_bundle(indices)
    assert len(log.observations([0, 9.0])) == 2  # an integral float is an index


# --- JSON observation documents ---------------------------------------------------------------


@pytest.fixture(scope="module")
def document():
    log = read_projector_log(LOG)
    return observation_document(log.observations(range(4)), log.crs, log.start_point)


def _write(tmp_path: Path, document: dict) -> Path:
    path = tmp_path / "observations.json"
    path.write_text(json.dumps(document))
    return path


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda d: d.update(intial_point=d.pop("initial_point")), "'intial_point' (did you mean 'initial_point'"),
        (lambda d: d["images"][1].update(measurment_covariance=[[1, 0], [0, 1]]), "did you mean 'measurement_covariance'"),
        (lambda d: d["images"][0]["sensor"].update(paramter_covariance=[]), "did you mean 'parameter_covariance'"),
        (lambda d: d["images"][0].update(measurement=[True, False]), "booleans are not numbers"),
        (lambda d: d["images"][0].update(measurement=["30511.245", "7271.582"]), "strings are not numbers"),
        (lambda d: d["images"][0]["sensor"].update(parameter_sigmas=[1.0] * 18), "not both"),
        (lambda d: d["images"][2].update(sensor=[1, 2]), "must be an object"),
        (lambda d: d["images"][0].update(measurement_covariance=[[1.0, 0.5], [0.0, 1.0]]), "not symmetric"),
        (lambda d: d.update(version=True), "unsupported version True"),
    ],
)
def test_malformed_observation_documents(tmp_path, document, edit, expected):
    broken = json.loads(json.dumps(document))
    edit(broken)
    error = _refused(read_observation_file, _write(tmp_path, broken))
    assert expected in str(error), str(error)


def test_unreadable_observation_documents(tmp_path, document):
    path = _write(tmp_path, document)
    read_observation_file(path)  # the unbroken document reads
    path.write_text(json.dumps(document), encoding="utf-16")
    _refused(read_observation_file, path, "not UTF-8")
    path.write_text('{"format": "gtsam-mig-observations", "format": "x"}')
    _refused(read_observation_file, path, "'format' is given twice")
    path.write_text("[" * 100_000 + "]" * 100_000)
    _refused(read_observation_file, path, "nested too deeply")


def test_rpc_sensor_entries(tmp_path):
    rpc = shutil.copy(RPC_DATA / "rpc_IKONOS.txt", tmp_path / "rpc.txt")
    base = {"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979"}
    for sensor, expected in [
        ({"type": "rpc", "path": "rpc.txt", "affine": "false"}, "affine must be true or false"),
        ({"type": "rpc", "path": "rpc.txt", "assumed_bias_m": -4.0}, "assumed_bias_m must be >= 0"),
        ({"type": "rpc", "path": "rpc.txt", "asumed_rand_m": 1.0}, "did you mean 'assumed_rand_m'"),
        ({"type": "rpc", "path": 5}, "must be a file name"),
        ({"type": "digitalglobe_isd", "path": str(ISD_2017), "corrections": {"refaction": False}}, "did you mean 'refraction'"),
    ]:
        images = [{"measurement": [5000.0, 5000.0], "sensor": sensor}] * 2
        path = tmp_path / "doc.json"
        path.write_text(json.dumps({**base, "images": images}))
        error = _refused(read_observation_file, path)
        assert expected in str(error), str(error)
    assert Path(rpc).exists()


# --- the Python API ---------------------------------------------------------------------------


class _NaNSensor(SensorModel):
    """A third-party sensor (evaluated through the generic loop) that returns NaN."""

    crs = REFERENCE_CRS

    def __init__(self, base):
        self.base = base

    n_parameters = property(lambda self: self.base.n_parameters)
    parameter_covariance = property(lambda self: self.base.parameter_covariance)
    reference_height = property(lambda self: self.base.reference_height)

    def project(self, ground, parameters=None):
        good = self.base.project(ground, parameters)
        return Projection(good.image * np.nan, good.ground_partials, good.sensor_partials)

    def image_to_ground(self, image, height, parameters=None):
        return self.base.image_to_ground(image, height, parameters)


def test_api_refusals(tmp_path):
    log = read_projector_log(LOG)
    observations = log.observations()
    cases = {
        "step_tolerance nan": lambda: geoposition(observations, step_tolerance=float("nan")),
        "step_tolerance 0": lambda: geoposition(observations, step_tolerance=0.0),
        "max_condition nan": lambda: geoposition(observations, max_condition=float("nan")),
        "max_condition 0.5": lambda: geoposition(observations, max_condition=0.5),
        "max_iterations 2.5": lambda: geoposition(observations, max_iterations=2.5),
        "partials 1e200": lambda: LinearizedSensorModel(
            [0, 0], [0, 0, 0], np.full((2, 3), 1e200), np.zeros((2, 18)), np.eye(18), REFERENCE_CRS),
        "sensor partials 1e200": lambda: LinearizedSensorModel(
            [0, 0], [0, 0, 0], np.eye(2, 3), np.full((2, 18), 1e200), np.eye(18), REFERENCE_CRS),
        "measurement [True, False]": lambda: ImageObservation(observations[0].sensor, [True, False]),
        "corrupt npz": lambda: SyntheticTestbed.load(_corrupt_npz(tmp_path)),
        "locate at NaN height": lambda: locate_at_height(observations[0], float("nan")),
        "locate a non-observation": lambda: locate_at_height(observations[0].sensor, 1700.0),
    }
    for name, call in cases.items():
        with pytest.raises(MigError):
            call()
            pytest.fail(f"{name} was accepted")
    rpc = read_rpc(RPC_DATA / "rpc_IKONOS.txt").model
    for kwargs in ({"assumed_bias_m": -1.0}, {"affine": True, "affine_sigma": -1.0}):
        with pytest.raises(InputError, match="must be >= 0"):
            BiasedRPCModel(read_rpc(RPC_DATA / "rpc_PLEIADES.xml").model, assumed_rand_m=1.0, **kwargs)
    with pytest.raises(InputError, match="pixel_sigma must be >= 0"):
        rpc_observation(BiasedRPCModel(rpc), [5000.0, 5000.0], pixel_sigma=-0.3)


def test_a_nan_from_a_sensor_is_named_where_it_arises():
    """Not "GTSAM could not solve the normal equations": the image and the sensor class."""
    log = read_projector_log(LOG)
    observations = log.observations()
    broken = ImageObservation(_NaNSensor(observations[3].sensor), observations[3].measurement, image_id="img3")
    with pytest.raises(NonFiniteError, match=r"image 3 \(img3\): its _NaNSensor returned non-finite image coordinates"):
        geoposition(observations[:3] + [broken] + observations[4:], log.start_point)


def _corrupt_npz(tmp_path: Path) -> Path:
    good = tmp_path / "good.npz"
    np.savez(good, seed=1, truth_parameters=np.zeros(3))
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(good.read_bytes()[:60])
    return bad


def test_corrupt_saved_testbeds(tmp_path):
    _refused(SyntheticTestbed.load, _corrupt_npz(tmp_path), "not a synthetic testbed")
    wrong = tmp_path / "wrong.npz"
    n = 1000
    np.savez(wrong, seed=np.array([1.5]), truth_parameters=np.zeros((n, 18)), errors=np.zeros((n, 18)), measurements=np.zeros((n, 2)))
    _refused(SyntheticTestbed.load, wrong, "seed")
    np.savez(wrong, seed=1, truth_parameters=np.zeros((n, 18)), errors=np.full((n, 18), np.nan), measurements=np.zeros((n, 2)))
    _refused(SyntheticTestbed.load, wrong, "errors")


def test_explicit_mig_refuses_a_singular_parameter_covariance():
    """The folded forms hold a zero-variance parameter exactly; the explicit form would leave it
    free (a different estimator, or GTSAM's IndeterminantLinearSystem): refused in our words."""
    testbed = SyntheticTestbed.generate()
    sigmas = np.sqrt(np.diag(testbed.perturbed_model(0).parameter_covariance)).copy()
    sigmas[12:] = 0.0  # no prior knowledge of the attitude rates and accelerations: "known exactly"
    observations = [
        ImageObservation(testbed.perturbed_model(i).with_parameters(testbed.perturbed_model(i).parameters, np.diag(sigmas**2)),
                         testbed.measurements[i], 0.01 * np.eye(2))
        for i in (0, 100, 200, 300)
    ]
    assert geoposition(observations).converged
    with pytest.raises(CovarianceError, match="explicit form needs a full-rank C_p"):
        geoposition(observations, factor="explicit")


def test_an_overflowing_normal_matrix_is_named():
    """B of 1e100 px/m and a covariance of 1e-200 px^2 are each representable, B' W B (1e400) is
    not: the image is named (this was numpy's LinAlgError)."""
    log = read_projector_log(LOG)
    observations = log.observations()
    sensor = observations[2].sensor
    huge = LinearizedSensorModel(sensor.image_point, sensor.ground_point, sensor.ground_partials * 1e100,
                                 sensor.sensor_partials * 1e-100, sensor.parameter_covariance, sensor.crs)
    broken = observations[:2] + [ImageObservation(huge, observations[2].measurement, 1e-200 * np.eye(2), "huge")] + observations[3:]
    with pytest.raises(MigError, match=r"image 2 \(huge\)"):
        geoposition(broken, log.start_point)
