"""Sensor models behind one interface (:class:`SensorModel`) and the readers that build them.

Readers live in their own modules (e.g. :mod:`gtsam_mig.sensors.projector_log`), which depend on
:mod:`gtsam_mig.observations`; this package imports only the models.
"""

from gtsam_mig.sensors.base import Projection, SensorModel, SensorStack, StackProjection
from gtsam_mig.sensors.linearized import LinearizedSensorModel

__all__ = ["LinearizedSensorModel", "Projection", "SensorModel", "SensorStack", "StackProjection"]
