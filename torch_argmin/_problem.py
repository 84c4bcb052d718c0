"""What the solvers need of any problem beyond ``cost``: its box, clipping into it, sub-batches,
the costs of candidate steps."""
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


def candidates(problem, x: torch.Tensor, d: torch.Tensor, steps: torch.Tensor, lo, hi, p: torch.Tensor,
               rows: torch.Tensor | None = None):
    """Candidates ``clip(x + s d)`` ``(R, K, *S)`` for every step ``s`` of ``steps (K,)`` and every
    row ``rows (R,)`` of ``x``, ``d (B, *S)`` and ``p (B, m)`` (default: all), and their costs
    ``(R, K)``, in one batched cost call (the line searches of Newton and of Algorithm 1)."""
    if rows is None:
        rows = torch.arange(x.shape[0], device=x.device)
    k = steps.numel()
    cand = clip(x[rows, None] + steps.reshape((1, k) + (1,) * (x.dim() - 1)) * d[rows, None], lo, hi)
    rep = rows.repeat_interleave(k)
    cost = take(problem, rep).cost(cand.reshape(-1, *x.shape[1:]), p[rep]).reshape(-1, k)
    return cand, cost
