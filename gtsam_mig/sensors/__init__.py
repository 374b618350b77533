"""Sensor models behind one interface (:class:`SensorModel`) and the readers that build them."""

from gtsam_mig.sensors.base import Projection, SensorModel, SensorStack, StackProjection
from gtsam_mig.sensors.linearized import LinearizedSensorModel
from gtsam_mig.sensors.projector_log import ProjectorLog, read_projector_log

__all__ = [
    "LinearizedSensorModel",
    "Projection",
    "ProjectorLog",
    "SensorModel",
    "SensorStack",
    "StackProjection",
    "read_projector_log",
]
