"""The bundle problem as ordinary GTSAM nonlinear factors, for composition and for ISAM2.

:func:`build_graph` puts one explicit-parameter factor per observation
(:func:`~gtsam_mig.factors.explicit_projection_factor`), one prior per image and one
``PriorFactorPoint3`` per control point into a ``gtsam.NonlinearFactorGraph`` with the caller's
keys, for GTSAM's own optimisers (robust kernels through ``loss=``; ``gtsam.GncLMOptimizer``
cannot run on them, as GNC re-weights by cloning each factor and GTSAM's ``CustomFactor`` has no
``clone()``). :func:`solve_incremental` feeds the images one at a time to ISAM2.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.estimation.bundle.problem import BundleProblem
from gtsam_mig.factors import explicit_projection_factor, joint_parameter_prior, sensor_parameter_prior
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.factors.losses import RobustLoss
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.plumbing.errors import GaugeError
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.plumbing.validation import index_array


def build_graph(
    problem: BundleProblem,
    point_keys: Sequence[int] | None = None,
    image_keys: Sequence[int] | None = None,
    *,
    loss: RobustLoss | str | None = None,
    active: ArrayLike | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The problem as ordinary GTSAM nonlinear factors with the caller's keys (default g_j, p_i).

    One explicit-parameter factor per observation (noise C_m; robust with `loss`, threshold in
    sigmas; only the `active` ones when a mask is given), then one parameter prior per image with
    a prior -- one :func:`~gtsam_mig.factors.joint_parameter_prior` per correlated group of the
    problem's ``parameter_correlation`` instead of its members' own -- and one
    ``PriorFactorPoint3`` per control point; Values at the initial guesses. The observation
    factors come first, so factor index m is observation m when no mask is given.
    """
    pk = [ground_key(j) for j in range(problem.n_points)] if point_keys is None else list(point_keys)
    ik = [parameter_key(i) for i in range(len(problem.images))] if image_keys is None else list(image_keys)
    rows = np.arange(problem.n_observations) if active is None else np.flatnonzero(np.asarray(active, dtype=bool))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for j, x in enumerate(problem.initial_points):
        values.insertPoint3(pk[j], x)
    for row in rows:
        i, j = int(problem.image_index[row]), int(problem.point_index[row])
        obs = ImageObservation(problem.images[i], problem.measurements[row], problem.measurement_covariances[row])
        graph.add(explicit_projection_factor(obs, problem.frame, pk[j], ik[i], loss=loss))
    joint = problem.parameter_correlation
    grouped = np.zeros(len(problem.images), dtype=bool)
    for g, group in enumerate(joint.groups if joint is not None else ()):
        grouped[group.images] = True
        graph.add(joint_parameter_prior(joint, g, [ik[int(i)] for i in group.images]))
    for i, img in enumerate(problem.images):
        if img.n_parameters:
            values.insert(ik[i], np.zeros(img.n_parameters))
            if np.any(img.parameter_covariance) and not grouped[i]:
                graph.add(sensor_parameter_prior(img, ik[i]))
    for j, (mean, cov) in problem.control.items():
        graph.add(gtsam.PriorFactorPoint3(pk[j], mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
    return graph, values


def solve_incremental(problem: BundleProblem, order: ArrayLike | None = None, relinearize_threshold: float = 0.01,
                      progress: Progress | None = None) -> tuple[NDArray[np.float64], gtsam.ISAM2]:
    """ISAM2, adding the images one at a time (`order`, default 0..n-1; `progress` is called
    after each image's update).

    A tie point enters the graph with its second view (one view leaves it undetermined); a
    control point enters with its first; an image with neither observations nor a prior does not
    enter. Returns the final ENU points and the ISAM2 object (for ``marginalCovariance`` and
    further updates).

    Raises
    ------
    GaugeError
        When an update leaves some variable undetermined (GTSAM's IndeterminantLinearSystem):
        the images added so far do not fix their own datum.
    InputError
        `order` is not a permutation-like list of distinct image indices.

    A joint parameter prior over correlated images (the problem's ``parameter_correlation``) is one
    factor over all of a group's images: each image enters with its own marginal prior (C_p,i, the
    joint's diagonal block), and when the group's last image enters, the members' own priors are
    removed from ISAM2 in the same update that adds the joint one, so the final graph is
    :func:`build_graph`'s.
    """
    joint = problem.parameter_correlation
    groups = [] if joint is None else list(joint.groups)
    group_of = {int(i): g for g, group in enumerate(groups) for i in group.images}
    waiting = {g: {int(i) for i in group.images} for g, group in enumerate(groups)}
    own_prior: dict[int, int] = {}  # image -> ISAM2 index of its own (marginal) prior
    order = np.arange(len(problem.images)) if order is None else index_array(order, len(problem.images), "order", distinct=True)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    entered = np.zeros(problem.n_points, dtype=bool)
    pending: dict[int, list[int]] = {}
    for added, i in enumerate(order, start=1):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        img = problem.images[i]
        observed = bool(np.any(problem.image_index == i))
        own_at, remove = None, []
        g = group_of.get(int(i))
        if g is not None:
            waiting[g].discard(int(i))
        completes = g is not None and not waiting[g]
        if img.n_parameters and (observed or np.any(img.parameter_covariance) or g is not None):  # else: not adjusted
            values.insert(parameter_key(int(i)), np.zeros(img.n_parameters))
            if completes:  # the joint prior replaces the members' own priors, this image's too
                members = [int(m) for m in groups[g].images]
                graph.add(joint_parameter_prior(joint, g, [parameter_key(m) for m in members]))
                remove = [own_prior.pop(m) for m in members if m in own_prior]
            elif np.any(img.parameter_covariance):
                own_at = graph.size()
                graph.add(sensor_parameter_prior(img, parameter_key(int(i))))
        for row in np.flatnonzero(problem.image_index == i):
            j = int(problem.point_index[row])
            pending.setdefault(j, []).append(int(row))
            ready = entered[j] or j in problem.control or len({int(problem.image_index[r]) for r in pending[j]}) >= 2
            if not ready:
                continue
            if not entered[j]:
                values.insertPoint3(ground_key(j), problem.initial_points[j])
                if j in problem.control:
                    mean, cov = problem.control[j]
                    graph.add(gtsam.PriorFactorPoint3(ground_key(j), mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
                entered[j] = True
            for r in pending.pop(j):
                k = int(problem.image_index[r])
                obs = ImageObservation(problem.images[k], problem.measurements[r], problem.measurement_covariances[r])
                graph.add(explicit_projection_factor(obs, problem.frame, ground_key(j), parameter_key(k)))
        try:
            result = isam.update(graph, values, remove)
        except RuntimeError as exc:
            raise GaugeError(
                f"ISAM2 could not add image {int(i)}: the images added so far do not yet determine their parameters "
                "and points (e.g. a parameter without a prior, seen with no control point). Add first the images whose "
                f"priors or control points fix the datum (order=), or use solve_bundle. GTSAM: {str(exc).strip().splitlines()[0]}"
            ) from exc
        if own_at is not None and g is not None:
            own_prior[int(i)] = int(result.getNewFactorsIndices()[own_at])
        if progress is not None:
            progress(added, len(order), f"image {int(i)}")
    for _ in range(3):
        isam.update()
    estimate = isam.calculateEstimate()
    points = np.array([estimate.atPoint3(ground_key(j)) if entered[j] else problem.initial_points[j] for j in range(problem.n_points)])
    return points, isam
