"""Bundle adjustment: many ground points seen by many images that share their sensor parameters.

The unknowns are every ground point (ENU metres in one :class:`~gtsam_mig.geodesy.frames.LocalFrame`) and
every image's parameter corrections p_i; each measurement is the explicit-parameter residual of
Settergren & Merickel (2017), eq (2): x - g_i(p_i, X_j), with noise C_m; images carry their prior
p_i ~ N(0, C_p,i) and control points a prior on X_j.

Routes to the same least-squares solution and covariances (tested equal):

* :func:`solve_bundle` -- for scale. Levenberg-Marquardt whose every linearisation evaluates all
  observations with numpy (each ground point transformed into each sensor frame once, one
  vectorised sensor call per image). By default (``method="schur"``) the 3x3 point blocks are
  eliminated in vectorised numpy and the reduced camera system on the image keys is solved by
  dense Cholesky, by a block-banded Cholesky when the images can be ordered into a narrow band
  (strips; :mod:`.banded`), or by GTSAM's sparse elimination (:mod:`.schur`); a rejected step
  re-solves the same linearisation with more damping. Every point's and every image's covariance
  comes from one vectorised pass (on the banded route from the selected inverse: the blocks of
  C_cc within the band, in time linear in the observations). ``method="factors"`` is the reference route: one two-key
  ``JacobianFactor`` per observation, GTSAM's elimination and ``gtsam.Marginals``.
* :func:`build_graph` -- for composition: the same problem as ordinary nonlinear factors
  (:func:`~gtsam_mig.factors.explicit_projection_factor`, one ``CustomFactor`` per observation)
  in a ``gtsam.NonlinearFactorGraph`` with the caller's keys, for GTSAM's own optimisers (robust
  kernels through ``loss=``; ``gtsam.GncLMOptimizer`` cannot run on them, as GNC re-weights by
  cloning each factor and GTSAM's ``CustomFactor`` has no ``clone()``) and for
  :func:`solve_incremental` (ISAM2, images added one at a time).

Images that share their errors (one pass, one sensor): ``BundleProblem(...,
parameter_correlation=JointParameterCovariance)`` puts one joint prior over each correlated group
in place of its members' own; its off-diagonal information enters the reduced camera system on
every route (:mod:`.schur`), ``build_graph`` adds one ``joint_parameter_prior`` per group, and
:meth:`BundleSolution.point_pair_covariance` / :meth:`BundleSolution.relative_accuracy` give the
joint covariance, distance and height difference of two adjusted points.

Blunders (Baarda's data snooping, robust losses, multi-pass outlier removal):

* every solution gives each observation's 2-dof test statistic v' Q_v^+ v (1 dof for the two
  views of a point seen twice: they share one redundancy) with
  Q_v = C_m - J C_x J' (in the fit) or C_m + J C_x J' (withheld), where J C_x J' needs only the
  joint covariance of the observation's (X_j, p_i), never the full covariance
  (:meth:`BundleSolution.observation_statistics`, through :mod:`gtsam_mig.estimation.snooping`); priors and
  control points enter the fit and its degrees of freedom but are not tested;
* ``solve_bundle(..., loss=)`` is iteratively reweighted least squares with the weights GTSAM's
  ``noiseModel.Robust`` applies (:mod:`gtsam_mig.factors.losses`), minimising sum 2 rho(s_m) + priors;
  it stops when no unknown moves by 0.01 of its sigma and no point is on a ridge of the robust
  cost (IRLS converges linearly: the relative cost test of the plain fits would wait hundreds
  of iterations; :func:`solve_bundle`);
* :func:`snoop_bundle` removes the worst observation and re-solves while one fails;
  :func:`adjust_rejecting_outliers` runs the practitioners' passes (robust solve, remove by the
  statistic, re-solve plain).

A robust-weighted normal matrix is not an honest covariance (its weights depend on the data), so
covariances here always come from plain Gaussian weights on the observations in the fit: after
:func:`adjust_rejecting_outliers` that is the plain fit of the inlier set.

The modules, in the order data flows through them: :mod:`.problem` (the problem and its
datum check), :mod:`.schur` (the point-block Schur complement and the reduced camera system),
:mod:`.banded` (the block-banded Cholesky of that system and its selected inverse),
:mod:`.evaluation` (every observation at once, the normal equations), :mod:`.covariance` (every
covariance in one pass), :mod:`.solution` (the result), :mod:`.solve` (Levenberg-Marquardt),
:mod:`.graph` (GTSAM factors for your own graph, ISAM2) and :mod:`.outliers` (snooping and the
robust passes). This package's names below are its public face.
"""

from gtsam_mig.estimation.bundle.graph import build_graph, solve_incremental
from gtsam_mig.estimation.bundle.outliers import (
    ROBUST_MAX_ITERATIONS,
    PassReport,
    RobustBundleResult,
    adjust_rejecting_outliers,
    snoop_bundle,
)
from gtsam_mig.estimation.bundle.problem import DATUM_RTOL, BundleProblem
from gtsam_mig.estimation.bundle.solution import BundleSolution, PointReport
from gtsam_mig.estimation.bundle.solve import STEP_TOLERANCE, Method, solve_bundle

__all__ = [
    "DATUM_RTOL",
    "ROBUST_MAX_ITERATIONS",
    "STEP_TOLERANCE",
    "BundleProblem",
    "BundleSolution",
    "Method",
    "PassReport",
    "PointReport",
    "RobustBundleResult",
    "adjust_rejecting_outliers",
    "build_graph",
    "snoop_bundle",
    "solve_bundle",
    "solve_incremental",
]
