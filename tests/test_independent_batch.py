"""Independent check of batch geopositioning (:func:`gtsam_mig.estimation.batch.geoposition_many`).

The oracle here is written from Settergren & Merickel (2017), sec 2.1-2.2, without the
package's frames, MIG or batch code: per ground point X, with image measurements x_i,

* W_i = (C_m,i + A_i C_p,i A_i')^-1 (eq 5), A_i the sensor partials from ``project()``;
* X minimises sum_i r_i' W_i r_i, r_i = x_i - g_i(X) (eq 4), solved by
  :func:`scipy.optimize.least_squares` on the whitened residuals L_i' r_i (W_i = L_i L_i') in a
  local East-North-Up frame;
* C^g = (B' W B)^-1 (eq 6) in the ENU frame at the solution, B = dg/dENU by central
  differences of the sensors' ``project()``;
* CE90 is the radius r with P(|e_EN| <= r) = 0.9 for e_EN ~ N(0, C^g_EN), from a 1D quadrature
  of the bivariate normal (not the package's polar form) and root finding; LE90 = z_0.95 sigma_U;
* the reference variance is chi^2 / (2n - 3), chi^2 = sum_i r_i' W_i r_i.

Only g(X) (the sensors' public ``project()``), :func:`gtsam_mig.experiments.synthetic.rpc_block` (the
data) and the BatchObservations container come from the package. Geodesy is pyproj's
EPSG:4979 -> EPSG:4978; the ENU rotation is built here from the ellipsoid normal.

A Monte-Carlo check then tests the batch covariance itself: noise drawn from W_i^-1 around the
true projections of one ground point, many realisations solved in one batch, and the
Mahalanobis distances of the errors compared with chi-square(3), the CE90/LE90 coverage with
90%.
"""

from __future__ import annotations

import numpy as np
import pytest
from pyproj import Transformer
from scipy import integrate, optimize, special, stats

from gtsam_mig.estimation.batch import BatchObservations, geoposition_many
from gtsam_mig.experiments.synthetic import rpc_block

_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)

#: Central-difference step (m) for B = dg/dENU: RPC images are ~2 px/m and smooth over km,
#: so the truncation error is far below PROJ's ~3e-8 m geodetic round trip over 2 h.
STEP_M = 1.0
#: Realisations per geometry in the Monte-Carlo check.
N_REALISATIONS = 10_000
#: The Monte-Carlo geometries: all five images, and a stereo pair (dof 1).
GEOMETRIES = (np.arange(5), np.array([1, 4]))


def to_ecef(llh: np.ndarray) -> np.ndarray:
    """(m, 3) longitude, latitude (deg), ellipsoidal height (m) -> (m, 3) ECEF (m)."""
    llh = np.atleast_2d(llh)
    return np.column_stack(_TO_ECEF.transform(llh[:, 0], llh[:, 1], llh[:, 2]))


def to_geodetic(ecef: np.ndarray) -> np.ndarray:
    """(m, 3) ECEF (m) -> (m, 3) longitude, latitude (deg), ellipsoidal height (m)."""
    ecef = np.atleast_2d(ecef)
    return np.column_stack(_TO_ECEF.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2], direction="INVERSE"))


class EnuFrame:
    """East-North-Up about a geodetic origin: rows of R are the unit E, N, U vectors in ECEF."""

    def __init__(self, origin_llh: np.ndarray):
        lon, lat = np.radians(origin_llh[:2])
        self.origin = to_ecef(origin_llh)[0]
        self.rotation = np.array([
            [-np.sin(lon), np.cos(lon), 0.0],
            [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)],
        ])

    def from_geodetic(self, llh: np.ndarray) -> np.ndarray:
        return (to_ecef(llh) - self.origin) @ self.rotation.T

    def to_geodetic(self, enu: np.ndarray) -> np.ndarray:
        return to_geodetic(self.origin + np.atleast_2d(enu) @ self.rotation)


def ce90(covariance_2d: np.ndarray, probability: float = 0.9) -> float:
    """Radius of `probability` of N(0, covariance_2d): in its eigenframe |e|^2 = l1 z1^2 + l2 z2^2,
    so P(|e| <= r) = integral over |z1| <= r / sqrt(l1) of phi(z1) (2 Phi(sqrt((r^2 - l1 z1^2) / l2)) - 1)."""
    l1, l2 = np.linalg.eigvalsh(covariance_2d)

    def within(r: float) -> float:
        inner = lambda z: np.exp(-0.5 * z * z) * (2.0 * special.ndtr(np.sqrt(max(r * r - l1 * z * z, 0.0) / l2)) - 1.0)
        edge = min(r / np.sqrt(l1), 40.0)  # phi(40) underflows
        return 2.0 / np.sqrt(2.0 * np.pi) * integrate.quad(inner, 0.0, edge, epsabs=1e-14, epsrel=1e-13, limit=200)[0]

    upper = 10.0 * np.sqrt(l1 + l2)
    return optimize.brentq(lambda r: within(r) - probability, 1e-9 * upper, upper, xtol=1e-14, rtol=1e-13)


def weights(sensor, llh: np.ndarray, cm: np.ndarray) -> np.ndarray:
    """W_i = (C_m + A C_p A')^-1 (eq 5), A from the sensor's partials at `llh`."""
    a = sensor.project(llh[None, :]).sensor_partials[0]
    return np.linalg.inv(cm + a @ sensor.parameter_covariance @ a.T)


def predicted(sensors, images, llh: np.ndarray) -> np.ndarray:
    """g_i(X) for each image of the point, (n, 2)."""
    return np.array([sensors[i].project(llh[None, :]).image[0] for i in images])


def oracle_point(sensors, images, x, cm, start_llh):
    """MIG of one point from scratch: the solution, C^g in ENU at it, residuals, chi^2."""
    start = EnuFrame(start_llh)
    w = np.array([weights(sensors[i], start_llh, c) for i, c in zip(images, cm)])
    whiten = np.linalg.cholesky(w).transpose(0, 2, 1)  # L' with W = L L'

    def whitened(enu):
        r = x - predicted(sensors, images, start.to_geodetic(enu)[0])
        return np.einsum("nij,nj->ni", whiten, r).ravel()

    fit = optimize.least_squares(whitened, np.zeros(3), jac="3-point", method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    solution = start.to_geodetic(fit.x)[0]
    frame = EnuFrame(solution)
    b = np.empty((len(images), 2, 3))
    for k in range(3):
        step = np.zeros(3)
        step[k] = STEP_M
        plus = predicted(sensors, images, frame.to_geodetic(step)[0])
        minus = predicted(sensors, images, frame.to_geodetic(-step)[0])
        b[:, :, k] = (plus - minus) / (2 * STEP_M)
    w_solution = np.array([weights(sensors[i], solution, c) for i, c in zip(images, cm)])
    # W was held at the start; this is its minimiser because A (so W) does not vary with X here
    np.testing.assert_allclose(w_solution, w, rtol=1e-12)
    covariance = np.linalg.inv(np.einsum("nji,njk,nkl->il", b, w, b))
    residual = x - predicted(sensors, images, solution)
    chi_square = float(np.einsum("ni,nij,nj->", residual, w, residual))
    return solution, frame, covariance, residual, chi_square


def ragged_block():
    """30 points of the 5-image RPC block, each keeping a random 2..5 of its images, rows shuffled."""
    block, truth = rpc_block(30, n_images=5, seed=11)
    rng = np.random.default_rng(5)
    keep = np.zeros(len(block), dtype=bool)
    for point in range(block.n_points):
        rows = np.nonzero(block.point_index == point)[0]
        keep[rng.choice(rows, size=rng.integers(2, 6), replace=False)] = True
    rows = rng.permutation(np.nonzero(keep)[0])
    observations = BatchObservations(
        block.sensors, block.point_index[rows], block.image_index[rows], block.measurements[rows],
        block.measurement_covariances[rows], image_ids=block.image_ids,
    )
    return observations, truth


def oracle_solutions(observations, truth):
    """:func:`oracle_point` of every point: (rows, solution, frame, C^g, residuals, chi^2)."""
    out = []
    for point in range(observations.n_points):
        rows = np.nonzero(observations.point_index == point)[0]
        # start ~30 m off the truth: the minimiser, not the start, is compared
        start = truth[point] + np.array([3e-4, -2e-4, 20.0])
        out.append((rows, *oracle_point(observations.sensors, observations.image_index[rows],
                                        observations.measurements[rows], observations.measurement_covariances[rows], start)))
    return out


@pytest.fixture(scope="module")
def ragged():
    return ragged_block()


@pytest.fixture(scope="module")
def oracle(ragged):
    return oracle_solutions(*ragged)


def test_oracle_ce90_closed_forms():
    """The oracle's CE90 against its two closed forms: circular and (nearly) one-dimensional."""
    assert ce90(np.diag([4.0, 4.0])) == pytest.approx(2.0 * np.sqrt(-2.0 * np.log(0.1)), rel=1e-10)
    assert ce90(np.diag([1e-12, 9.0])) == pytest.approx(3.0 * stats.norm.ppf(0.95), rel=1e-5)
    rotation = np.array([[0.6, -0.8], [0.8, 0.6]])
    assert ce90(rotation @ np.diag([1.0, 5.0]) @ rotation.T) == pytest.approx(ce90(np.diag([1.0, 5.0])), rel=1e-10)


@pytest.mark.parametrize("numba", ["1", "0"])
def test_batch_matches_oracle(monkeypatch, ragged, oracle, numba):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", numba)
    observations, _ = ragged
    result = geoposition_many(observations)
    points = result.points
    assert np.all(points["status"] == "ok")
    counts = np.bincount(observations.point_index)
    assert set(counts) == {2, 3, 4, 5}
    for point, (rows, solution, frame, covariance, residual, chi_square) in enumerate(oracle):
        got = points[point]
        n = len(rows)
        assert got["n_images"] == n
        # the batch's point in the oracle's ENU frame at the oracle's solution
        offset = frame.from_geodetic(got["point_geodetic"])[0]
        assert np.linalg.norm(offset) < 1e-6, (point, offset)
        # C^g: whitened by the oracle's Cholesky factor it must be the identity
        inverse_root = np.linalg.inv(np.linalg.cholesky(covariance))
        whitened = inverse_root @ got["covariance_enu"] @ inverse_root.T
        assert np.abs(whitened - np.eye(3)).max() < 1e-6, (point, whitened)
        assert got["sigmas_enu"] == pytest.approx(np.sqrt(np.diag(covariance)), rel=1e-6)
        assert got["ce90"] == pytest.approx(ce90(covariance[:2, :2]), rel=1e-6)
        assert got["le90"] == pytest.approx(stats.norm.ppf(0.95) * np.sqrt(covariance[2, 2]), rel=1e-6)
        assert got["dof"] == 2 * n - 3
        assert got["chi_square"] == pytest.approx(chi_square, rel=1e-6, abs=1e-9)
        assert got["reference_variance"] == pytest.approx(chi_square / (2 * n - 3), rel=1e-6, abs=1e-9)
        np.testing.assert_allclose(result.observations["residual"][rows], residual, rtol=0, atol=1e-5)
        assert np.all(result.observations["point"][rows] == point)


def _realisations(sensors, images, truth_llh, cm, n, rng, scale=1.0):
    """n noisy measurement sets of one point: x_i = g_i(X) + L_i z, L_i L_i' = W_i^-1."""
    x0 = predicted(sensors, images, truth_llh)
    roots = np.array([np.linalg.cholesky(scale * np.linalg.inv(weights(sensors[i], truth_llh, c))) for i, c in zip(images, cm)])
    noise = np.einsum("nij,knj->kni", roots, rng.standard_normal((n, len(images), 2)))
    return x0[None] + noise


def coverage_run(draw_scale=1.0):
    """Errors (truth - estimate, ENU m), their d^2 in covariance_enu, and the batch's points, for
    N_REALISATIONS noisy measurement sets of one point in each of two geometries."""
    block, _ = rpc_block(1, n_images=5, seed=3)
    sensors = block.sensors
    truth = np.array([-117.503, 36.004, 1650.0])
    cm = block.measurement_covariances[0]
    rng = np.random.default_rng(2026)
    point_index, image_index, measurements = [], [], []
    for g, images in enumerate(GEOMETRIES):
        x = _realisations(sensors, images, truth, np.repeat(cm[None], len(images), 0), N_REALISATIONS, rng, draw_scale)
        point_index.append(np.repeat(np.arange(N_REALISATIONS) + g * N_REALISATIONS, len(images)))
        image_index.append(np.tile(images, N_REALISATIONS))
        measurements.append(x.reshape(-1, 2))
    image_index = np.concatenate(image_index)
    observations = BatchObservations(sensors, np.concatenate(point_index), image_index, np.concatenate(measurements),
                                     np.repeat(cm[None], len(image_index), 0))
    points = geoposition_many(observations).points
    frame = EnuFrame(truth)  # errors of metres: the frame at the truth is the frame at each estimate to ~1e-6 rad
    errors = -frame.from_geodetic(points["point_geodetic"])
    d2 = np.einsum("ki,kij,kj->k", errors, np.linalg.inv(points["covariance_enu"]), errors)
    return errors, d2, points


@pytest.mark.parametrize("numba", ["1", "0"])
def test_monte_carlo_coverage(monkeypatch, numba):
    """The batch's covariance_enu, CE90 and LE90 describe its own errors: d^2 ~ chi-square(3)
    (mean within 4 standard errors, KS p > 1e-3), 90% inside CE90 and LE90 (4 binomial sigmas)."""
    monkeypatch.setenv("GTSAM_MIG_NUMBA", numba)
    errors, d2, points = coverage_run()
    assert np.all(points["status"] == "ok")
    for g in range(len(GEOMETRIES)):
        mine = slice(g * N_REALISATIONS, (g + 1) * N_REALISATIONS)
        assert abs(d2[mine].mean() - 3.0) < 4.0 * np.sqrt(6.0 / N_REALISATIONS), (g, d2[mine].mean())
        assert stats.kstest(d2[mine], stats.chi2(3).cdf).pvalue > 1e-3
        tolerance = 4.0 * np.sqrt(0.9 * 0.1 / N_REALISATIONS)
        inside_ce90 = np.linalg.norm(errors[mine, :2], axis=1) <= points["ce90"][mine]
        inside_le90 = np.abs(errors[mine, 2]) <= points["le90"][mine]
        assert abs(inside_ce90.mean() - 0.9) < tolerance, (g, inside_ce90.mean())
        assert abs(inside_le90.mean() - 0.9) < tolerance, (g, inside_le90.mean())
