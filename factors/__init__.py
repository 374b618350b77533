"""GTSAM-facing factors of gtsam-mig (installed as ``gtsam_mig.factors``).

Every factor here is an ordinary GTSAM factor and can be added to any user's
``gtsam.NonlinearFactorGraph``; keys are the user's choice (:mod:`.keys` has defaults).
"""

from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.factors.projection import (
    batched_projection_factor,
    correlated_projection_factor,
    explicit_projection_factor,
    joint_parameter_prior,
    linearized_projection_factor,
    prior_square_root,
    projection_factor,
    sensor_parameter_prior,
)

__all__ = [
    "batched_projection_factor",
    "correlated_projection_factor",
    "explicit_projection_factor",
    "ground_key",
    "joint_parameter_prior",
    "linearized_projection_factor",
    "parameter_key",
    "prior_square_root",
    "projection_factor",
    "sensor_parameter_prior",
]
