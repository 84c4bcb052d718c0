"""A trajectory problem as plain float64 arrays: what the compiled engine's kernels take.

A problem gives its own form (:meth:`TrajectoryProblem.kernel_form`); the engine never reads
its terms. Shapes: ``B`` problems, ``T`` way-points, ``d`` joints, ``A`` joint anchors, ``P``
position terms; way-point indices are non-negative.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
