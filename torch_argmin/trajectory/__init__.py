"""Trajectory problems: a robot, a horizon, bounds and a dict of named cost terms
(:class:`TrajectoryProblem`), the term kinds (:mod:`torch_argmin.trajectory.terms`) and the paper's
three tasks as presets built from them."""
from .presets import (PAPER_PITCH, PAPER_ROLL, PAPER_SMOOTHNESS, FinalConfiguration, FinalPosition,
                      ViaPoint)
from .problem import PAPER_T, PoseDerivatives, TrajectoryProblem
from .terms import (BAND_WIDTH, JointTarget, Orientation, PoseTarget, PositionTarget, Smoothness,
                    SphereObstacles, Term, arm_spheres)

__all__ = ["TrajectoryProblem", "FinalConfiguration", "ViaPoint", "FinalPosition", "Term", "Smoothness",
           "JointTarget", "PositionTarget", "Orientation", "PoseTarget", "SphereObstacles", "arm_spheres",
           "PoseDerivatives", "BAND_WIDTH", "PAPER_T", "PAPER_ROLL", "PAPER_PITCH", "PAPER_SMOOTHNESS"]
