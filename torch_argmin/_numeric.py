"""Running the solvers' arithmetic without any autograd bookkeeping.

Where a problem's derivatives are in closed form (the trajectory problems: no autograd anywhere
in evaluate, cost or the linear algebra), :func:`numeric` runs the solve in
``torch.inference_mode`` (measured: ~15 % less time per Newton iteration at B=1, where the count
of small tensor operations is what costs time); elsewhere in ``torch.no_grad``, which still lets a
problem differentiate internally. :func:`ordinary` turns the results back into ordinary tensors, so
that callers may modify them in place or use them in autograd (the layer's backward does).
Caches filled during a solve are built with ``torch.inference_mode(False)`` and ``torch.no_grad``
for the same reason (ordinary constants, no autograd graph kept alive).

So the closed-form path must not use autograd inside: a robot's ``fk_second_order`` and a
problem's ``pose_derivatives`` / ``joint_derivatives`` are analytic (as the protocols say); a
problem that needs autograd there should not declare them (it then gets the autograd path,
solved under ``torch.no_grad``).
"""
from __future__ import annotations

import dataclasses

import torch

from . import derivatives as D


def numeric(problem, hessian: str = "auto", offers=None):
    """The context to solve ``problem`` in: inference mode where nothing needs autograd
    (``offers``: the problem's :class:`~torch_argmin.protocols.Offers`, where the caller has them)."""
    return torch.inference_mode() if D.autograd_free(problem, hessian, offers) else torch.no_grad()


def ordinary(value):
    """``value`` with every inference tensor (also inside dataclasses, dicts, lists and tuples)
    replaced by an ordinary copy; other values are returned as they are."""
    if isinstance(value, torch.Tensor):
        return value.clone() if value.is_inference() else value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            setattr(value, f.name, ordinary(getattr(value, f.name)))
        return value
    if isinstance(value, dict):
        return {k: ordinary(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(ordinary(v) for v in value)
    return value
