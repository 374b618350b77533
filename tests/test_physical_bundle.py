"""Physical pushbroom models in ``gtsam-mig bundle``: parameter subsets, fixed images, adjusted ISDs,
the accuracy written back into the adjusted RPCs, and convergence angles."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.cli.main import main
from gtsam_mig.experiments import physical_bundle as pb
from gtsam_mig.geodesy.frames import ECEF, GEODETIC, LocalFrame, transform
from gtsam_mig.geometry.convergence import convergence_angles
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
from gtsam_mig.sensors.dg_isd_writer import adjusted_samples, write_adjusted_isd
from gtsam_mig.sensors.parameter_subset import ParameterSubset, pushbroom_indices
from gtsam_mig.sensors.pushbroom import PARAMETER_STEPS, PushbroomModel

DATA = Path(__file__).resolve().parents[1] / "gtsam_mig" / "data" / "sensors"
TEMPLATE = DATA / "wv1_2017_belgium.xml"


@pytest.fixture(scope="module")
def stack():
    return pb.stack_images()


def test_pushbroom_groups_and_refusals():
    assert pushbroom_indices("attitude") == (9, 10, 11)
    assert pushbroom_indices("attitude + position") == (0, 1, 2, 9, 10, 11)
    assert pushbroom_indices("all") == tuple(range(18))
    with pytest.raises(InputError, match="unknown pushbroom parameter group"):
        pushbroom_indices("attitude+roll")


def test_parameter_subset_partials_and_covariance_are_the_models_columns(stack):
    """A_s by central differences of g(E p_s) equals the subset's partials; C_p,s is C_p's rows and columns."""
    rng = np.random.default_rng(3)
    covariance = rng.normal(size=(18, 18))
    covariance = covariance @ covariance.T
    base = PushbroomModel(stack[0].isd.geometry, parameter_covariance=covariance, reference_height=1700.0)
    indices = (1, 9, 11, 13)
    subset = ParameterSubset(base, indices)
    ground = transform(pb.draw(stack, "attitude", 3, rng).points_lonlath, GEODETIC, ECEF)
    p = np.array([0.5, 2e-6, -1e-6, 1e-7])
    projection = subset.project(ground, p)
    steps = PARAMETER_STEPS[list(indices)]
    for c, h in enumerate(steps):
        e = np.zeros(4)
        e[c] = h
        numeric = (subset.ground_to_image(ground, p + e) - subset.ground_to_image(ground, p - e)) / (2 * h)
        np.testing.assert_allclose(projection.sensor_partials[:, :, c], numeric, rtol=1e-5, atol=1e-6)
    full = np.zeros(18)
    full[list(indices)] = p
    np.testing.assert_allclose(projection.image, base.ground_to_image(ground, full), atol=1e-9)
    np.testing.assert_array_equal(subset.parameter_covariance, covariance[np.ix_(indices, indices)])
    fixed = ParameterSubset(base, ())
    assert fixed.n_parameters == 0 and fixed.project(ground).sensor_partials.shape == (3, 2, 0)
    with pytest.raises(InputError):
        ParameterSubset(base, (1, 1))


def test_convergence_angles_equal_the_angle_between_the_models_rays(stack):
    """From B's null space (the module) against rays built by image-to-ground at two heights (independent)."""
    rng = np.random.default_rng(5)
    sample = pb.draw(stack, "attitude", 4, rng)
    frame = LocalFrame.at(sample.points_lonlath[0], GEODETIC)
    models = [PushbroomModel(im.isd.geometry, reference_height=1700.0) for im in stack]
    b, point_index, image_index, rays = [], [], [], {}
    for j, point in enumerate(sample.points_lonlath):
        enu = frame.from_crs(point, GEODETIC)
        for i, model in enumerate(models):
            native = model.project(transform(point, GEODETIC, ECEF)[None, :]).ground_partials[0]
            b.append(native @ frame.jacobian_to_crs(enu, ECEF))
            point_index.append(j)
            image_index.append(i)
            pixel = model.ground_to_image(transform(point, GEODETIC, ECEF))
            low, high = (frame.from_crs(model.image_to_ground(pixel, h), ECEF) for h in (point[2] - 50, point[2] + 50))
            rays[j, i] = (high - low) / np.linalg.norm(high - low)
    angles = convergence_angles(np.array(b), np.array(point_index), np.array(image_index), len(sample.points_lonlath))
    expected = {}
    for (a, c), median in zip(map(tuple, angles.pairs), angles.pair_median_deg):
        truth = [np.degrees(np.arccos(abs(rays[j, a] @ rays[j, c]))) for j in range(4)]
        expected[a, c] = np.median(truth)
        assert abs(median - expected[a, c]) < 1e-3
    assert len(expected) == 6 and 20 < expected[0, 1] < 60  # a fore/aft pair
    assert np.all(np.isfinite(angles.point_median_deg))


def test_isd_written_from_a_geometry_and_adjusted_reads_back():
    """write_isd of a synthetic image and write_adjusted_isd of a real one: the re-read model equals the
    (adjusted) model to micro-pixels, and the posterior position / attitude covariance comes back."""
    real = read_digitalglobe_isd(TEMPLATE)
    model = real.model()
    p = np.zeros(18)
    p[0:3], p[9:12], p[12:15] = [2.0, -1.0, 0.5], [3e-6, -2e-6, 4e-6], [1e-7, 0.0, -1e-7]
    posterior = np.zeros((18, 18))
    posterior[0:3, 0:3] = [[0.04, 0.01, 0], [0.01, 0.09, 0], [0, 0, 0.01]]
    posterior[9:12, 9:12] = np.diag([1e-12, 4e-12, 2e-12])
    estimated = np.zeros(18, dtype=bool)
    estimated[[0, 1, 2, 9, 10, 11]] = True
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        out = write_adjusted_isd(
            TEMPLATE, Path(folder) / "adjusted.xml", *adjusted_samples(model.geometry, p, posterior, estimated)
        )
        again = read_digitalglobe_isd(out)
        c = real.rpc.coefficients
        ground = transform(
            np.array(
                [
                    [c.lon_offset + dx * c.lon_scale * 0.8, c.lat_offset + dy * c.lat_scale * 0.8, c.height_offset]
                    for dx in (-1, 0, 1)
                    for dy in (-1, 0, 1)
                ]
            ),
            GEODETIC,
            ECEF,
        )
        moved = model.ground_to_image(ground, p) - model.ground_to_image(ground)
        assert np.abs(moved).max() > 3  # the correction matters
        assert np.abs(again.model().ground_to_image(ground) - model.ground_to_image(ground, p)).max() < 1e-4
        np.testing.assert_allclose(
            again.parameter_covariance[0:3, 0:3], posterior[0:3, 0:3], atol=1e-7
        )  # frames at t_ref
        np.testing.assert_allclose(again.parameter_covariance[9:12, 9:12], posterior[9:12, 9:12], rtol=1e-6, atol=1e-17)
        files = pb.write_isd_files(folder, TEMPLATE, (0,))
        synthetic = read_digitalglobe_isd(files[0])
        geometry = pb.stack_images((0,))[0].isd.geometry
        points = transform(
            pb.draw(pb.stack_images((0,)), "attitude", 5, np.random.default_rng(0)).points_lonlath, GEODETIC, ECEF
        )
        assert (
            np.abs(synthetic.model().ground_to_image(points) - PushbroomModel(geometry).ground_to_image(points)).max()
            < 1e-6
        )
        np.testing.assert_allclose(
            np.sqrt(np.diag(synthetic.parameter_covariance))[[0, 1, 2, 9, 10, 11]],
            [pb.POSITION_SIGMA] * 3 + [pb.ATTITUDE_SIGMA] * 3,
            rtol=1e-6,
        )


def test_adjusted_parameters_recover_the_truth_within_their_covariance():
    """A small Monte Carlo (the full one: benchmarks/physical_bundle_coverage.py): over 3 draws x 4 images
    the sum of e' C_post^-1 e is chi^2 with 12 k = 72 dof if the posterior is honest; it must lie within the
    two-sided 0.001 quantiles (39..118: a posterior wrong by a factor 2 in variance, sum ~36 or ~144, fails),
    and the marginal 90% coverage of the 72 parameters within 4 binomial sigmas."""
    coverage = pb.coverage_draws(3, "position+attitude", n_points=10, seed=11)
    dof = coverage.mahalanobis.size * 6
    total = coverage.mahalanobis.sum()
    assert stats.chi2.ppf(0.0005, dof) < total < stats.chi2.ppf(0.9995, dof)
    assert abs(coverage.marginal_rate - 0.9) < 4 * np.sqrt(0.09 / coverage.marginal.size)


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory):
    """Three ISDs (attitude adjusted, the first held fixed) and one RPC image, through the command."""
    folder = tmp_path_factory.mktemp("physical")
    block = pb.write_block(folder / "in", TEMPLATE, n_points=12, seed=2, groups="attitude")
    out = folder / "out"
    args = [
        "bundle",
        *map(str, block.images),
        "--ties",
        str(block.ties),
        "--adjust",
        "attitude",
        "--fixed-image",
        block.images[0].name,
        "--loss",
        "none",
        "--out",
        str(out),
        "--json",
    ]
    import contextlib
    import io

    stream = io.StringIO()
    with contextlib.redirect_stdout(stream):
        assert main(args) == 0
    return block, out, json.loads(stream.getvalue())


def test_bundle_command_adjusts_isd_images_with_a_fixed_one(mixed_run):
    block, out, summary = mixed_run
    models = [s["model"] for s in summary["images"]]
    assert models == ["pushbroom (fixed)", "pushbroom", "pushbroom", "rpc bias"]
    assert summary["fixed_images"] == [block.images[0].name.split(".")[0]]
    assert "parameters" not in summary["images"][0] or summary["images"][0]["parameters"] == []
    names = [p["name"] for p in summary["images"][1]["parameters"]]
    assert names == ["roll", "pitch", "yaw"]
    # the adjusted ISDs re-read equal the adjusted models; the refitted RPCs' fit error is reported
    assert (
        set(summary["isd_check_max_px"]) == {"pair0-aft", "pair1-fwd"}
        and max(summary["isd_check_max_px"].values()) < 1e-3
    )
    for s in summary["images"][1:3]:
        assert not s["rpc_exact"] and 0 <= s["rpc_fit_max_px"] < 0.05
    assert max(summary["rpc_check_max_px"].values()) < 0.05
    fixed_rpc = (out / "pair0-fwd_rpc.txt").read_text()
    assert "ERR_BIAS" in fixed_rpc
    # the fixed image's RPC is the file's own
    from gtsam_mig.sensors.rpc_readers import read_rpc

    original, written = read_rpc(block.images[0]).model, read_rpc(out / "pair0-fwd_rpc.txt").model
    ground = block.points_lonlath
    assert np.abs(original.ground_to_image(ground) - written.ground_to_image(ground)).max() < 1e-9
    adjusted = read_digitalglobe_isd(out / "pair0-aft_isd.xml")
    assert adjusted.rpc is not None and adjusted.rpc.coefficients.err_bias > 0


def test_bundle_command_refuses_what_the_isd_cannot_support(tmp_path, mixed_run, capsys):
    block, _, _ = mixed_run
    base = ["bundle", *map(str, block.images), "--ties", str(block.ties), "--out", str(tmp_path)]
    assert main([*base, "--adjust", "velocity"]) == 2
    assert "no covariance for velocity along, velocity cross, velocity radial" in capsys.readouterr().err
    assert main([*base, "--fixed-image", "nowhere"]) == 2
    assert "--fixed-image 'nowhere' is not among the given images" in capsys.readouterr().err
    from gtsam_mig.imagery.rpc_bundle import image_models
    from gtsam_mig.io.images import load_images

    with pytest.raises(InputError, match="needs DigitalGlobe ISD images"):
        image_models(load_images(block.images[-1:], physical=True), physical="attitude")


def test_convergence_angles_in_the_reports(mixed_run):
    _, out, summary = mixed_run
    pairs = summary["convergence"]["pairs"]
    assert len(pairs) == 6 and all(p["shared_points"] == 12 and 0 < p["median_deg"] < 90 for p in pairs)
    points = np.genfromtxt(out / "points.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    angles = points["convergence_deg"]
    assert np.isclose(np.median(angles), summary["convergence"]["median_of_tie_points_deg"])
    images = np.genfromtxt(out / "images.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    first = [p["median_deg"] for p in pairs if "pair0-fwd" in p["images"][0] or "pair0-fwd" in p["images"][1]]
    assert np.isclose(images["median_convergence_deg"][0], np.median(first))


def test_located_with_the_adjusted_rpcs_accuracy_reproduces_the_adjustments(mixed_run, tmp_path):
    """``gtsam-mig locate`` of a tie point on the adjusted RPCs (their ERR_BIAS / ERR_RAND) against MIG
    with the adjustment's own image covariances A C_p,post A' (full 2 x 2): ERR_BIAS is the RMS per axis of
    that covariance carried to the ground, so the located covariance lies between the two bounded by the
    per-image anisotropy (C_iso = s I with s = (l1 + l2) / 2 satisfies s / l1 C <= C_iso <= s / l2 C), and
    CE90 scales with the square root."""
    from gtsam_mig.estimation.mig import geoposition
    from gtsam_mig.geometry.observations import ImageObservation
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel
    from gtsam_mig.sensors.rpc_readers import read_rpc

    block, out, summary = mixed_run
    ids = [s["image"] for s in summary["images"]][1:]  # the adjusted images (the fixed one has no posterior)
    rows = {s["image"]: s for s in summary["images"]}
    written = {a["image"]: a for a in summary["accuracy_written"]}
    from gtsam_mig.io.tiepoints import read_tiepoints

    ties = read_tiepoints(block.ties)
    first = {
        ties.image_ids[i].split(".")[0]: (ties.pixels[m], ties.sigmas[m, 0])
        for m, i in enumerate(ties.image_index)
        if ties.point_index[m] == 0
    }
    images = []
    own = []
    ratios = []
    for image_id in ids:
        measured, sigma = first[image_id]
        pixel = [float(v) for v in measured]
        rpc_path = out / f"{image_id}_rpc.txt"
        images.append(
            {
                "id": image_id,
                "measurement": pixel,
                "measurement_covariance": (sigma**2 * np.eye(2)).tolist(),
                "sensor": {"type": "rpc", "path": str(rpc_path)},
            }
        )
        model = BiasedRPCModel(read_rpc(rpc_path).model)
        model._covariance = np.array(rows[image_id]["image_covariance_px2"])  # the adjustment's own, anisotropic
        own.append(ImageObservation(model, pixel, sigma**2 * np.eye(2), image_id=image_id))
        ground = np.linalg.eigvalsh(np.array(written[image_id]["image_covariance_ground_m2"]))
        assert np.isclose(written[image_id]["err_bias_m"], np.sqrt(ground.sum() / 2))
        ratios.append((ground.sum() / 2 / ground[1], ground.sum() / 2 / ground[0]))
    document = tmp_path / "p0.json"
    document.write_text(
        json.dumps({"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979", "images": images})
    )
    import contextlib
    import io

    stream = io.StringIO()
    with contextlib.redirect_stdout(stream):
        assert main(["locate", str(document), "--json"]) in (0, None)
    located = json.loads(stream.getvalue())["ce90"]
    reference = geoposition(own).ce90
    low, high = min(r[0] for r in ratios), max(r[1] for r in ratios)
    assert np.sqrt(low) * reference * 0.999 <= located <= np.sqrt(high) * reference * 1.001
    assert 0.5 < located / reference < 2.0  # measured 1.27: the scalar cannot say which way the posterior is long


def test_err_bias_is_the_image_covariance_in_metres_at_the_images_scale(mixed_run):
    """The px -> m conversion against the adjusted RPC's own scale, by projecting 1 m East / North offsets
    (central differences, independent of ground_to_pixel_scale)."""
    from gtsam_mig.sensors.rpc_readers import read_rpc

    _, out, summary = mixed_run
    for s, written in zip(summary["images"], summary["accuracy_written"]):
        if s["model"].endswith("(fixed)"):
            assert written["source"].startswith("fixed image")
            continue
        rpc = read_rpc(out / f"{s['image']}_rpc.txt").model
        c = rpc.coefficients
        centre = np.array([c.lon_offset, c.lat_offset, c.height_offset])
        frame = LocalFrame.at(centre, GEODETIC)
        scale = np.column_stack(
            [
                (rpc.ground_to_image(frame.to_crs(e, GEODETIC)) - rpc.ground_to_image(frame.to_crs(-e, GEODETIC))) / 2
                for e in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
            ]
        )
        inverse = np.linalg.inv(scale)
        ground = inverse @ np.array(s["image_covariance_px2"]) @ inverse.T
        np.testing.assert_allclose(written["image_covariance_ground_m2"], ground, rtol=2e-3, atol=1e-6)
        assert np.isclose(c.err_bias, np.sqrt(np.trace(ground) / 2), rtol=2e-3) and c.err_rand == 0.0
        assert not written["rests_on_assumption"]


def test_a_fixed_rpc_image_keeps_its_rpc_and_the_others_adjust(mixed_run):
    """--fixed-image on an RPC image: no parameter of it is estimated, its folded RPC is the file's own, and
    its accuracy is written as given; the ISD images (physical, position + attitude) adjust around it."""
    from gtsam_mig.imagery.rpc_bundle import adjust, build_problem
    from gtsam_mig.io.images import load_images
    from gtsam_mig.io.tiepoints import read_tiepoints

    block, _, _ = mixed_run
    images = load_images(block.images, physical=True)
    setup = build_problem(
        images, read_tiepoints(block.ties), physical="position+attitude", fixed=[block.images[-1].name]
    )
    assert [m.n_parameters for m in setup.models] == [6, 6, 6, 0] and setup.fixed.tolist() == [
        False,
        False,
        False,
        True,
    ]
    result = adjust(setup, loss=None)
    stats = result.images[-1]
    assert stats.model == "rpc bias (fixed)" and stats.folded.coefficients == images[-1].rpc.coefficients
    assert np.all(stats.shift_px == 0) and result.to_dict()["fixed_images"] == [images[-1].image_id]
    assert all(np.all(np.isfinite(s.bias)) and len(s.bias) == 6 for s in result.images[:3])
