"""The cost terms of trajectory problems, one kind a module (its torch form, its derivatives where
closed, its CasADi form and, for the kinds the compiled kernels evaluate, its row of their table),
registered here by name.

Adding a kind: a module with a :class:`~.base.Term` subclass (its ``role``: ``"joint"``, ``"pose"``
or ``"knot"``, and the forms of that role), and a line in :data:`KINDS`. See docs/design.md.
"""
from .base import BAND_WIDTH, Term, radians_from_degrees
from .joint_target import JointTarget
from .orientation import Orientation
from .pose_target import PoseTarget
from .position_target import PositionTarget
from .smoothness import Smoothness
from .sphere_obstacles import SphereObstacles, arm_spheres

# the registered term kinds, by the name a term reports as its ``kind``
KINDS = {cls.kind: cls for cls in (Smoothness, JointTarget, PositionTarget, Orientation, PoseTarget,
                                   SphereObstacles)}

__all__ = ["Term", "Smoothness", "JointTarget", "PositionTarget", "Orientation", "PoseTarget", "SphereObstacles",
           "arm_spheres", "KINDS", "BAND_WIDTH", "radians_from_degrees"]
