"""The compiled route's fused finish() (kernels.solution_records) gives the numbers of the kernels
and numpy statements it replaces.

finish() writes the covariances, statistics and row diagnostics of the compiled route in one
pass straight into the records; its general form (kernels.point_covariances, numpy copies into
the records and snooping.block_statistics) stays as the fallback for a W^-1 that is not positive
definite. Here the fused kernel is held to those forms on random inputs -- bit for bit where
they are the same operations (C^g and all that follows from it, CE90 as accuracy.ce90_many, the
residuals), to rounding where numpy's statistics are a different sum -- and whole batches
(ragged, failing points, rejections, points whose condition number needs the eigenvalues, a UTM
result frame: pyproj's solution frames) to the general form. (Bit for bit against the compiled
route of main, 10e1c45: /work/notes/fusedfinish_README.md.)
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from batch_blocks import ragged_rpc_block, subsets_of_testbed

from gtsam_mig.estimation import accuracy, snooping
from gtsam_mig.estimation.batch import chunk, geoposition_many, kernels
from gtsam_mig.estimation.batch.results import OBSERVATION_DTYPE, POINT_DTYPE
from gtsam_mig.estimation.mig import SIGMA_TOLERANCE


def random_chunk(rng: np.random.Generator, n_points: int = 60):
    """A chunk's packed linearisation (rows shuffled, W^-1 positive definite) with, per point, its
    rows, N^-1 of an SPD N, B'W f, chi^2, a rotation M and a Jacobian J."""
    counts = rng.integers(2, 7, n_points)
    starts = np.concatenate([[0], np.cumsum(counts)])
    m = int(starts[-1])
    linearisation = rng.normal(size=(m + 7, 20))
    sigma = rng.uniform(0.2, 3.0, (m + 7, 2))
    rho = rng.uniform(-0.8, 0.8, m + 7)
    linearisation[:, 8], linearisation[:, 11] = sigma[:, 0] ** 2, sigma[:, 1] ** 2
    linearisation[:, 9] = linearisation[:, 10] = rho * sigma[:, 0] * sigma[:, 1]
    rows = rng.permutation(m + 7)[:m]  # not every row, in no order
    a = rng.normal(size=(n_points, 3, 3))
    normal = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3)
    inverse = np.linalg.inv(normal)
    gradient = 1e-4 * rng.normal(size=(n_points, 3))
    chi_square = rng.uniform(0.0, 20.0, n_points)
    to_solution = np.linalg.qr(rng.normal(size=(n_points, 3, 3)))[0]
    jacobian = rng.normal(size=(n_points, 3, 3))
    return linearisation, rows, starts, inverse, gradient, normal, chi_square, to_solution, jacobian


def general_form(linearisation, rows, starts, inverse, gradient, normal, chi_square, to_solution, jacobian,
                 step_tolerance):
    """finish()'s general form of the records: kernels.point_covariances and finish()'s numpy
    statements, and the rows' statistics by snooping.block_statistics' numpy form, with B C^g B'
    and the standardized residuals summed in _row_diagnostics' order."""
    covariance, step, in_sigmas, covariance_enu, covariance_crs = kernels.point_covariances(
        inverse, gradient, normal, to_solution, jacobian)
    horizontal = covariance_enu[:, :2, :2]
    dof = 2 * np.diff(starts) - 3
    points = {
        "covariance": covariance_crs, "covariance_enu": covariance_enu,
        "sigmas_enu": np.sqrt(np.diagonal(covariance_enu, axis1=1, axis2=2)), "ce90": accuracy.ce90_many(horizontal),
        "ce90_circular": accuracy.CE90_CIRCULAR_FACTOR * np.sqrt(0.5 * np.trace(horizontal, axis1=1, axis2=2)),
        "le90": accuracy.LE90_FACTOR * np.sqrt(covariance_enu[:, 2, 2]), "chi_square": chi_square, "dof": dof,
        "reference_variance": chi_square / dof,
        "converged": (step <= step_tolerance) | (in_sigmas <= SIGMA_TOLERANCE), "remaining_correction": step,
        "identifiable": dof > 2,
    }
    w = linearisation[rows]
    b, image_covariance = w[:, 2:8].reshape(-1, 2, 3), w[:, 8:12].reshape(-1, 2, 2)
    c = covariance[np.repeat(np.arange(len(inverse)), np.diff(starts))]
    u = [[b[:, i, 0] * c[:, 0, j] + b[:, i, 1] * c[:, 1, j] + b[:, i, 2] * c[:, 2, j] for j in range(3)]
         for i in range(2)]  # B C^g, then (B C^g) B'
    explained = np.stack([np.stack([u[i][0] * b[:, k, 0] + u[i][1] * b[:, k, 1] + u[i][2] * b[:, k, 2]
                                    for k in range(2)], axis=1) for i in range(2)], axis=1)
    residuals = -w[:, :2]
    diagonal, explained_diagonal = (np.diagonal(a, axis1=1, axis2=2) for a in (image_covariance, explained))
    standardized = residuals / np.sqrt(np.maximum(diagonal - explained_diagonal, 1e-15 * diagonal))
    statistics = snooping.block_statistics(residuals, image_covariance, explained)
    worst = np.array([starts[k] + np.argmax(statistics.statistic[starts[k]:starts[k + 1]])
                      for k in range(len(inverse))])
    points.update(worst_observation=rows[worst], worst_statistic=statistics.statistic[worst],
                  worst_p_value=statistics.p_value[worst])
    observations = {"residual": residuals, "standardized_residual": standardized, "statistic": statistics.statistic,
                    "statistic_dof": statistics.dof, "p_value": statistics.p_value,
                    "redundancy": statistics.redundancy}
    return points, observations


#: Fields that numpy's statistics give to rounding (a different sum), not bit for bit.
ROUNDED = {"statistic", "p_value", "redundancy", "worst_statistic", "worst_p_value"}


def fused(linearisation, rows, starts, points, inverse, gradient, normal, chi_square, to_solution, jacobian,
          solution, step_tolerance, out, rows_out):
    return kernels.solution_records(
        linearisation, rows, starts, points, inverse, gradient, normal, chi_square, to_solution, jacobian, *solution,
        step_tolerance, SIGMA_TOLERANCE, accuracy.circular_error_coefficients(0.9), accuracy.CE90_CIRCULAR_FACTOR,
        accuracy.LE90_FACTOR,
        tuple(out[name] for name in kernels.RECORD_POINT_FIELDS), tuple(rows_out[name] for name in kernels.RECORD_ROW_FIELDS))


def test_solution_records_are_the_general_forms_numbers(monkeypatch):
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "0")  # block_statistics' numpy form (the kernels run compiled)
    rng = np.random.default_rng(11)
    linearisation, rows, starts, inverse, gradient, normal, chi_square, to_solution, jacobian = random_chunk(rng)
    n = len(inverse)
    solution = tuple(rng.normal(size=(n, 3)) for _ in range(3))
    points = np.sort(rng.permutation(n + 9)[:n])  # the records of some points of a larger chunk
    out, rows_out = np.zeros(n + 9, POINT_DTYPE), np.zeros(len(linearisation), OBSERVATION_DTYPE)
    step_tolerance = float(np.median(np.linalg.norm(np.einsum("kij,kj->ki", inverse, gradient), axis=1)))
    before = linearisation.copy()
    assert fused(linearisation, rows, starts, points, inverse, gradient, normal, chi_square, to_solution, jacobian,
                 solution, step_tolerance, out, rows_out)
    assert np.array_equal(linearisation, before)  # read only
    expected_points, expected_rows = general_form(
        linearisation, rows, starts, inverse, gradient, normal, chi_square, to_solution, jacobian, step_tolerance)
    for name, values in zip(("point", "point_geodetic", "point_ecef"), solution):
        assert np.array_equal(out[name][points], values), name
    for records, expected in ((out[points], expected_points), (rows_out[rows], expected_rows)):
        for name, values in expected.items():
            if name in ROUNDED:
                np.testing.assert_allclose(records[name], values, rtol=1e-12, atol=1e-14, err_msg=name)
            else:
                assert np.array_equal(records[name], values.astype(records.dtype[name].base)), name
    assert 0 < out["converged"][points].sum() < n  # both outcomes of the convergence test were taken
    assert len(np.unique(out["worst_observation"][points] - rows[starts[:-1]])) > 1
    assert set(rows_out["statistic_dof"][rows]) == {0, 1, 2}  # each of the p-value's closed forms
    # the records of other points and rows are left as they were
    others = np.setdiff1d(np.arange(n + 9), points)
    assert not np.any(out[others].view(np.uint8))
    assert not np.any(np.delete(rows_out, rows).view(np.uint8))


def test_solution_records_report_a_covariance_that_is_not_positive_definite():
    rng = np.random.default_rng(12)
    linearisation, rows, starts, inverse, gradient, normal, chi_square, to_solution, jacobian = random_chunk(rng, 10)
    linearisation[rows[starts[4] + 1], 11] = -1.0  # a negative variance
    out, rows_out = np.zeros(10, POINT_DTYPE), np.zeros(len(linearisation), OBSERVATION_DTYPE)
    solution = tuple(np.zeros((10, 3)) for _ in range(3))
    assert not fused(linearisation, rows, starts, np.arange(10), inverse, gradient, normal, chi_square, to_solution,
                     jacobian, solution, 1e-6, out, rows_out)
    linearisation[rows[starts[4] + 1], 11] = 2.0
    assert fused(linearisation, rows, starts, np.arange(10), inverse, gradient, normal, chi_square, to_solution,
                 jacobian, solution, 1e-6, out, rows_out)


def test_ce90_is_ce90_many_bit_for_bit():
    """The records' CE90 (kernels._ce90_argument and _chebyshev_series) against accuracy.ce90_many,
    also where its eigenvalues need numpy's maximum and clip: singular, zero, asymmetric, indefinite,
    NaN and infinite covariances, and more values than one block of the series."""
    rng = np.random.default_rng(13)
    a = rng.normal(size=(300, 2, 2)) * np.exp(3.0 * rng.normal(size=(300, 1, 1)))
    covariances = a @ np.swapaxes(a, 1, 2)
    covariances[:20, 0, 1] += 1e-3 * rng.normal(size=20)
    covariances[20:25] = 0.0
    covariances[25:30] = np.diag([0.0, 2.0])
    covariances[30:35] = np.diag([3.0, 3.0])
    covariances[35:40, 1, 1] = -1.0
    covariances[40:45, 0, 0] = np.nan
    covariances[45:50, 0, 0] = np.inf
    argument, scale = np.array([kernels._ce90_argument(c[0, 0], c[0, 1], c[1, 0], c[1, 1]) for c in covariances]).T
    series = np.empty(len(covariances))
    kernels._chebyshev_series(argument, accuracy.circular_error_coefficients(0.9), series)
    with np.errstate(invalid="ignore"):
        expected = accuracy.ce90_many(covariances)
    assert np.array_equal(scale * series, expected, equal_nan=True)
    assert np.isfinite(expected[:40]).sum() >= 35 and np.isnan(expected[40:50]).all()


@pytest.fixture(scope="module")
def ragged():
    """60 points x 5 RPC images, images dropped to leave 2..5 per point, with bad points and a blunder."""
    return ragged_rpc_block(60, seed=5, keep_seed=8)


def fused_and_general(monkeypatch, batch, **options):
    """geoposition_many on the compiled route with finish()'s fused records, then with its general form."""
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")
    fast = geoposition_many(batch, **options)
    with monkeypatch.context() as patched:
        patched.setattr(chunk._ChunkSolver, "_records", lambda self, *args: False)
        general = geoposition_many(batch, **options)
    return fast, general


def assert_same(fast, general) -> None:
    """Every field of every record identical, but for the rows' statistics (numpy's in the general
    form: to rounding) and what follows from them."""
    for table in ("points", "observations"):
        x, y = getattr(fast, table), getattr(general, table)
        for name in x.dtype.names:
            if name in ROUNDED | {"standardized_residual"}:  # the general form sums B C^g B' by stacked.matmul
                assert np.array_equal(np.isnan(x[name]), np.isnan(y[name])), name
                np.testing.assert_allclose(x[name], y[name], rtol=1e-10, atol=1e-12, err_msg=name)
            else:
                assert np.array_equal(x[name], y[name], equal_nan=x.dtype[name].base.kind == "f"), (table, name)
    assert fast.errors == general.errors


@pytest.mark.parametrize("options", [{"chunk_size": 16}, {"max_rejections": 2}, {}], ids=["chunks", "rejections", "one"])
def test_fused_finish_is_the_general_form(monkeypatch, ragged, options):
    fast, general = fused_and_general(monkeypatch, ragged, **options)
    assert set(fast.points["status"]) > {"ok"}
    assert_same(fast, general)


def test_fused_finish_with_points_that_need_their_eigenvalues(monkeypatch, ragged):
    """max_condition amid the points' condition numbers: some fail finish()'s geometry test (the
    others' records are written as a subset), some are settled only by their eigenvalues."""
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")
    plain = geoposition_many(ragged)
    ok = plain.ok
    condition = []
    for k in np.nonzero(ok)[0]:  # C^g's condition number is B'WB's
        condition.append(np.linalg.cond(plain.points["covariance_enu"][k]))
    limit = float(np.median(condition))
    fast, general = fused_and_general(monkeypatch, ragged, max_condition=limit)
    degenerate = fast.points["status"] == "DegenerateGeometryError"
    assert degenerate.sum() > ok.sum() // 4 and fast.ok.sum() > ok.sum() // 4
    assert_same(fast, general)


def test_fused_finish_in_utm(monkeypatch, testbed):
    """A result frame other than geodetic: the solution frames from pyproj's route."""
    batch = subsets_of_testbed(testbed, seed=3)
    fast, general = fused_and_general(monkeypatch, batch)
    assert np.all(fast.ok)
    assert_same(fast, general)


def test_fused_finish_with_pyprojs_solution_frames(monkeypatch, ragged):
    """Where kernels.solution_frames finds a point near a pole, the solution frames are pyproj's:
    the fused records take them as they take the kernel's (here forced for every chunk)."""
    monkeypatch.setenv("GTSAM_MIG_NUMBA", "1")
    compiled_frames = geoposition_many(ragged, chunk_size=16)
    original = kernels.solution_frames
    monkeypatch.setattr(kernels, "solution_frames", lambda *args: (*original(*args)[:-1], False))
    fast, general = fused_and_general(monkeypatch, ragged, chunk_size=16)
    assert_same(fast, general)
    ok = compiled_frames.ok
    assert np.array_equal(fast.ok, ok) and ok.sum() > 20
    # pyproj's route ran: the same formulas (PROJ's cart), its own frame Jacobians
    assert not np.array_equal(fast.points["covariance"][ok], compiled_frames.points["covariance"][ok])
    for name in ("point", "covariance", "covariance_enu", "ce90", "le90"):
        np.testing.assert_allclose(fast.points[name][ok], compiled_frames.points[name][ok], rtol=1e-9, err_msg=name)
