"""The ball and beam of thesis Chapter 3: a torque on the beam, the ball's position specified."""

from rigs.ball_beam.config import BallBeamPlant, BallBeamSensors
from rigs.ball_beam.law import thesis_law
from rigs.ball_beam.model import BallBeamRig
from rigs.ball_beam.trajectory import BallCosineTrajectory, validate_ball_trajectory

__all__ = [
    "BallBeamPlant",
    "BallBeamRig",
    "BallBeamSensors",
    "BallCosineTrajectory",
    "thesis_law",
    "validate_ball_trajectory",
]
