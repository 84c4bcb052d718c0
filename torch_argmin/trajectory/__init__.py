"""Trajectory problems: cost terms and the paper's three tasks."""
from .problems import (PAPER_PITCH, PAPER_ROLL, PAPER_T, FinalConfiguration, FinalPosition,
                       TrajectoryProblem, ViaPoint)
from .terms import JointAnchor, Orientation, Position, Smoothness

__all__ = ["TrajectoryProblem", "FinalConfiguration", "ViaPoint", "FinalPosition", "Smoothness",
           "JointAnchor", "Orientation", "Position", "PAPER_T", "PAPER_ROLL", "PAPER_PITCH"]
