"""MIG and bundle adjustment on Mars: the three CTX images of tests/data/ctx_syrtis (SOURCE.txt) and
their ISIS control network, and a simulated version of it whose truth is known."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.cli.main import main
from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.io.control_network_observations import (
    local_to_frame_rotations,
    network_images,
    read_network_images,
    surface_prior,
)
from gtsam_mig.io.isis_controlnet import ControlNetwork, read_control_network, write_control_network
from gtsam_mig.io.network_bundle import (
    HEIGHT_SIGMA,
    adjust_network,
    locate_network_points,
    parse_parameter_set,
    write_network_outputs,
)
from gtsam_mig.plumbing.errors import InputError, OutsideImageError
from gtsam_mig.sensors.csm_linescan import N_PARAMETERS
from gtsam_mig.sensors.parameter_subset import ParameterSubset

CTX = Path(__file__).parent / "data" / "ctx_syrtis"
ISDS = sorted(CTX.glob("*.json"))


@pytest.fixture(scope="module")
def images():
    return read_network_images(CTX / "controlnet.net", ISDS)


@pytest.fixture(scope="module")
def adjustment(images):
    return adjust_network(images)


def test_the_table_follows_the_network(images):
    network = images.network
    assert len(images.image_index) == network.n_measures == 930
    assert [n[:3] for n in images.names] == ["P15", "P17", "G21"]
    labels = images.view_sets()
    assert {s: labels.count(s) for s in set(labels)} == {"P15+P17": 285, "P15+G21": 132, "P15+P17+G21": 32}
    point, measure = 17, 1
    row = sum(len(p.measures) for p in network.points[:point]) + measure
    k = int(np.flatnonzero(images.measure_row == row)[0])
    m = network.points[point].measures[measure]
    np.testing.assert_array_equal(images.pixels[k], [m.sample - 0.5, m.line - 0.5])  # CSM = ISIS - 0.5
    assert images.serial_numbers[images.image_index[k]] == m.serial_number and images.point_index[k] == point


def test_surface_prior_is_vertical_at_each_point(images):
    points = images.apriori_points()[[0, 200, 400]]
    frame = LocalFrame(images.apriori_points().mean(axis=0), images.body)
    _, covariances = surface_prior(frame, points, 1000.0, 50.0)
    for x, c in zip(points, covariances):
        normal = LocalFrame(x, images.body)
        up = frame.from_ecef(normal.to_ecef([0.0, 0.0, 1.0])) - frame.from_ecef(x)
        assert up @ c @ up == pytest.approx(50.0**2, rel=1e-6)
    rotations = local_to_frame_rotations(frame, points)
    np.testing.assert_allclose(
        rotations @ np.transpose(rotations, (0, 2, 1)), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-9
    )


def test_a_parameter_subset_is_columns_and_blocks_of_the_model(images):
    model = images.models[2]
    active = ParameterSubset(model, [0, 6, 15])
    ground = images.apriori_points()[images.point_index[images.image_index == 2][:4]]
    p = np.array([3.0, -2.0, 5.0])
    full = np.zeros(N_PARAMETERS)
    full[[0, 6, 15]] = p
    projection, reference = active.project(ground, p), model.project(ground, full)
    np.testing.assert_array_equal(projection.image, reference.image)
    np.testing.assert_array_equal(projection.sensor_partials, reference.sensor_partials[:, :, [0, 6, 15]])
    np.testing.assert_array_equal(
        active.parameter_covariance, model.parameter_covariance[np.ix_([0, 6, 15], [0, 6, 15])]
    )
    # the partials against central differences of the wrapped model's image
    h = 1e-2
    numeric = np.stack(
        [
            (active.ground_to_image(ground, p + h * e) - active.ground_to_image(ground, p - h * e)) / (2 * h)
            for e in np.eye(3)
        ],
        axis=2,
    )
    np.testing.assert_allclose(projection.sensor_partials, numeric, atol=1e-6)
    np.testing.assert_allclose(active.full_covariance(np.eye(3))[np.ix_([0, 6, 15], [0, 6, 15])], np.eye(3))
    for bad in ([0, 0], [16], [-1], [[0, 1]]):
        with pytest.raises(InputError):
            ParameterSubset(model, bad)
    assert parse_parameter_set("position-attitude") == (0, 1, 2, 6, 7, 8)
    assert parse_parameter_set("0,3,15") == (0, 3, 15)
    for bad in ("0,16", "1,1", "orbit"):
        with pytest.raises(InputError):
            parse_parameter_set(bad)


def test_mig_of_control_points_folds_the_csm_covariance_in(images):
    # a 3-view, a P15+G21 and a P15+P17 point: GTSAM MIG equals the vectorised batch MIG
    labels = images.view_sets()
    chosen = [labels.index("P15+P17+G21"), labels.index("P15+G21"), labels.index("P15+P17")]
    batch = locate_network_points(images, 0.5, chosen)
    assert np.all(batch.ok)
    for k, j in enumerate(chosen[:2]):
        result = geoposition(images.point_observations(j, 0.5), initial=images.apriori_points()[j])
        np.testing.assert_allclose(batch.points["point_ecef"][k], result.point_ecef, atol=1e-3)
        np.testing.assert_allclose(batch.points["covariance_enu"][k], result.covariance_enu, rtol=1e-4, atol=1e-6)
    # the usgscsm prior (~1 px) dominates the 0.5 px measurements: without it the points look far better
    exact = images.with_models([m.with_parameters(m.parameters, np.zeros((16, 16))) for m in images.models])
    measured_only = locate_network_points(exact, 0.5, chosen)
    assert np.all(batch.points["le90"] > 1.5 * measured_only.points["le90"])
    # 0.4 degrees of convergence: the P15+P17 point's height is kilometres, G21's 19 degrees give ~100 m
    assert batch.points["le90"][2] > 1000.0
    assert batch.points["le90"][1] < 200.0


def test_residual_rms_drops_and_parameters_stay_near_their_prior(adjustment):
    before, after = adjustment.rms_before(), adjustment.rms_after()
    assert np.all(after < before) and np.all(after < 0.4)
    assert np.all(before.max(axis=1) > 1.4)  # 1.5-4 px at the a-priori points
    assert adjustment.solution.converged
    assert 0.15 < adjustment.solution.reference_variance < 0.4  # 0.5 px is pessimistic: ~0.25 px registration
    table = adjustment.parameter_table()
    assert len(table) == 3 * N_PARAMETERS
    assert max(abs(r["prior_sigmas"]) for r in table) < 3.0  # every correction within 3 sigma of usgscsm's prior


def test_two_view_p15_p17_heights_are_the_height_prior(adjustment):
    by_set = adjustment.accuracy_by_view_set()
    assert by_set["P15+P17"]["median_le90_m"] > 4 * by_set["P15+P17+G21"]["median_le90_m"]
    # the 0.4 degree pair adds almost nothing to the DEM's 75 m: LE90 is the prior's 1.645 x 75 m
    assert by_set["P15+P17"]["median_le90_m"] == pytest.approx(stats.norm.ppf(0.95) * HEIGHT_SIGMA, rel=0.03)
    assert by_set["P15+G21"]["median_le90_m"] < 40.0


def test_the_written_network_reads_back_adjusted(adjustment, tmp_path):
    paths = write_network_outputs(adjustment, tmp_path)
    network = read_control_network(paths["network"])
    np.testing.assert_allclose(network.adjusted_points(), adjustment.points_ecef(), atol=1e-6)
    np.testing.assert_allclose(network.adjusted_covariances(), adjustment.covariances_ecef(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(network.apriori_points(), adjustment.images.apriori_points())
    residuals = np.array([[m.sample_residual, m.line_residual] for p in network.points for m in p.measures])
    np.testing.assert_allclose(residuals[adjustment.images.measure_row], adjustment.solution.residuals(), atol=1e-12)
    rows = (tmp_path / "points.csv").read_text().splitlines()
    assert len(rows) == 450 and rows[0].startswith("point_id,kind,lon,lat,height")
    geojson = json.loads(paths["points_geojson"].read_text())
    assert "Mars" in geojson["crs"]["properties"]["name"]
    lon, lat, _ = geojson["features"][0]["geometry"]["coordinates"]
    assert 73.0 < lon < 75.0 and 17.0 < lat < 24.0
    summary = json.loads(paths["summary"].read_text())
    assert summary["body"].startswith("Mars") and len(summary["images"]) == 3


def _subnetwork(network: ControlNetwork, points) -> ControlNetwork:
    return ControlNetwork(network.header, tuple(network.points[j] for j in points))


def test_bundle_network_command(images, tmp_path, capsys):
    labels = images.view_sets()
    chosen = [
        j for s in ("P15+P17+G21", "P15+G21", "P15+P17") for j in [i for i, x in enumerate(labels) if x == s][:10]
    ]
    path = write_control_network(tmp_path / "small.net", _subnetwork(images.network, chosen))
    out = tmp_path / "out"
    code = main(
        [
            "bundle-network",
            str(path),
            "--isd",
            *map(str, ISDS),
            "--out",
            str(out),
            "--height-sigma",
            "50",
            "--parameters",
            "position-attitude",
            "--mig",
            "--json",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["settings"]["height_sigma"] == 50.0 and summary["points"] == 30
    assert len(summary["adjusted_parameters"]) == 6
    assert sum(row["located"] for row in summary["mig"].values()) == 30
    assert len((out / "mig_points.csv").read_text().splitlines()) == 31
    assert {p.name for p in out.iterdir()} >= {
        "SYRTIS_MAJOR_CTX_adjusted.net",
        "points.csv",
        "points.geojson",
        "summary.json",
    }
    assert main(["bundle-network", str(path), "--isd", str(ISDS[0]), "--out", str(out)]) == 2  # an image without ISD


def test_simulated_network_covariances_are_honest(images):
    """Measurements made through the ISDs from known points, parameters drawn from usgscsm's prior,
    0.5 px noise, a-priori points on the reference image's ray at a height drawn from the height
    prior (their horizontal error is then a few pixels, well inside the 1 km horizontal prior):
    the adjusted points' errors follow their covariances (chi-square 3 per point; CE90 / LE90 coverage)."""
    rng = np.random.default_rng(20261219)
    labels = images.view_sets()
    chosen = [j for s in ("P15+P17+G21", "P15+G21", "P15+P17") for j in [i for i, x in enumerate(labels) if x == s][:8]]
    network = _subnetwork(images.network, chosen)
    truth = network.apriori_points()
    models = dict(zip(images.serial_numbers, images.models))
    names = dict(zip(images.serial_numbers, images.names))
    sigma, horizontal, vertical, trials = 0.5, 1000.0, 75.0, 30
    frames = [LocalFrame(x, images.body) for x in truth]
    chi_square, inside_ce, inside_le, parameter_chi_square = [], [], [], []
    for _ in range(trials):
        perturbations = {
            s: np.linalg.cholesky(m.parameter_covariance) @ rng.standard_normal(N_PARAMETERS) for s, m in models.items()
        }
        pixels = {}  # (point, measure) -> ISIS pixel, each image's points projected at once
        for serial, model in models.items():
            rows = [
                (k, i)
                for k, point in enumerate(network.points)
                for i, m in enumerate(point.measures)
                if m.serial_number == serial
            ]
            exact = model.ground_to_image(truth[[k for k, _ in rows]], perturbations[serial])
            noisy = exact + sigma * rng.standard_normal(exact.shape) + 0.5
            pixels.update({row: pixel for row, pixel in zip(rows, noisy)})
        # the a-priori points as ISIS makes them: the reference (P15) measure's ray, nominal camera,
        # met with a DEM whose height error is drawn from the height prior
        reference = models[network.points[0].measures[0].serial_number]
        heights = np.array([f.origin_lonlath[2] for f in frames]) + vertical * rng.standard_normal(len(truth))
        points = []
        for k, point in enumerate(network.points):
            measures = tuple(
                dataclasses.replace(m, sample=float(pixels[k, i][0]), line=float(pixels[k, i][1]))
                for i, m in enumerate(point.measures)
            )
            start = reference.image_to_ground(pixels[k, 0] - 0.5, heights[k])
            points.append(
                dataclasses.replace(
                    point,
                    apriori_x=float(start[0]),
                    apriori_y=float(start[1]),
                    apriori_z=float(start[2]),
                    measures=measures,
                )
            )
        simulated = network_images(ControlNetwork(network.header, tuple(points)), models, names)
        problem = simulated.bundle_problem(sigma, vertical, horizontal)
        solution = solve_bundle(problem)
        error = solution.points - problem.frame.from_ecef(truth)
        covariance = solution.point_covariances()
        chi_square.append(np.einsum("pi,pij,pj->p", error, np.linalg.inv(covariance), error))
        for i, serial in enumerate(simulated.serial_numbers):
            miss = solution.parameters[i] - perturbations[serial]
            parameter_chi_square.append(miss @ np.linalg.solve(solution.parameter_covariance(i), miss))
        rotations = local_to_frame_rotations(problem.frame, truth)
        local_error = np.einsum("pji,pj->pi", rotations, error)
        local_cov = np.transpose(rotations, (0, 2, 1)) @ covariance @ rotations
        le90 = stats.norm.ppf(0.95) * np.sqrt(local_cov[:, 2, 2])
        inside_le.append(np.abs(local_error[:, 2]) <= le90)
        ce90 = np.array([accuracy.ce90(c[:2, :2]) for c in local_cov])
        inside_ce.append(np.linalg.norm(local_error[:, :2], axis=1) <= ce90)
    chi_square = np.array(chi_square)
    print(
        f"chi-square mean {chi_square.mean():.3f} (3), parameters {np.mean(parameter_chi_square):.2f} (16), "
        f"LE90 coverage {np.mean(inside_le):.3f}, CE90 {np.mean(inside_ce):.3f}"
    )
    trial_means = chi_square.mean(axis=1)  # independent across trials (within one the points share parameters)
    standard_error = trial_means.std(ddof=1) / np.sqrt(trials)
    assert abs(trial_means.mean() - 3.0) < 4 * standard_error + 0.1
    # coverage of one point per view set per trial: independent draws, binomial bounds
    for column in (0, 8, 16):
        for inside in (inside_le, inside_ce):
            hits = int(np.sum(np.array(inside)[:, column]))
            assert stats.binom.cdf(hits, trials, 0.9) > 1e-3 and stats.binom.sf(hits - 1, trials, 0.9) > 1e-3
    # the images' 16 parameters: chi-square(16) each; the three images of a trial share its points
    parameter_means = np.array(parameter_chi_square).reshape(trials, 3).mean(axis=1)
    assert abs(parameter_means.mean() - 16.0) < 4 * parameter_means.std(ddof=1) / np.sqrt(trials) + 0.5
    for inside in (inside_le, inside_ce):
        assert 0.8 < np.array(inside).mean() < 0.97  # pooled (correlated within a trial: loose bounds)


def test_a_start_outside_the_image_is_adjusted_in(images):
    """A measured point lies inside its images, but the start (or an iterate) may project past an
    edge: the models of the adjustment do not refuse it (a model reading the ISD does)."""
    p15 = np.flatnonzero(images.image_index == 0)
    edge = int(p15[np.argmin(images.pixels[p15, 0])])  # the P15 measure nearest the first sample
    j = int(images.point_index[edge])
    model = images.models[0]
    height = LocalFrame(images.apriori_points()[j], images.body).origin_lonlath[2]
    outside = model.image_to_ground([-2.0, images.pixels[edge, 1]], height)  # 2 px left of the image
    with pytest.raises(OutsideImageError):
        model.ground_to_image(outside)
    np.testing.assert_allclose(
        model.with_bounds_check(False).ground_to_image(outside), [-2.0, images.pixels[edge, 1]], atol=1e-6
    )
    labels = images.view_sets()
    others = [k for k in range(images.n_points) if labels[k] == labels[j] and k != j][:12]
    start = dict(zip(("apriori_x", "apriori_y", "apriori_z"), map(float, outside)))
    points = [dataclasses.replace(images.network.points[j], **start)] + [images.network.points[k] for k in others]
    moved = network_images(
        ControlNetwork(images.network.header, tuple(points)),
        dict(zip(images.serial_numbers, images.models)),
        dict(zip(images.serial_numbers, images.names)),
    )
    solution = solve_bundle(moved.bundle_problem(0.5, HEIGHT_SIGMA, 1000.0))
    assert solution.converged
    rows = moved.point_index == 0
    assert np.all(np.abs(solution.residuals()[rows]) < 2.0)  # from 26 px at the start


def test_bad_inputs_are_refused(images):
    with pytest.raises(InputError, match="pixel_sigma"):
        images.measurement_covariances(0.0)
    with pytest.raises(InputError, match="height_sigma"):
        images.bundle_problem(0.5, -1.0, 1000.0)
    with pytest.raises(InputError, match="point index"):
        images.point_observations(images.n_points, 0.5)
    with pytest.raises(InputError, match="no sensor model"):
        network_images(images.network, {}, {})
    with pytest.raises(InputError, match="models for"):
        images.with_models(images.models[:2])


def test_the_command_line_defaults_are_the_adjustments():
    """bundle-network's parser names the defaults itself (so that --help imports no estimator)."""
    from gtsam_mig.cli import planetary
    from gtsam_mig.io import network_bundle

    assert (planetary.PIXEL_SIGMA, planetary.HEIGHT_SIGMA, planetary.HORIZONTAL_SIGMA) == (
        network_bundle.PIXEL_SIGMA, network_bundle.HEIGHT_SIGMA, network_bundle.HORIZONTAL_SIGMA)
    assert planetary.PARAMETER_SET_NAMES == tuple(network_bundle.PARAMETER_SETS)
