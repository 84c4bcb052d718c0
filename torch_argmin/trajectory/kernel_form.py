"""A trajectory problem as plain float64 arrays: what the compiled engine's kernels take.

A problem gives its own form (:meth:`TrajectoryProblem.kernel_form`); the engine never reads
its terms. Shapes: ``B`` problems, ``T`` way-points, ``d`` joints, ``A`` joint anchors, ``P``
position terms; way-point indices are non-negative.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class KernelForm:
    """The chain (``robots.Robot.folded_chain``): ``k (d, 3, 3)``, ``u (d, 3)``, ``w (d, 3)``,
    ``tail (4, 4)``, ``rev (d,)`` 1.0 revolute / 0.0 prismatic. The joint terms: ``band (T, W)``
    (the lower band of ``Q``), ``rho_s (3,)`` smoothness weights, anchors ``a_way (A,)`` int64,
    ``a_rho (A,)``, ``a_tgt (B, A, d)``. The way-point terms: ``orient (4,)`` = (rho, roll,
    pitch, wrap), positions ``p_way (P,)`` int64, ``p_rho (P,)``, ``p_tgt (B, P, 3)``. The box
    ``lower``, ``upper (T, d)``. ``derived``: a dict for what a caller derives from these
    constants alone (shared by every form of the same weights and bounds; e.g. the engine's
    Gauss-Newton test), so that it is derived once."""

    k: np.ndarray
    u: np.ndarray
    w: np.ndarray
    tail: np.ndarray
    rev: np.ndarray
    band: np.ndarray
    rho_s: np.ndarray
    a_way: np.ndarray
    a_rho: np.ndarray
    a_tgt: np.ndarray
    orient: np.ndarray
    p_way: np.ndarray
    p_rho: np.ndarray
    p_tgt: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    derived: dict

    def chain(self) -> tuple:
        return self.k, self.u, self.w, self.tail, self.rev

    def terms(self, b: int) -> tuple:
        """The cost terms' arrays of problem ``b``, in the kernels' argument order."""
        return (self.rho_s, self.a_way, self.a_rho, self.a_tgt[b], self.orient, self.p_way,
                self.p_rho, self.p_tgt[b])


def _kinds():
    from .terms import KINDS

    return KINDS.values()


# -- lowering a composed problem onto the kernels' table (TrajectoryProblem.kernel_form) -------------
@functools.lru_cache(maxsize=256)
def _compiled_reason(cls, layout: tuple, chain: bool, m: int) -> str | None:
    """:meth:`TrajectoryProblem.why_not_compiled` for a class and a layout of terms ``((name, kind
    class, columns, knot), ...)``."""
    if not cls.library_cost_of_class():
        return f"{cls.__name__} redefines a cost member (the kernels compute the library's terms)"
    if not chain:
        return "its robot gives no folded_chain"
    for name, kind, _, _ in layout:
        if kind not in _kinds():
            return f"its term {name!r} ({kind.__name__}) is not a registered kind (terms.KINDS)"
        if not kind.kernel:
            return f"its term {name!r} ({kind.__name__}) has no compiled form yet"
    kinds = [kind.kind for _, kind, _, _ in layout]
    for kind in ("smoothness", "orientation"):
        if kinds.count(kind) > 1:
            return f"it has {kinds.count(kind)} {kind} terms (the kernels take one)"
    if _kernel_achieved_rows(layout, m) is None:
        return "its parameter's columns are not what the kernels' forward roll gives"
    return None


@functools.lru_cache(maxsize=256)
def _kernel_achieved_rows(layout: tuple, m: int):
    rows, c = [], 0
    while c < m:
        hit = next(((kind, knot, cols) for _, kind, cols, knot in layout if cols is not None and cols[0] == c
                    and kind.kind in ("joint_target", "position_target")), None)
        if hit is None:
            return None
        kind, knot, cols = hit
        rows.append((0 if kind.kind == "joint_target" else 1, knot))
        c = cols[1]
    out = np.array(rows, dtype=np.int64).reshape(-1, 2)
    out.flags.writeable = False
    return out



def _kernel_rows(terms, b: int, width: int) -> tuple:
    way = np.array([t.knot for t, _ in terms], dtype=np.int64)
    rho = np.array([float(t.weight.detach()) for t, _ in terms], dtype=np.float64)
    if not terms:
        return way, rho, np.zeros((b, 0, width))
    ys = torch.stack([y.detach().to("cpu", torch.float64).expand(b, width) for _, y in terms], 1)
    return way, rho, np.ascontiguousarray(ys.numpy())
