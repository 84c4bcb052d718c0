"""torch_argmin: differentiate through the solutions of bound-constrained problems.

Public API: :func:`solve` (batched Newton; IPOPT and SciPy baselines), :func:`sensitivity`
(``d xi*/d p``), :class:`ArgminLayer` (an ``nn.Module`` with an implicit backward pass),
:func:`implicit_grad` (that backward attached to a solution computed anywhere),
:func:`adapt` (the paper's Algorithm 1, batched, and our variants: ``adapt.VARIANTS``),
:class:`Replanner` (adaptation along a stream of task parameters), the task helpers in
:mod:`torch_argmin.tasks` (each arm's task orientation, IK, the straight line), the trajectory problems in
:mod:`torch_argmin.trajectory`, derivatives in :mod:`torch_argmin.derivatives`, modes and statuses in
:mod:`torch_argmin.modes`, what a problem and a robot must provide in :mod:`torch_argmin.protocols`.
"""
from . import derivatives, modes, protocols, tasks, trajectory
from .adapt import PAPER_ETAS, VARIANTS, AdaptResult, adapt
from .layer import ArgminLayer, implicit_grad, sensitivity
from .orientation import roll_pitch_yaw
from .replan import Replanner, ReplanStep
from .solve import SolveResult, solve
from .trajectory import FinalConfiguration, FinalPosition, ViaPoint

__all__ = ["solve", "SolveResult", "sensitivity", "ArgminLayer", "implicit_grad", "modes", "protocols", "adapt", "AdaptResult", "PAPER_ETAS", "VARIANTS", "Replanner", "ReplanStep", "tasks",
           "roll_pitch_yaw", "FinalConfiguration", "ViaPoint", "FinalPosition", "derivatives",
           "trajectory"]
