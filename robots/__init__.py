"""Robot models from example-robot-data: ``robots.load("panda")``, ``robots.available()``."""
from ._registry import available
from .robot import Pose, PoseExpansion, Robot, load

__all__ = ["Pose", "PoseExpansion", "Robot", "available", "load"]
