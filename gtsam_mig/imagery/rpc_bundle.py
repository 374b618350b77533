"""From images and tie points to adjusted RPCs: the pipeline behind ``gtsam-mig bundle``.

1. The images are a stack of :class:`~gtsam_mig.imagery.stack.StackImage`: each a GeoTIFF (or
   any GDAL raster) with RPC tags or an RPC file, opened by :func:`gtsam_mig.io.images.load_images`;
   its id is the file name without extension, as in the tie-point file.
2. :func:`build_problem` -- every image becomes a :class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel`
   (image-space bias, prior from ERR_BIAS or a stated assumption; ERR_RAND plus the matching
   sigma as measurement noise), or, for a DigitalGlobe ISD with `physical` groups, its pushbroom
   model with those of its 18 parameters adjustable
   (:class:`~gtsam_mig.sensors.parameter_subset.ParameterSubset`, prior from the file's EPH/ATT
   covariance); a fixed image adjusts nothing (an empty subset); tie points are intersected from their rays for a start; GCPs
   (:class:`~gtsam_mig.geometry.control.GroundControlPoint`) become points with a 3D prior; a
   DEM (:class:`~gtsam_mig.geometry.dem.DEM`) measures the height of every tie point over valid
   posts (:class:`~gtsam_mig.geometry.dem_height.DemHeightModel`, one more "image" whose
   parameters are the DEM's registration shift).
3. :func:`adjust` -- the robust bundle adjustment
   (:func:`~gtsam_mig.estimation.bundle.adjust_rejecting_outliers`), then per-image residual
   statistics before and after, the bias with its covariance, every point's CE90/LE90, the
   per-GCP report, the convergence angles (:mod:`gtsam_mig.geometry.convergence`), and each
   image's adjusted RPC (:func:`~gtsam_mig.sensors.rpc_error.fold_parameters`; a physical model
   refitted by :func:`~gtsam_mig.sensors.rpc_fit.fit_rpc`, its fit error reported).

:func:`gtsam_mig.io.bundle_outputs.write_outputs` writes the adjusted RPCs and the reports.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.bundle import BundleProblem, BundleSolution, adjust_rejecting_outliers, solve_bundle
from gtsam_mig.estimation.dem_plausibility import DEFAULT_PLAUSIBILITY_ALPHA, DemPlausibility, dem_plausibility
from gtsam_mig.estimation.reliability import PointReliability, Reliability, point_reliability
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame, transform
from gtsam_mig.geometry.control import GroundControlPoint
from gtsam_mig.geometry.convergence import ConvergenceAngles, convergence_angles
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.geometry.dem_height import DemHeightModel, valid_heights
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.imagery.matching import triangulate_tracks
from gtsam_mig.imagery.stack import StackImage, default_height_range, gcp_image_lookup, image_lookup
from gtsam_mig.plumbing.errors import InputError, OutsideImageError, ShapeError
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.sensors.parameter_subset import ParameterSubset, pushbroom_indices
from gtsam_mig.sensors.rpc import RPCValidityWarning
from gtsam_mig.sensors.rpc_error import BiasedRPCModel, FoldedRPC, fold_parameters, random_covariance
from gtsam_mig.sensors.rpc_fit import fit_rpc


@dataclass
class BundleSetup:
    """The problem and its bookkeeping (module docstring, step 2).

    Attributes
    ----------
    problem : BundleProblem
    images : list of StackImage
    models : list of SensorModel
        One per image (a BiasedRPCModel; a ParameterSubset of an ISD's pushbroom model or of a
        fixed image's model); the problem's images are these, then the DEM's model if any.
    point_ids : list of str
        Point j's id (tie points, then GCPs).
    is_gcp : (P,) bool
    gcps : list of GroundControlPoint
        In point order after the tie points.
    gcp_enu : (G, 3)
        The surveyed GCP positions in the problem's frame.
    dem : DEM or None
    dem_model : DemHeightModel or None
    height_range : (low, high)
    dropped_single_view : int
        Tie points seen by one image only (not adjusted).
    notes : list of str
    """

    problem: BundleProblem
    images: list[StackImage]
    models: list[SensorModel]
    point_ids: list[str]
    is_gcp: NDArray[np.bool_]
    gcps: list[GroundControlPoint]
    gcp_enu: NDArray[np.float64]
    dem: DEM | None
    dem_model: DemHeightModel | None
    height_range: tuple[float, float]
    dropped_single_view: int
    initial_residuals: NDArray[np.float64]
    notes: list[str] = field(default_factory=list)
    fixed: NDArray[np.bool_] | None = None

    @property
    def dem_rows(self) -> NDArray[np.bool_]:
        """Observations that are DEM height measurements."""
        return self.problem.image_index == len(self.models)


def _tie_rows(ties: TiePoints, images: Sequence[StackImage]) -> NDArray[np.intp]:
    """Stack position of every tie-point image; refuses names not in the stack."""
    positions = image_lookup(ties.image_ids, [im.image_id for im in images], [im.path for im in images])
    missing = [name for name, k in zip(ties.image_ids, positions) if k is None]
    if missing:
        raise InputError(
            f"the tie-point file names image(s) {', '.join(map(repr, missing))} that are not among the given images "
            f"({', '.join(im.image_id for im in images)})"
        )
    return np.array(positions, dtype=np.intp)


def _physical_model(image: StackImage, indices: tuple[int, ...], assumed_rand_m: float | None) -> ParameterSubset:
    """An ISD image's pushbroom model with `indices` adjustable, its prior the file's EPH/ATT covariance.

    The ISD gives covariances of position and attitude only (:mod:`gtsam_mig.sensors.dg_isd`); a
    parameter without one would be adjusted with no prior at all, so it is refused.
    """
    assert image.isd is not None
    model = image.isd.model()
    sigma = np.sqrt(np.diag(model.parameter_covariance))
    missing = [k for k in indices if not sigma[k] > 0]
    if missing:
        from gtsam_mig.sensors.pushbroom import PARAMETER_NAMES

        raise InputError(
            f"{image.image_id}: the ISD gives no covariance for {', '.join(PARAMETER_NAMES[k] for k in missing)} "
            "(its EPH/ATT sections carry position and attitude only); adjust 'position', 'attitude' or 'position+attitude'"
        )
    subset = ParameterSubset(model, indices)
    _, rand_source = random_covariance(image.rpc, assumed_rand_m)
    stated = ", ".join(f"{name} {sigma[k]:.3g}" for name, k in zip(subset.names, indices))
    subset.error_source = (f"pushbroom ({len(indices)} of 18 parameters), prior from the ISD's EPH/ATT covariance ({stated}); {rand_source}"
                           if indices else f"pushbroom; {rand_source}")
    return subset


def image_models(images: Sequence[StackImage], affine: bool = False, assumed_bias_m: float | None = None,
                 assumed_rand_m: float | None = None, physical: str | None = None,
                 fixed: Sequence[str] = ()) -> tuple[list[SensorModel], list[NDArray[np.float64]], NDArray[np.bool_]]:
    """Each image's model (module docstring, step 2), its ERR_RAND in pixels, and which are fixed.

    Parameters
    ----------
    physical : str, optional
        Pushbroom parameter groups ("attitude", "position+attitude"; see
        :func:`~gtsam_mig.sensors.parameter_subset.pushbroom_indices`) adjusted in every ISD
        image; RPC images keep their image-space bias. None: every image is an RPC.
    fixed : sequence of str
        Names of images whose parameters are held (their model as given, no parameter adjusted).

    Raises
    ------
    InputError
        A fixed image not among `images`; `physical` without any ISD image; a group the ISD
        gives no covariance for.
    """
    ids, paths = [im.image_id for im in images], [im.path for im in images]
    where = image_lookup(list(fixed), ids, paths)
    unknown = [name for name, k in zip(fixed, where) if k is None]
    if unknown:
        raise InputError(f"--fixed-image {', '.join(map(repr, unknown))} is not among the given images ({', '.join(ids)})")
    is_fixed = np.zeros(len(images), dtype=bool)
    is_fixed[[k for k in where if k is not None]] = True
    indices = pushbroom_indices(physical) if physical is not None else None
    if indices is not None and not any(im.isd is not None for im in images):
        raise InputError(f"--adjust {physical} needs DigitalGlobe ISD images (a physical model); none was given")
    models: list[SensorModel] = []
    random: list[NDArray[np.float64]] = []
    for im, held in zip(images, is_fixed):
        if indices is not None and im.isd is not None:
            model: SensorModel = _physical_model(im, () if held else indices, assumed_rand_m)
            rand, _ = random_covariance(im.rpc, assumed_rand_m)
        else:
            rpc_model = BiasedRPCModel(im.rpc, affine=affine, assumed_bias_m=assumed_bias_m, assumed_rand_m=assumed_rand_m)
            model, rand = rpc_model, rpc_model.random_covariance
            if held:
                model = ParameterSubset(rpc_model, (), error_source=rpc_model.error_source)
        if held:
            model.error_source = f"fixed (held as given); {model.error_source}"
        models.append(model)
        random.append(rand)
    return models, random, is_fixed


def build_problem(
    images: Sequence[StackImage],
    ties: TiePoints,
    gcps: Sequence[GroundControlPoint] = (),
    dem: DEM | None = None,
    pixel_sigma: float = 0.3,
    assumed_bias_m: float | None = None,
    assumed_rand_m: float | None = None,
    affine: bool = False,
    gcp_sigma_frame: str = "ecef",
    dem_gate: float | None = 3.0,
    physical: str | None = None,
    fixed: Sequence[str] = (),
) -> BundleSetup:
    """The bundle problem of the module docstring, step 2.

    Parameters
    ----------
    pixel_sigma : float
        Matching sigma (px) of measurements whose tie-point file row gives none.
    assumed_bias_m, assumed_rand_m : float, optional
        ERR_BIAS / ERR_RAND (m) for images whose RPC does not know them (e.g. Pleiades);
        without them such an image raises :class:`~gtsam_mig.plumbing.errors.UnknownAccuracyError`.
    dem : DEM, optional
        Its sigma, horizontal_sigma and offset_sigma are the random error and the registration
        the adjustment uses (:class:`~gtsam_mig.geometry.dem_height.DemHeightModel`).
    dem_gate : float or None
        Tie points further than this many sigma from the DEM get no DEM measurement
        (:func:`~gtsam_mig.geometry.dem_height.valid_heights`).
    physical, fixed
        Physical models of ISD images and images held fixed (:func:`image_models`).

    Raises
    ------
    InputError
        A tie-point, GCP or fixed image not among `images`; no tie point with two views; a GCP id
        repeated or equal to a tie-point id; a physical parameter group the ISD gives no covariance for.
    OutsideImageError
        A GCP that falls outside every image.
    UnknownAccuracyError
        An image's RPC accuracy unknown and no assumption given.
    """
    images = list(images)
    notes: list[str] = []
    positions = _tie_rows(ties, images)
    models, random, is_fixed = image_models(images, affine, assumed_bias_m, assumed_rand_m, physical, fixed)
    keep = ties.views[ties.point_index] >= 2
    dropped = int(np.sum(ties.views < 2))
    if dropped:
        notes.append(f"{dropped} tie point(s) seen by one image only were left out")
    kept_points = np.unique(ties.point_index[keep])
    if len(kept_points) == 0:
        raise InputError("no tie point is seen by two images")
    renumber = np.full(len(ties.point_ids), -1)
    renumber[kept_points] = np.arange(len(kept_points))
    point_index = renumber[ties.point_index[keep]]
    image_index = positions[ties.image_index[keep]]
    pixels = ties.pixels[keep]
    sigmas = ties.with_default_sigma(pixel_sigma)[keep]
    point_ids = [ties.point_ids[j] for j in kept_points]
    height_range = dem.height_range() if dem is not None else default_height_range([im.rpc for im in images])
    if dem is not None:
        height_range = (height_range[0] - 10.0, height_range[1] + 10.0)
    stack_ties = TiePoints(point_ids, [im.image_id for im in images], point_index, image_index, pixels, sigmas)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RPCValidityWarning)
        geometry = triangulate_tracks(stack_ties, [im.rpc for im in images], height_range)
    frame = geometry.frame
    initial = list(geometry.points_enu)
    is_gcp = [False] * len(point_ids)
    control: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    gcp_list: list[GroundControlPoint] = []
    gcp_enu = []
    extra_images, extra_points, extra_pixels, extra_sigmas = [], [], [], []
    twice = sorted(i for i, n in Counter(g.gcp_id for g in gcps).items() if n > 1)
    if twice:
        raise InputError(f"GCP id(s) {', '.join(map(repr, twice))} given twice: each control point needs its own id")
    shared = sorted({g.gcp_id for g in gcps} & set(ties.point_ids))
    if shared:
        raise InputError(f"GCP id(s) {', '.join(map(repr, shared))} are also tie-point ids: one id would name two points")
    for gcp in gcps:
        where = gcp_image_lookup(gcp.images, [im.image_id for im in images], [im.path for im in images])
        inside_any = any(bool(im.contains(im.rpc.ground_to_image(gcp.lonlath[None, :]))[0]) for im in images)
        measured = [(k, px, s) for k, px, s in zip(where, gcp.pixels, gcp.pixel_sigmas)
                    if k is not None and images[k].contains(px[None, :])[0]]
        if not inside_any:
            raise OutsideImageError(
                f"GCP {gcp.gcp_id!r} (lat {gcp.lat:.6f}, lon {gcp.lon:.6f}, h {gcp.height:.1f}) lies outside every given "
                f"image ({', '.join(im.image_id for im in images)})"
            )
        unknown = [name for name, k in zip(gcp.images, where) if k is None]
        if unknown:
            notes.append(f"GCP {gcp.gcp_id}: measurements in images not given were ignored ({', '.join(unknown)})")
        if not measured:
            notes.append(f"GCP {gcp.gcp_id}: no measurement on a given image; left out")
            continue
        j = len(initial)
        enu = frame.from_crs(gcp.lonlath, gcp.body.geodetic)
        initial.append(enu)
        point_ids.append(gcp.gcp_id)
        is_gcp.append(True)
        control[j] = (enu, gcp.covariance_enu(frame, gcp_sigma_frame))
        gcp_list.append(gcp)
        gcp_enu.append(enu)
        for k, px, s in measured:
            extra_images.append(k)
            extra_points.append(j)
            extra_pixels.append(px)
            extra_sigmas.append(s)
    image_index = np.concatenate([image_index, np.array(extra_images, dtype=np.intp)])
    point_index = np.concatenate([point_index, np.array(extra_points, dtype=np.intp)])
    pixels = np.concatenate([pixels, np.reshape(extra_pixels, (-1, 2))])
    sigmas = np.concatenate([sigmas, np.reshape(extra_sigmas, (-1, 2))])
    covariances = np.array([random[i] for i in image_index]) + sigmas[:, :, None] ** 2 * np.eye(2)
    is_gcp_array = np.array(is_gcp)
    initial_points = np.array(initial)
    sensors: list = list(models)
    dem_model = None
    if dem is not None:
        ties_only = np.flatnonzero(~is_gcp_array)
        lonlath = frame.to_crs(initial_points[ties_only], GEODETIC)
        over = valid_heights(dem, lonlath, gate=None)
        measured = ties_only[valid_heights(dem, lonlath, dem_gate)]
        dem_model = DemHeightModel(dem)
        sensors.append(dem_model)
        image_index = np.concatenate([image_index, np.full(len(measured), len(models), dtype=np.intp)])
        point_index = np.concatenate([point_index, measured])
        pixels = np.concatenate([pixels, np.zeros((len(measured), 2))])
        covariances = np.concatenate([covariances, np.broadcast_to(dem_model.measurement_covariance, (len(measured), 2, 2))])
        notes.append(f"DEM height measurement of {len(measured)} of {len(ties_only)} tie points (sigma {dem.sigma:g} m, "
                     f"registration {dem.horizontal_sigma:g} m, offset {dem.offset_sigma:g} m; {int(over.sum()) - len(measured)} "
                     f"over valid posts differ from it by more than {dem_gate} sigma and got none)")
    problem = BundleProblem(sensors, frame, image_index, point_index, pixels, covariances, initial_points, control)
    initial_residuals = np.full((problem.n_observations, 2), np.nan)
    initial_residuals[:len(geometry.residuals)] = geometry.residuals
    return BundleSetup(problem, images, models, point_ids, is_gcp_array, gcp_list, np.reshape(gcp_enu, (-1, 3)), dem,
                       dem_model, height_range, dropped, initial_residuals, notes, is_fixed)


def _correlation_summary(setup: BundleSetup) -> dict | None:
    """summary.json's account of the joint prior: its model and the images of each correlated group."""
    joint = setup.problem.parameter_correlation
    if joint is None:
        return None
    return {"model": joint.model, "groups": [[setup.images[int(i)].image_id for i in g.images] for g in joint.groups]}


def with_parameter_correlation(setup: BundleSetup, joint: JointParameterCovariance) -> BundleSetup:
    """The setup with a joint prior C_p over its images (``gtsam-mig bundle --correlation``): `joint`
    covers :attr:`BundleSetup.models` in order; the DEM's height model, when there is one, is
    appended as an independent image. The problem is re-checked
    (:attr:`~gtsam_mig.estimation.bundle.BundleProblem.parameter_correlation`: diagonal blocks the
    images' own C_p, which the setup's models define) and a note says what was declared.

    Raises
    ------
    ShapeError, CovarianceError
        `joint` is not over these images.
    """
    if len(joint) != len(setup.models):
        raise ShapeError(f"the joint parameter covariance has {len(joint)} images, the bundle {len(setup.models)}")
    if setup.dem_model is not None:
        dem = setup.problem.images[-1]
        joint = JointParameterCovariance(
            joint.image_ids + ("dem",), joint.covariances + (np.asarray(dem.parameter_covariance, dtype=float),),
            joint.groups, None if joint.replicas is None else joint.replicas + (np.zeros_like(dem.parameter_covariance),),
            joint.model)
    groups = ["+".join(setup.images[int(i)].image_id for i in g.images) for g in joint.groups]
    note = f"joint parameter prior ({joint.model}) over the correlated images {', '.join(groups) or 'none'}"
    return replace(setup, problem=replace(setup.problem, parameter_correlation=joint), notes=[*setup.notes, note])


@dataclass(frozen=True)
class ImageStatistics:
    """One image's residuals before and after adjustment, and its estimated bias.

    Attributes
    ----------
    image_id : str
    observations, inliers : int
        Tie-point measurements (GCP measurements not counted) and those kept.
    mean_before, rms_before : (2,)
        (col, row) residuals, observed - projected, of the rays intersected with the RPCs as
        given (pixels): the relative pointing error.
    mean_after, rms_after : (2,)
        Of the inliers after adjustment.
    bias : (k,)
        Estimated parameters (col, row bias px; then the affine terms; a physical model's in
        :attr:`parameter_names`; none for a fixed image).
    bias_covariance : (k, k)
    folded : FoldedRPC
    shift_px : (2,)
        The adjustment's image displacement at the image's centre (the RPC's ground offset
        point), g(p, X_c) - g(0, X_c): an RPC image's bias itself.
    shift_covariance_px : (2, 2)
        Its covariance A C_p A' (the bias covariance of an RPC image): the image covariance
        the adjusted RPC's ERR_BIAS carries.
    model : str
        "rpc bias", "rpc affine", "pushbroom" (an ISD's physical model), or one of these + " (fixed)".
    parameter_names : tuple of str
    median_convergence_deg : float
        Median of the convergence angles of this image's pairs (NaN in none).
    """

    image_id: str
    observations: int
    inliers: int
    mean_before: NDArray[np.float64]
    rms_before: NDArray[np.float64]
    mean_after: NDArray[np.float64]
    rms_after: NDArray[np.float64]
    bias: NDArray[np.float64]
    bias_covariance: NDArray[np.float64]
    folded: FoldedRPC
    shift_px: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    shift_covariance_px: NDArray[np.float64] = field(default_factory=lambda: np.zeros((2, 2)))
    model: str = "rpc bias"
    parameter_names: tuple[str, ...] = ("bias col", "bias row")
    median_convergence_deg: float = float("nan")

    def to_dict(self) -> dict:
        rpc_model = self.model.startswith("rpc")
        out = {
            "image": self.image_id, "observations": self.observations, "inliers": self.inliers,
            "mean_residual_before_px": self.mean_before.tolist(), "rms_residual_before_px": self.rms_before.tolist(),
            "mean_residual_after_px": self.mean_after.tolist(), "rms_residual_after_px": self.rms_after.tolist(),
            # an RPC image: its parameters; a physical or fixed one: the displacement at the image centre
            "bias_px": (self.bias if rpc_model and len(self.bias) else self.shift_px).tolist(),
            "bias_covariance_px2": (self.bias_covariance if rpc_model and len(self.bias) else self.shift_covariance_px).tolist(),
            "bias_sigma_px": np.sqrt(np.diag(self.bias_covariance if rpc_model and len(self.bias) else self.shift_covariance_px)).tolist(),
            "model": self.model,
            "image_covariance_px2": self.shift_covariance_px.tolist(),
            "rpc_exact": self.folded.exact, "rpc_note": self.folded.note,
            "rpc_fit_max_px": self.folded.max_error, "rpc_fit_rms_px": self.folded.rms_error,
            "median_convergence_deg": None if not np.isfinite(self.median_convergence_deg) else float(self.median_convergence_deg),
        }
        if not rpc_model:
            sd = np.sqrt(np.diag(self.bias_covariance))
            out["parameters"] = [{"name": n, "value": float(v), "sigma": float(s)} for n, v, s in zip(self.parameter_names, self.bias, sd)]
            out["parameter_covariance"] = self.bias_covariance.tolist()
        return out


#: Level of the global test in the bundle summary (one-sided: residuals too large for their sigmas).
GLOBAL_ALPHA = 0.05


@dataclass
class AdjustmentResult:
    """Everything :func:`adjust` found (module docstring, step 3).

    Attributes
    ----------
    setup : BundleSetup
    solution : BundleSolution
    inlier : (M,) bool
        Observations kept by the robust estimation.
    robust : object or None
        The robust estimator's own result (its ``to_dict()``), when it ran.
    images : list of ImageStatistics
    points_enu : (P, 3)
        Adjusted points in the problem's frame (a point the fit could not estimate: its start).
    points_lonlath : (P, 3)
    covariances_enu : (P, 3, 3)
    ce90, le90, residual_rms : (P,)
    views : (P,) int
        Inlier views of each point.
    point_inlier : (P,) bool
        Estimated, with at least two inlier views (GCPs: one).
    dem_difference : (P,) or None
        Adjusted height minus the DEM's (NaN where it has none).
    gcp_rows : list of dict
        Per-GCP report: ground offsets (adjusted - surveyed, ENU m) and image residuals (px).
    estimator : str
    notes : list of str
    dof : int
        Redundancy (the DEM measurements' unused rows not counted).
    reference_variance : float
        chi^2 / dof.
    reliability : Reliability
        Baarda's internal and external reliability of every observation in the final fit
        (:meth:`~gtsam_mig.estimation.bundle.BundleSolution.reliability`).
    point_reliability : list of PointReliability
        Per point, from the observations in the fit: the largest shift an undetectable blunder
        can cause, and whether some direction cannot be tested at all (a tie point seen twice:
        along its epipolar line, i.e. mostly its height).
    residuals : (M, 2)
        Every observation's residual (measured - projected, px) at the adjusted points and
        parameters, also for the observations out of the fit.
    convergence : ConvergenceAngles
        Of the inlier image observations at the adjusted points (per pair and per point).
    plausibility : DemPlausibility or None
        With a coarse DEM: every point's test against it at the final fit.
    implausible : (P,) bool or None
        Tie points the coarse DEM rejected (out of the fit, outliers).
    """

    setup: BundleSetup
    solution: BundleSolution
    inlier: NDArray[np.bool_]
    robust: object | None
    images: list[ImageStatistics]
    points_enu: NDArray[np.float64]
    points_lonlath: NDArray[np.float64]
    covariances_enu: NDArray[np.float64]
    ce90: NDArray[np.float64]
    le90: NDArray[np.float64]
    residual_rms: NDArray[np.float64]
    views: NDArray[np.intp]
    point_inlier: NDArray[np.bool_]
    dem_difference: NDArray[np.float64] | None
    gcp_rows: list[dict]
    estimator: str
    notes: list[str]
    dof: int
    reference_variance: float
    reliability: Reliability
    point_reliability: list[PointReliability]
    residuals: NDArray[np.float64]
    plausibility: DemPlausibility | None = None
    implausible: NDArray[np.bool_] | None = None
    convergence: ConvergenceAngles | None = None

    @property
    def _fixed(self) -> NDArray[np.bool_]:
        fixed = self.setup.fixed
        return np.zeros(len(self.setup.images), dtype=bool) if fixed is None else fixed

    @property
    def rejection_pass(self) -> NDArray[np.intp]:
        """(M,) the robust pass that rejected each observation (0: kept, or no robust estimation)."""
        passes = getattr(self.robust, "rejection_pass", None)
        return np.zeros(self.setup.problem.n_observations, dtype=np.intp) if passes is None else passes

    @property
    def unresolved_points(self) -> NDArray[np.bool_]:
        """(P,) points whose blundered view the tests could not tell from a clean one: out of the
        fit, with no estimate (:func:`~gtsam_mig.estimation.bundle.adjust_rejecting_outliers`)."""
        out = np.zeros(self.setup.problem.n_points, dtype=bool)
        out[getattr(self.robust, "unresolved_points", np.zeros(0, dtype=np.intp))] = True
        return out

    @property
    def observation_status(self) -> NDArray[np.str_]:
        """(M,) "inlier" (in the final fit), "rejected" (by a test), "unresolved" (a view of an
        unresolved point) or "point_dropped" (kept by the tests but its point was left without
        enough views, so it is not in the fit either)."""
        status = np.full(self.setup.problem.n_observations, "inlier", dtype=object)
        status[~self.inlier] = "rejected"
        status[self.unresolved_points[self.setup.problem.point_index]] = "unresolved"
        if self.implausible is not None:
            status[self.implausible[self.setup.problem.point_index]] = "implausible"
        status[self.inlier & ~self.solution.used] = "point_dropped"
        return status.astype(str)

    @property
    def largest_mdb_px(self) -> NDArray[np.float64]:
        """Per point, the largest MDB (px) of its image observations in the fit (inf when one has a
        direction no test checks; NaN for a point with none)."""
        rows = self.solution.used & ~self.setup.dem_rows
        index = self.setup.problem.point_index[rows]
        out = np.full(self.setup.problem.n_points, np.nan)
        seen = np.zeros(len(out), dtype=bool)
        seen[index] = True
        out[seen] = -np.inf
        np.maximum.at(out, index, self.reliability.mdb[rows])
        return out

    def reliability_summary(self) -> dict:
        """Counts for ``summary.json``: the test level and power, observations and tie points
        with a direction no test can check, the median MDB and the largest undetectable shift."""
        ties = ~self.setup.is_gcp & self.point_inlier
        rows = self.solution.used & ~self.setup.dem_rows
        mdb = self.reliability.mdb[rows]
        shift = np.array([p.max_shift for p in self.point_reliability])[ties]
        untestable = np.array([p.untestable for p in self.point_reliability])
        return {
            "alpha": self.reliability.alpha, "power": self.reliability.power,
            "untestable_observations": int(self.reliability.untestable[rows].sum()),
            "untestable_tie_points": int((untestable & ties).sum()),
            "testable_tie_points": int((~untestable & ties).sum()),
            "median_mdb_px": float(np.median(mdb[np.isfinite(mdb)])) if np.isfinite(mdb).any() else None,
            "median_max_undetectable_shift_m": float(np.median(shift[np.isfinite(shift)])) if np.isfinite(shift).any() else None,
            "max_undetectable_shift_m": float(np.max(shift[np.isfinite(shift)])) if np.isfinite(shift).any() else None,
        }

    @property
    def dem_shift(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The DEM's adjusted registration shift (dE, dN, dU) in metres and its covariance (zero where fixed)."""
        model = self.setup.dem_model
        if model is None:
            return None
        i = len(self.setup.models)
        covariance = np.zeros((3, 3))
        if model.n_parameters:
            covariance[np.ix_(model._active, model._active)] = self.solution.parameter_covariance(i)
        return model.shift(self.solution.parameters[i]), covariance

    def global_test(self, alpha: float = GLOBAL_ALPHA) -> dict:
        """The global test of the adjustment: chi^2 = r' W r of the inliers on `dof`, p = P(chi2_dof >= chi^2)
        (:class:`~gtsam_mig.estimation.accuracy.ReferenceVariance`); passed when p >= `alpha`. A failure
        says the residuals are larger than the stated sigmas (pixel sigma, ERR_RAND, GCP sigmas) allow."""
        chi_square = float(self.reference_variance * self.dof)
        if self.dof < 1:
            return {"statistic": chi_square, "dof": int(self.dof), "p_value": None, "alpha": alpha, "passed": None}
        test = accuracy.ReferenceVariance.from_chi_square(chi_square, int(self.dof))
        return {"statistic": test.chi_square, "dof": test.dof, "reference_variance": test.value, "p_value": test.p_value,
                "alpha": alpha, "passed": bool(test.p_value >= alpha)}

    def to_dict(self, global_alpha: float = GLOBAL_ALPHA) -> dict:
        """The ``gtsam-mig bundle --json`` summary (the global test at level `global_alpha`)."""
        ties = ~self.setup.is_gcp
        dem_rows = self.setup.dem_rows
        status = self.observation_status
        gcp_rows = self.setup.is_gcp[self.setup.problem.point_index]
        summary = {
            "estimator": self.estimator,
            "images": [s.to_dict() for s in self.images],
            # image observations: inliers (in the final fit) + rejected + dropped with their point = observations;
            # the tie inliers are images.csv's inliers summed, and points.csv's n_views of the tie points summed
            "observations": int((~dem_rows).sum()), "inlier_observations": int(((status == "inlier") & ~dem_rows).sum()),
            "inlier_tie_observations": int(((status == "inlier") & ~dem_rows & ~gcp_rows).sum()),
            "inlier_gcp_observations": int(((status == "inlier") & ~dem_rows & gcp_rows).sum()),
            "rejected_observations": int(((status == "rejected") & ~dem_rows).sum()),
            "dropped_with_their_point": int(((status == "point_dropped") & ~dem_rows).sum()),
            "unresolved_observations": int(((status == "unresolved") & ~dem_rows).sum()),
            "unresolved_tie_points": int((self.unresolved_points & ties).sum()),
            "implausible_observations": int(((status == "implausible") & ~dem_rows).sum()),
            "dem_measurements": int(dem_rows.sum()), "rejected_dem_measurements": int((~self.inlier & dem_rows).sum()),
            "tie_points": int(ties.sum()), "inlier_tie_points": int((self.point_inlier & ties).sum()),
            "gcps": len(self.setup.gcps),
            "reference_variance": float(self.reference_variance), "dof": int(self.dof),
            "global_test": self.global_test(global_alpha),
            "iterations": int(self.solution.iterations), "converged": bool(self.solution.converged),
            "median_ce90_m": float(np.nanmedian(self.ce90[ties & self.point_inlier])) if np.any(ties & self.point_inlier) else None,
            "median_le90_m": float(np.nanmedian(self.le90[ties & self.point_inlier])) if np.any(ties & self.point_inlier) else None,
            "accuracy": [m.error_source for m in self.setup.models],
            "fixed_images": [im.image_id for im, held in zip(self.setup.images, self._fixed) if held],
            "gcp_report": self.gcp_rows,
            "reliability": self.reliability_summary(),
            "notes": self.notes,
            "parameter_correlation": _correlation_summary(self.setup),
        }
        if self.convergence is not None:
            c = self.convergence
            ids = [im.image_id for im in self.setup.images]
            point_angles = c.point_median_deg[ties & self.point_inlier]
            point_angles = point_angles[np.isfinite(point_angles)]
            summary["convergence"] = {
                "pairs": [{"images": [ids[a], ids[b]], "shared_points": int(n), "median_deg": float(m)}
                          for (a, b), n, m in zip(c.pairs, c.pair_points, c.pair_median_deg)],
                "median_of_tie_points_deg": float(np.median(point_angles)) if len(point_angles) else None,
            }
        if self.plausibility is not None and self.implausible is not None:
            test = self.plausibility
            summary["coarse_dem"] = {
                "alpha": test.alpha, "offset_m": test.offset, "tested_tie_points": int((test.covered & ties).sum()),
                "implausible_tie_points": int((self.implausible & ties).sum()),
                "uncovered_tie_points": int((~test.covered & ties).sum()),
            }
        if self.dem_shift is not None:
            shift, covariance = self.dem_shift
            summary["dem_shift_enu_m"] = shift.tolist()
            summary["dem_shift_sigma_m"] = np.sqrt(np.diag(covariance)).tolist()
        if self.dem_difference is not None:
            d = self.dem_difference[ties & self.point_inlier]
            d = d[np.isfinite(d)]
            summary["dem_height_difference"] = _robust_summary(d)
        if self.robust is not None and hasattr(self.robust, "to_dict"):
            robust = self.robust.to_dict()
            summary["robust"] = {k: robust[k] for k in ("loss", "alpha", "passes") if k in robust}
        return summary


def _gcp_rows(setup: BundleSetup, solution: BundleSolution, robust, inlier: NDArray[np.bool_], points: NDArray[np.float64],
              residual: NDArray[np.float64], ce90: NDArray[np.float64], le90: NDArray[np.float64],
              point_inlier: NDArray[np.bool_]) -> list[dict]:
    """Each GCP's outcome: "used" (an inlier point: its ground offset, adjusted - surveyed, ENU m) or
    "rejected" (every image observation of it rejected: it constrains nothing, its offset is not
    estimated and is None), with each image's residual (px), 2-dof test statistic and p-value, and
    whether that observation was kept. A rejected observation's statistic is the one it was
    rejected with."""
    if not setup.gcps:
        return []
    problem = setup.problem
    statistics = solution.observation_statistics()
    at_rejection = {r.index: r for r in getattr(robust, "rejected", [])}
    rows_out = []
    for g, (gcp, surveyed) in enumerate(zip(setup.gcps, setup.gcp_enu)):
        j = int(np.flatnonzero(setup.is_gcp)[g])
        used = bool(point_inlier[j])
        offset = points[j] - surveyed if used else np.full(3, np.nan)
        images = {}
        for r in np.flatnonzero((problem.point_index == j) & ~setup.dem_rows):
            statistic, p_value = float(statistics.statistic[r]), float(statistics.p_value[r])
            if not inlier[r] and r in at_rejection:
                statistic, p_value = at_rejection[r].statistic, at_rejection[r].p_value
            images[setup.images[int(problem.image_index[r])].image_id] = {
                "residual_px": residual[r].tolist(), "statistic": statistic, "p_value": p_value, "used": bool(inlier[r])}
        rows_out.append({
            "gcp": gcp.gcp_id, "status": "used" if used else "rejected",
            "offset_enu_m": [None if not np.isfinite(v) else float(v) for v in offset],
            "horizontal_offset_m": float(np.hypot(*offset[:2])) if used else None,
            "height_offset_m": float(offset[2]) if used else None, "ce90_m": float(ce90[j]), "le90_m": float(le90[j]),
            "image_residuals_px": {k: v["residual_px"] for k, v in images.items()}, "images": images,
        })
    return rows_out


def _robust_summary(values: NDArray[np.float64]) -> dict:
    """Median, NMAD (1.4826 median |x - median|) and count."""
    if len(values) == 0:
        return {"n": 0, "median_m": None, "nmad_m": None}
    median = float(np.median(values))
    return {"n": len(values), "median_m": median, "nmad_m": float(1.4826 * np.median(np.abs(values - median)))}


def _solve(problem: BundleProblem, loss: str | None, progress: Progress | None) -> tuple[BundleSolution, NDArray[np.bool_], object | None, str]:
    """The robust estimator with outlier rejection, or plain least squares without a loss."""
    if loss is None:
        return solve_bundle(problem), np.ones(problem.n_observations, dtype=bool), None, "least squares (solve_bundle)"
    robust = adjust_rejecting_outliers(problem, loss=loss, progress=progress)
    return robust.solution, np.asarray(robust.inlier, dtype=bool), robust, f"robust ({loss}) with outlier rejection"


def adjust(setup: BundleSetup, loss: str | None = "cauchy", progress: Progress | None = None,
           compare_dem: DEM | None = None, coarse_dem: DEM | None = None,
           coarse_alpha: float = DEFAULT_PLAUSIBILITY_ALPHA, coarse_offset: bool = True) -> AdjustmentResult:
    """Solve and report (module docstring).

    Parameters
    ----------
    loss : str or None
        Robust loss of the robust estimator (None: plain least squares, every observation kept).
    compare_dem : DEM, optional
        A surface to compare the adjusted heights with (default the DEM measuring them, if
        any), without constraining them.
    coarse_dem : DEM, optional
        An independent height (SRTM, say, with its sigma for this terrain) to test every tie
        point against (:func:`~gtsam_mig.estimation.dem_plausibility.dem_plausibility` at
        `coarse_alpha`): a point that fails is an outlier, its observations (a DEM measurement
        too) leave the fit, which is solved again, until no point fails. With `coarse_offset`
        (the default) the coarse DEM's common vertical offset is estimated from the points.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RPCValidityWarning)
        solution, inlier, robust, estimator = _solve(setup.problem, loss, progress)
        implausible = np.zeros(setup.problem.n_points, dtype=bool)
        if coarse_dem is not None:
            solution, implausible = _drop_implausible(setup, solution, inlier, coarse_dem, coarse_alpha, coarse_offset,
                                                      progress)
    result = _report(setup, solution, inlier & ~implausible[setup.problem.point_index], robust, estimator,
                     list(setup.notes), setup.dem if compare_dem is None else compare_dem)
    if coarse_dem is not None:
        result.plausibility = dem_plausibility(coarse_dem, setup.problem.frame, result.points_enu, result.covariances_enu,
                                               coarse_alpha, coarse_offset)
        result.implausible = implausible
    return result


#: The most re-solves the coarse-DEM test may ask for (each drops the points that fail).
COARSE_DEM_ROUNDS = 5


def _drop_implausible(setup: BundleSetup, solution: BundleSolution, inlier: NDArray[np.bool_], dem: DEM, alpha: float,
                      offset: bool, progress: Progress | None) -> tuple[BundleSolution, NDArray[np.bool_]]:
    """Test the estimated tie points against `dem` and re-solve without those that fail, until none does."""
    problem = setup.problem
    implausible = np.zeros(problem.n_points, dtype=bool)
    for round_ in range(COARSE_DEM_ROUNDS):
        tie = solution.determined & ~setup.is_gcp & ~implausible
        test = dem_plausibility(dem, problem.frame, solution.points[tie], solution.point_covariances()[tie], alpha, offset)
        failing = np.flatnonzero(tie)[test.implausible]
        if not len(failing):
            break
        implausible[failing] = True
        if progress is not None:
            progress(round_ + 1, COARSE_DEM_ROUNDS, f"coarse DEM: {int(implausible.sum())} points implausible")
        active = inlier & ~implausible[problem.point_index]
        solution = solve_bundle(problem, active=active, initial=(solution.points, solution.parameters))
    return solution, implausible


def _report(setup: BundleSetup, solution: BundleSolution, inlier: NDArray[np.bool_], robust, estimator: str, notes: list[str],
            compare_dem: DEM | None) -> AdjustmentResult:
    problem = setup.problem
    frame: LocalFrame = problem.frame
    # a point the robust fit left with fewer than two views is not estimated: reported at its start, as an outlier
    determined = solution.determined & np.all(np.isfinite(solution.points), axis=1)
    points = np.where(determined[:, None], solution.points, problem.initial_points)
    residual = np.empty((problem.n_observations, 2))
    for i, model in enumerate(problem.images):
        rows = np.flatnonzero(problem.image_index == i)
        if len(rows):
            ground = frame.to_crs(points[problem.point_index[rows]], model.crs)
            residual[rows] = problem.measurements[rows] - model.ground_to_image(ground, solution.parameters[i])
    image_rows = ~setup.dem_rows
    tie_rows = ~setup.is_gcp[problem.point_index] & image_rows
    fitted = solution.used  # inliers on points the fit could estimate
    convergence = _convergence(setup, solution, points, fitted & image_rows)
    per_image_convergence = convergence.image_median_deg(len(setup.images))
    stats = []
    for i, image in enumerate(setup.images):
        rows = (problem.image_index == i) & tie_rows
        good = rows & fitted
        before = setup.initial_residuals[rows]
        after = residual[good]
        nan2 = np.full(2, np.nan)
        covariance = solution.parameter_covariance(i) if setup.models[i].n_parameters else np.zeros((0, 0))
        shift, shift_covariance = image_shift(setup.models[i], image, solution.parameters[i], covariance)
        stats.append(ImageStatistics(
            image.image_id, int(rows.sum()), int(good.sum()),
            before.mean(axis=0) if len(before) else nan2, np.sqrt(np.mean(before**2, axis=0)) if len(before) else nan2,
            after.mean(axis=0) if len(after) else nan2, np.sqrt(np.mean(after**2, axis=0)) if len(after) else nan2,
            solution.parameters[i].copy(), covariance,
            adjusted_rpc(setup.models[i], image, solution.parameters[i], setup.height_range),
            shift, shift_covariance, _model_kind(setup.models[i]), _parameter_names(setup.models[i]),
            float(per_image_convergence[i]),
        ))
    n_points = problem.n_points
    seen = fitted & image_rows
    views = np.bincount(problem.point_index[seen], minlength=n_points)
    squared = np.bincount(problem.point_index[seen], weights=np.sum(residual[seen] ** 2, axis=1), minlength=n_points)
    residual_rms = np.sqrt(squared / np.maximum(views, 1))
    point_inlier = np.where(setup.is_gcp, views >= 1, views >= 2) & determined
    covariances = solution.point_covariances()
    known = np.all(np.isfinite(covariances), axis=(1, 2))  # a point left with one view has none
    ce90, le90 = np.full(n_points, np.nan), np.full(n_points, np.nan)
    ce90[known] = accuracy.ce90_many(covariances[known, :2, :2])
    le90[known] = accuracy.LE90_FACTOR * np.sqrt(covariances[known, 2, 2])
    lonlath = frame.to_crs(points, GEODETIC)
    dem_difference = None
    if compare_dem is not None:
        dem_difference = lonlath[:, 2] - compare_dem.height_at(lonlath[:, :2])
    gcp_rows = _gcp_rows(setup, solution, robust, inlier, points, residual, ce90, le90, point_inlier)
    control_index, control_test = solution.control_statistics()
    alpha = getattr(robust, "alpha", 0.001)
    for g, row in enumerate(gcp_rows):
        # the survey against the fit: a GCP the images (or a DEM) contradict fails here
        c = int(np.searchsorted(control_index, int(np.flatnonzero(setup.is_gcp)[g])))
        passed = bool(control_test.p_value[c] >= alpha) if control_test.dof[c] else None
        row.update({"test_statistic": float(control_test.statistic[c]), "test_dof": int(control_test.dof[c]),
                    "test_p_value": float(control_test.p_value[c]), "test_passed": passed})
        if passed is False:
            notes.append(f"GCP {row['gcp']} fails its test against the adjustment (statistic {control_test.statistic[c]:.3g}, "
                         f"p = {control_test.p_value[c]:.2g}): its survey and the images disagree by more than their sigmas allow")
    dem_rows = setup.dem_rows & fitted
    dof = solution.dof - int(dem_rows.sum())  # the DEM measurements' unused second rows
    reliability = solution.reliability()
    per_point = point_reliability(reliability, problem.point_index, n_points, fitted)
    return AdjustmentResult(setup, solution, inlier, robust, stats, points, lonlath, covariances, ce90, le90, residual_rms, views,
                            point_inlier, dem_difference, gcp_rows, estimator, notes, dof, float(solution.chi_square / dof),
                            reliability, per_point, residual, convergence=convergence)


def _convergence(setup: BundleSetup, solution: BundleSolution, points: NDArray[np.float64],
                 rows: NDArray[np.bool_]) -> ConvergenceAngles:
    """Convergence angles of the observations `rows` from each image's ground partials at the adjusted points."""
    problem = setup.problem
    frame = problem.frame
    b = np.empty((problem.n_observations, 2, 3))
    for i in range(len(setup.models)):
        mine = np.flatnonzero(rows & (problem.image_index == i))
        if len(mine):
            model = problem.images[i]
            enu = points[problem.point_index[mine]]
            native = model.project(frame.to_crs(enu, model.crs), solution.parameters[i]).ground_partials
            b[mine] = native @ frame.jacobian_to_crs(enu, model.crs)
    chosen = np.flatnonzero(rows)
    return convergence_angles(b[chosen], problem.point_index[chosen], problem.image_index[chosen], problem.n_points)


def _model_kind(model: SensorModel) -> str:
    base = model.base if isinstance(model, ParameterSubset) else model
    kind = ("rpc affine" if base.affine else "rpc bias") if isinstance(base, BiasedRPCModel) else "pushbroom"
    return kind + (" (fixed)" if model.n_parameters == 0 else "")


def _parameter_names(model: SensorModel) -> tuple[str, ...]:
    if isinstance(model, ParameterSubset):
        return model.names
    return ("bias col", "bias row") + (("affine col col", "affine col row", "affine row col", "affine row row") if model.n_parameters == 6 else ())


def image_shift(model: SensorModel, image: StackImage, parameters: NDArray[np.float64],
                covariance: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The adjustment's displacement g(p, X_c) - g(0, X_c) at the image centre X_c (the RPC's ground
    offset point) and its covariance A C_p A' (:class:`ImageStatistics`)."""
    if isinstance(model, BiasedRPCModel):
        return parameters[:2].copy(), covariance[:2, :2].copy()
    if model.n_parameters == 0:
        return np.zeros(2), np.zeros((2, 2))
    c = image.rpc.coefficients
    centre = transform(np.array([[c.lon_offset, c.lat_offset, c.height_offset]]), GEODETIC, model.crs)
    projection = model.project(centre, parameters)
    a = projection.sensor_partials[0]
    return projection.image[0] - model.ground_to_image(centre)[0], a @ covariance @ a.T


def adjusted_rpc(model: SensorModel, image: StackImage, parameters: NDArray[np.float64],
                 height_range: tuple[float, float]) -> FoldedRPC:
    """The adjusted model as RPC00B: an RPC's parameters folded in (exact but for affine cross terms);
    a pushbroom model refitted over its RPC's ground box and heights, the fit error reported."""
    if isinstance(model, BiasedRPCModel):
        return fold_parameters(model, parameters, height_range)
    assert isinstance(model, ParameterSubset)
    if model.n_parameters == 0:
        return FoldedRPC(image.rpc.coefficients, True, 0.0, 0.0, "fixed image: its RPC as given")
    if isinstance(model.base, BiasedRPCModel):
        return fold_parameters(model.base, model.full(parameters), height_range)
    c = image.rpc.coefficients
    fit = fit_rpc(_Unbounded(model), (c.lon_offset - c.lon_scale, c.lon_offset + c.lon_scale),
                  (c.lat_offset - c.lat_scale, c.lat_offset + c.lat_scale),
                  (c.height_offset - c.height_scale, c.height_offset + c.height_scale),
                  err_bias=c.err_bias, err_rand=c.err_rand, parameters=parameters)
    return FoldedRPC(fit.coefficients, False, fit.max_error, fit.rms_error,
                     f"pushbroom refitted to RPC00B over the RPC's ground box (max {fit.max_error:.3g} px, RMS {fit.rms_error:.3g} px)")


class _Unbounded:
    """What :func:`~gtsam_mig.sensors.rpc_fit.fit_rpc` asks of a sensor (its crs and ground_to_image), for a
    pushbroom subset without the image-bounds check: the RPC's ground box overhangs the image's corners."""

    def __init__(self, model: ParameterSubset):
        self.model, self.crs = model, model.crs

    def ground_to_image(self, ground: NDArray[np.float64], parameters: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        base = self.model.base
        p = np.broadcast_to(base.parameters + self.model.full(parameters), (len(ground), len(base.parameters))).copy()
        return base.geometry.ground_to_image(ground, p, check_bounds=False)
