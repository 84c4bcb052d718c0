"""What the solvers need of any problem beyond ``cost``: its box, clipping into it, sub-batches."""
from __future__ import annotations

import torch

from . import protocols as P


def box(problem, like: torch.Tensor):
    """``(lower, upper)`` of ``problem`` as tensors with the dtype and device of ``like``."""
    lo = torch.as_tensor(problem.lower, dtype=like.dtype, device=like.device)
    hi = torch.as_tensor(problem.upper, dtype=like.dtype, device=like.device)
    return lo, hi


def clip(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``x`` projected onto the box ``[lo, hi]`` (broadcasting)."""
    return torch.maximum(torch.minimum(x, hi), lo)


def take(problem, index: torch.Tensor):
    """The problems ``index`` of a batch: ``problem.take(index)`` where the problem batches its
    context, else the problem itself (its cost broadcasts over any batch)."""
    return problem.take(index) if P.provides(problem, "take") else problem
