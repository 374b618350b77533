"""Sensor models behind one interface (:class:`SensorModel`), one module per model, and the
readers of the sensor-model files (RPC formats, DigitalGlobe ISD).

Readers that build observations (projector logs, observation documents) live in
:mod:`gtsam_mig.io`, above the observations; this package imports only the models.
"""

from gtsam_mig.sensors.base import Projection, SensorModel, SensorStack, StackProjection
from gtsam_mig.sensors.linearized import LinearizedSensorModel

__all__ = ["LinearizedSensorModel", "Projection", "SensorModel", "SensorStack", "StackProjection"]
