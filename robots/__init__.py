"""Robot models from example-robot-data: ``robots.load("panda")``, ``robots.available()``."""
from ._registry import available
from .robot import Pose, Robot, load

__all__ = ["Pose", "Robot", "available", "load"]
