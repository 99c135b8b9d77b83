"""The rolling wheel of thesis Chapter 4: torques on rolling and tilt, a figure eight in the plane."""

from rigs.rolling_wheel.contact import contact_velocity, integrate_contact_xy
from rigs.rolling_wheel.feedforward import WheelFeedForward
from rigs.rolling_wheel.law import thesis_law
from rigs.rolling_wheel.model import (
    RollingWheelPlant,
    RollingWheelRig,
    RollingWheelSensors,
    RollingWheelThetaLawRig,
)
from rigs.rolling_wheel.path import FigureEightPath

__all__ = [
    "FigureEightPath",
    "RollingWheelPlant",
    "RollingWheelRig",
    "RollingWheelSensors",
    "RollingWheelThetaLawRig",
    "WheelFeedForward",
    "contact_velocity",
    "integrate_contact_xy",
    "thesis_law",
]
