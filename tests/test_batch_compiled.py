"""The compiled (numba) loops of batch geopositioning give the numpy route's results.

tests/test_batch.py holds the batch equal to per-point geoposition() with whichever route is
active (compiled where numba is installed); here both routes run on the same inputs -- ragged
views, failing points, rejections, a UTM testbed with the generic frame Jacobian -- and every
field must agree to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from batch_blocks import ragged_rpc_block

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.geodesy.bodies import WGS84
from gtsam_mig.plumbing import compiled
from gtsam_mig.sensors.base import Projection, SensorModel


def both_routes(monkeypatch, batch: BatchObservations, **options):
    """geoposition_many with the numpy loops, then with the compiled ones."""
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "0")
    assert not compiled.enabled()
    plain = geoposition_many(batch, **options)
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")
    assert compiled.enabled()
    return plain, geoposition_many(batch, **options)


#: Chi-square statistics: compared on the scale of at least one (their size at one dof), so that a
#: block whose largest statistic is 0.26 does not ask them for 3e-9 in absolute terms.
CHI_SQUARE_FIELDS = {"chi_square", "worst_statistic", "statistic"}


def assert_same(plain, fast, rtol: float = 1e-8) -> None:
    """Every field equal to `rtol` of its largest value: the compiled start's geodetic to ENU
    conversion rounds differently from pyproj's (1e-9 m), the iteration stops within its
    tolerance of the optimum, and residual statistics inherit ~1e-9 of that."""
    for table in ("points", "observations"):
        a, b = getattr(plain, table), getattr(fast, table)
        for name in a.dtype.names:
            x, y = a[name], b[name]
            if name == "remaining_correction":  # metres, at the rounding of the start: compare as points
                np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-8)
            elif x.dtype.kind == "f":
                assert np.array_equal(np.isnan(x), np.isnan(y)), name
                finite = ~np.isnan(x)
                scale = np.abs(x[finite]).max() if finite.any() else 1.0
                scale = max(scale, 1.0) if name in CHI_SQUARE_FIELDS else scale
                assert np.all(np.abs(x[finite] - y[finite]) <= rtol * max(scale, 1e-300)), (table, name)
            else:
                assert np.array_equal(x, y), (table, name)
    assert plain.errors == fast.errors


@pytest.fixture(scope="module")
def ragged():
    """40 points x 5 RPC images, with images dropped to leave 2..5 per point and bad points."""
    return ragged_rpc_block(40, seed=3, keep_seed=7)


def test_ragged_block_with_failures(monkeypatch, ragged):
    plain, fast = both_routes(monkeypatch, ragged, chunk_size=16)
    assert set(plain.points["status"]) > {"ok"}  # the bad points failed, on both routes alike
    assert_same(plain, fast)


def test_rejection_rounds(monkeypatch, ragged):
    plain, fast = both_routes(monkeypatch, ragged, max_rejections=2)
    assert plain.points["n_rejected"].sum() > 0
    assert_same(plain, fast)


class UphillPartials(SensorModel):
    """A sensor whose ground partials point the wrong way on some images: Gauss-Newton steps
    then raise the error, every halving is rejected and the point stalls (its last
    linearisation is at a rejected trial point, so the covariance needs a new evaluation)."""

    def __init__(self, model: SensorModel, sign: float):
        self.model, self.sign, self.crs = model, sign, model.crs

    n_parameters = property(lambda self: self.model.n_parameters)
    parameter_covariance = property(lambda self: self.model.parameter_covariance)
    reference_height = property(lambda self: self.model.reference_height)

    def project(self, ground, parameters=None):
        p = self.model.project(ground, parameters)
        return Projection(p.image, self.sign * p.ground_partials, p.sensor_partials)

    def image_to_ground(self, image, height, parameters=None):
        return self.model.image_to_ground(image, height, parameters)


@pytest.mark.filterwarnings("ignore")
def test_given_starts_and_stalled_points(monkeypatch, ragged):
    start = geoposition_many(ragged).points["point"] + [0.001, -0.001, 300.0]
    start[~np.isfinite(start)] = 0.0
    uphill = BatchObservations([UphillPartials(s, -1.0 if j < 3 else 1.0) for j, s in enumerate(ragged.sensors)],
                               ragged.point_index, ragged.image_index, ragged.measurements,
                               ragged.measurement_covariances, n_points=ragged.n_points)
    plain, fast = both_routes(monkeypatch, uphill, initial=start, max_iterations=6)
    assert plain.points["stalled"].sum() >= 5
    # residuals of thousands of pixels whose variance C - B C^g B' nearly cancels: the rows'
    # p-values agree to 1.03e-7 (with the closed-form frame Jacobians and numpy geodetic forms)
    assert_same(plain, fast, rtol=2e-7)


def test_linearized_testbed_in_utm(monkeypatch, testbed):
    rng = np.random.default_rng(2)
    sizes = [2, 3, 4, 6, 9, 5, 12]
    chosen = [rng.choice(1000, n, replace=False) for n in sizes]
    used = np.unique(np.concatenate(chosen))
    observations = testbed.observations(used)
    position = {int(i): k for k, i in enumerate(used)}
    image = np.array([position[int(i)] for c in chosen for i in c])
    batch = BatchObservations([o.sensor for o in observations], np.repeat(np.arange(len(sizes)), sizes), image,
                              np.array([observations[j].measurement for j in image]), np.zeros((len(image), 2, 2)))
    plain, fast = both_routes(monkeypatch, batch)
    assert np.all(plain.ok)
    assert_same(plain, fast)


def test_3x3_solves_and_inverses(monkeypatch):
    from gtsam_mig.estimation.batch.closed_form import inverse_3x3, solve_3x3

    rng = np.random.default_rng(4)
    root = rng.normal(size=(300, 3, 3))
    normal = root @ np.swapaxes(root, 1, 2)
    normal[:20] -= 50.0 * np.eye(3)  # indefinite
    normal[20:25] = 0.0
    rhs = rng.normal(size=(300, 3))
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("GTSAM_MIG_NUMBA", flag)
        out[flag] = (*solve_3x3(normal, rhs), *inverse_3x3(normal))
    (x0, ok0, inv0, iok0), (x1, ok1, inv1, iok1) = out["0"], out["1"]
    np.testing.assert_array_equal(ok0, ok1)
    np.testing.assert_array_equal(iok0, iok1)
    assert not ok0[:25].any() and ok0[25:].all()
    np.testing.assert_allclose(x1, x0, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(inv1, inv0, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", normal[25:], x1[25:]), rhs[25:], atol=1e-8)


def test_condition_bound_decides_as_numpy_and_never_hides_an_ill_conditioned_matrix():
    from gtsam_mig.estimation.batch import kernels
    from gtsam_mig.estimation.batch.closed_form import _det_3x3

    rng = np.random.default_rng(6)
    root = rng.normal(size=(400, 3, 3))
    normal = root @ np.swapaxes(root, 1, 2)
    normal[:50] *= np.array([1.0, 1.0, 1e-5])[:, None] * np.array([1.0, 1.0, 1e-5])  # condition ~1e10
    normal[50:55] = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])  # singular
    normal[55], normal[56] = np.nan, -np.eye(3)
    for largest in (1e4, 1e10):
        settled = kernels.condition_bounded(normal, largest)
        np.testing.assert_array_equal(settled, np.trace(normal, axis1=1, axis2=2) ** 3 <= 4.0 * _det_3x3(normal) * largest)
        eigenvalues = np.linalg.eigvalsh(normal[settled])
        assert np.all(eigenvalues[:, -1] <= largest * eigenvalues[:, 0])  # a settled matrix is well conditioned
        assert not settled[50:57].any() and settled.any() and not settled.all()


def test_geodetic_frame_jacobians(monkeypatch):
    from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrames, transform

    rng = np.random.default_rng(8)
    origins = np.column_stack([rng.uniform(-180, 180, 50), rng.uniform(-85, 85, 50), rng.uniform(-400, 8000, 50)])
    frames = LocalFrames(transform(origins, GEODETIC, ECEF))
    enu = rng.normal(scale=800.0, size=(120, 3))
    which = rng.integers(0, 50, 120)
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("GTSAM_MIG_NUMBA", flag)
        out[flag] = frames.point_and_jacobian(enu, GEODETIC, which)
    # The compiled route's ECEF to geodetic is PROJ's formula, evaluated with other rounding:
    # 1e-13 deg and 1e-8 m (~10 ulps of a 6e6 m coordinate); the numpy route's is pyproj's.
    np.testing.assert_allclose(out["1"][0][:, :2], out["0"][0][:, :2], rtol=0, atol=1e-13)
    np.testing.assert_allclose(out["1"][0][:, 2], out["0"][0][:, 2], rtol=0, atol=1e-8)
    scale = np.abs(out["0"][1]).max(axis=2, keepdims=True)  # per row: entries near 0 are rounding
    assert np.all(np.abs(out["1"][1] - out["0"][1]) <= 1e-13 * scale)


def test_geodetic_to_enu_agrees_with_pyproj(monkeypatch):
    from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrames, transform

    rng = np.random.default_rng(9)
    origins = np.column_stack([rng.uniform(-180, 180, 40), rng.uniform(-89, 89, 40), rng.uniform(-400, 8000, 40)])
    frames = LocalFrames(transform(origins, GEODETIC, ECEF))
    which = rng.integers(0, 40, 300)
    points = origins[which] + np.column_stack([rng.normal(scale=0.01, size=(300, 2)), rng.normal(scale=500, size=300)])
    out = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("GTSAM_MIG_NUMBA", flag)
        out[flag] = frames.from_crs(points, GEODETIC, which)
    assert np.abs(out["1"] - out["0"]).max() < 2e-8  # metres: rounding of ~6e6 m coordinates
    from gtsam_mig.geodesy.frames import _geodetic_to_ecef

    assert np.abs(_geodetic_to_ecef(points) - transform(points, GEODETIC, ECEF)).max() < 2e-8


def test_input_screen():
    from gtsam_mig.estimation.batch.chunk import _screen_inputs
    from gtsam_mig.estimation.batch.kernels import screen_inputs

    rng = np.random.default_rng(10)
    measurements = rng.normal(size=(500, 2))
    measurements[rng.integers(0, 500, 20), rng.integers(0, 2, 20)] = np.nan
    measurements[3, 1] = np.inf
    root = rng.normal(size=(500, 2, 2))
    covariances = root @ np.swapaxes(root, 1, 2)
    covariances[:30, 0, 1] += 1e-3  # asymmetric
    covariances[30:40, 1, 1] = -1.0
    covariances[40:50] = [[1.0, 2.0], [2.0, 1.0]]
    covariances[50:60] = 0.0
    covariances[60:70, 0, 0] = np.nan
    flags = screen_inputs(measurements, covariances)
    finite, finite_cov, suspicious = _screen_inputs(measurements, covariances)
    np.testing.assert_array_equal((flags & 1) == 0, finite)
    np.testing.assert_array_equal((flags & 2) == 0, finite_cov)
    np.testing.assert_array_equal((flags & 4) != 0, suspicious)
    assert suspicious[:50].all() and not suspicious[50:70].any() and (~finite_cov[60:70]).all()


def test_ray_intersections_equal_the_bundles_closest_points(monkeypatch):
    """The start's least-squares ray intersections, compiled and numpy (tangent lines in ECEF from
    a geodetic point and direction), equal RayBundle.closest_point (the lines through two points
    each, in a local ENU frame) bundle by bundle, for straight lines in ECEF; parallel rays flagged."""
    from gtsam_mig.estimation.batch import kernels
    from gtsam_mig.estimation.batch.chunk import _parallel, _ray_intersections
    from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrame, transform
    from gtsam_mig.geometry.rays import RayBundle

    rng = np.random.default_rng(4)
    counts = np.array([2, 3, 5, 4, 3])
    starts = np.r_[0, np.cumsum(counts)]
    centre = np.column_stack([rng.uniform(-170, 170, 5), rng.uniform(-80, 80, 5), rng.uniform(-100, 3000, 5)])
    owner = np.repeat(np.arange(5), counts)
    # lines of sight 10-40 deg off vertical, through points up to 30 m from the bundle's centre
    frames = [LocalFrame.at(c, GEODETIC) for c in centre]
    tilt = np.radians(rng.uniform(10, 40, len(owner)))
    azimuth = rng.uniform(0, 2 * np.pi, len(owner))
    local = np.column_stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    local[starts[4]:] = local[starts[4]]  # the last bundle's rays are parallel
    offset = rng.normal(scale=10.0, size=(len(owner), 3))
    through = np.array([frames[k].to_crs(offset[i], GEODETIC) for i, k in enumerate(owner)])
    upper = np.array([frames[k].to_crs(offset[i] + 50 * local[i], GEODETIC) for i, k in enumerate(owner)])
    lower = np.array([frames[k].to_crs(offset[i] - 50 * local[i], GEODETIC) for i, k in enumerate(owner)])
    rate = 0.5 * (upper - lower)  # the chord's direction: the tangent's to ~1e-10
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "0")
    plain, plain_normal = _ray_intersections(through.T, rate.T, starts, WGS84)
    a, e2 = WGS84.semi_major_m, WGS84.eccentricity_squared
    lines, rows = np.empty((len(through), 6)), np.arange(len(through))
    assert kernels.ray_lines(lines, rows, through, np.empty((0, 2, 3)), rate, 1.0, a, e2) == -1
    fast, fast_normal, *_ = kernels.ray_starts(lines, rows, starts, 1e10, a, e2)
    np.testing.assert_array_equal(_parallel(plain_normal), [False] * 4 + [True])
    np.testing.assert_array_equal(_parallel(fast_normal), [False] * 4 + [True])
    np.testing.assert_allclose(fast_normal, plain_normal, atol=1e-12)
    for k in range(4):
        expected = RayBundle(upper[starts[k]:starts[k + 1]], lower[starts[k]:starts[k + 1]], GEODETIC).closest_point()
        frame = LocalFrame.at(expected, GEODETIC)
        for found in (plain[k], fast[k]):
            assert np.linalg.norm(frame.from_crs(transform(found, ECEF, GEODETIC), GEODETIC)) < 1e-6


def test_ecef_to_geodetic_agrees_with_pyproj(monkeypatch):
    """The compiled ECEF-to-geodetic (LocalFrames' origins, to_crs, point_and_jacobian) is pyproj's
    to rounding (1e-8 m), also where PROJ's one-step formula is ~1e-6 m off the exact inverse (it
    is PROJ's formula, not another one); near a pole pyproj converts."""
    from pyproj import CRS

    from gtsam_mig.geodesy.bodies import body_of
    from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrames, transform

    rng = np.random.default_rng(12)
    geodetic = np.column_stack([rng.uniform(-180, 180, 4000), rng.uniform(-89.99, 89.99, 4000),
                                rng.uniform(-500, 30000, 4000)])
    geodetic[:3] = [[10.0, 90.0, 100.0], [-20.0, -89.99999999, 5.0], [0.0, 0.0, 0.0]]  # two poles: pyproj's
    ecef = transform(geodetic, GEODETIC, ECEF)
    expected = transform(ecef, ECEF, GEODETIC)
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")
    frames = LocalFrames(ecef[3:])
    found = np.vstack([LocalFrames(ecef[:3]).origin_lonlath, frames.origin_lonlath])
    metres = np.radians(found - expected) * 6.4e6
    wrapped = np.abs(metres[:, 0]) > 1e6  # +/-180 deg
    metres[:, 0] = np.where(wrapped, 0.0, metres[:, 0]) * np.cos(np.radians(expected[:, 1]))
    metres[:, 2] = found[:, 2] - expected[:, 2]
    assert np.abs(metres).max() < 1e-8
    assert np.abs(expected[3:, 2] - geodetic[3:, 2]).max() > 1e-7  # where PROJ's formula is not exact
    enu = rng.normal(scale=300.0, size=(len(frames), 3))
    points, _ = frames.point_and_jacobian(enu, GEODETIC)
    np.testing.assert_allclose(frames.to_crs(enu, GEODETIC), points, rtol=0, atol=1e-9)
    reference = transform(frames.to_ecef(enu), ECEF, GEODETIC)
    np.testing.assert_allclose(points[:, :2], reference[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(points[:, 2], reference[:, 2], rtol=0, atol=1e-8)
    mars = body_of(CRS("IAU_2015:49900").to_3d())
    on_mars = transform(geodetic[3:50] * [1, 1, 0.1], mars.geodetic, mars.geocentric)
    expected = transform(on_mars, mars.geocentric, mars.geodetic)  # on Mars's ellipsoid, not Earth's
    found = LocalFrames(on_mars, mars).origin_lonlath
    np.testing.assert_allclose(found[:, 1:], expected[:, 1:], rtol=0, atol=1e-8)
