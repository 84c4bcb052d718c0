"""Robot models from example-robot-data: ``robots.load("panda")``, ``robots.available()``."""
from ._registry import available
from .robot import Pose, PoseDerivatives, Robot, load

__all__ = ["Pose", "PoseDerivatives", "Robot", "available", "load"]
