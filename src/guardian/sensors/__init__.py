"""Sensors y = h(x, d^y): the procedural runway camera, the published GAN camera, and sensor models given as
networks (`SensorModel`) with their offline cell tables (`cell_table`) and the camera-model state bounder
(`cell_bounder.CellBounder`)."""

from guardian.sensors.sensor_model import SensorModel

__all__ = ["SensorModel"]
