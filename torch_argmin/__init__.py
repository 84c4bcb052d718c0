"""torch_argmin: differentiate through the solutions of bound-constrained problems.

Public API: :func:`solve` (batched projected Newton; SciPy baselines), :func:`sensitivity`
(``d xi*/d p``), :class:`ArgminLayer` (an ``nn.Module`` with an implicit backward pass),
:func:`adapt` (the paper's Algorithm 1, batched), the trajectory problems in
:mod:`torch_argmin.trajectory`, derivatives in :mod:`torch_argmin.derivatives`.
"""
from . import derivatives, trajectory
from .adapt import PAPER_ETAS, AdaptResult, adapt
from .layer import ArgminLayer, sensitivity
from .orientation import roll_pitch_yaw
from .solve import SolveResult, solve
from .trajectory import FinalConfiguration, FinalPosition, ViaPoint

__all__ = ["solve", "SolveResult", "sensitivity", "ArgminLayer", "adapt", "AdaptResult", "PAPER_ETAS",
           "roll_pitch_yaw", "FinalConfiguration", "ViaPoint", "FinalPosition", "derivatives",
           "trajectory"]
