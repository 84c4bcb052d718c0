"""What the compiled kernels take and give, as data: NamedTuples of float64 / int64 arrays and
scalars (numba compiles them as typed tuples), and the codes they return as ``IntEnum``\\ s.

Shapes: ``T`` knots, ``d`` joints, ``A`` joint targets, ``P`` position targets, ``S`` link
spheres, ``K`` obstacles, ``m`` the parameter's width, ``B`` problems of a batch.

- :class:`Chain`: the robot (``robots.Robot.folded_chain``).
- :class:`Table`: the cost terms of a problem that do not change with ``p`` (weights, knots, the
  link spheres): one table evaluates any composition of the library's compiled term kinds.
- :class:`Targets`: the terms' targets, one problem (``(A, d)``, ``(P, 3)``, ``(K, 3)``) or a batch
  (a leading ``B``).
- :class:`Problem`: the chain, the table, the band of the joint terms' Hessian and the box.
- :class:`NewtonConstants`, :class:`LadderConstants`: the torch engine's constants by name (their
  one source is :mod:`torch_argmin._newton` and :mod:`torch_argmin.derivatives.damping`).
- :class:`NewtonRun`, :class:`AdaptRun`: a call's settings; :class:`NewtonOut`,
  :class:`AdaptOut`: its outputs, written by the kernels (a batch's rows).
"""
from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

import numpy as np


class Status(IntEnum):
    """A Newton solve's outcome (``modes.Status``: the names are the lower-case members)."""

    MAX_ITERS = 0
    CONVERGED = 1
    LINE_SEARCH_FAILED = 2
    NONFINITE = 3


class Stop(IntEnum):
    """Why Algorithm 1 stopped (``modes.StopReason``: the names are the lower-case members)."""

    NO_DECREASE = 0
    REACHED = 1
    MAX_ITERS = 2
    NONFINITE = 3
    SINGULAR = 4


def status_names(codes) -> list[str]:
    """Kernel codes ``(B,)`` -> the statuses' names."""
    return [Status(int(c)).name.lower() for c in codes]


def stop_names(codes) -> list[str]:
    return [Stop(int(c)).name.lower() for c in codes]


# the codes as the kernels read them (numba freezes module-level ints)
MAX_ITERS, CONVERGED, LINE_SEARCH_FAILED, NONFINITE = (int(s) for s in Status)
NO_DECREASE, REACHED, STOP_MAX_ITERS, STOP_NONFINITE, SINGULAR = (int(s) for s in Stop)
GOES_ON = -1  # a test that does not end the loop

# what the achieved parameter is made of, row by row (``Problem.parts``): the joints at a knot,
# the end-effector position at a knot, or continuation columns (obstacle centres)
PART_JOINTS, PART_POSITION, PART_CONTINUATION = 0, 1, 2


class Chain(NamedTuple):
    """``k (d, 3, 3)``, ``u (d, 3)``, ``w (d, 3)``, ``tail (4, 4)``, ``rev (d,)`` 1.0 revolute, 0.0
    prismatic (``robots.Robot.folded_chain``)."""

    k: np.ndarray
    u: np.ndarray
    w: np.ndarray
    tail: np.ndarray
    rev: np.ndarray


class Table(NamedTuple):
    """The cost terms. Smoothness ``rho_s (3,)`` (velocity, acceleration, jerk). Joint targets
    ``a_way (A,)`` int64 knots, ``a_rho (A,)``. The orientation at every knot ``orient (4,)`` =
    (rho, roll, pitch, wrap). Position targets ``p_way (P,)`` int64, ``p_rho (P,)``. Link spheres
    ``s_seg (S,)`` int64 (the segment from joint origin ``i`` to ``i + 1``, the last to the end
    effector), ``s_frac (S,)`` along it, ``s_next (S,)`` int64 the first sphere after its segment's
    (the spheres of a segment are consecutive: a segment out of reach is skipped at once). Obstacles: ``o_first``, ``o_last (K,)`` int64 (the link
    spheres ``[first, last)`` kept clear of each), ``o_rho (K,)`` weights, ``o_reach (K,)`` the
    distance between centres below which the hinge acts (link radius + obstacle radius + margin)."""

    rho_s: np.ndarray
    a_way: np.ndarray
    a_rho: np.ndarray
    orient: np.ndarray
    p_way: np.ndarray
    p_rho: np.ndarray
    s_seg: np.ndarray
    s_frac: np.ndarray
    s_next: np.ndarray
    o_first: np.ndarray
    o_last: np.ndarray
    o_rho: np.ndarray
    o_reach: np.ndarray


class Targets(NamedTuple):
    """Joint targets ``a (A, d)``, positions ``p (P, 3)``, obstacle centres ``o (K, 3)`` (a batch:
    ``(B, ...)`` each; Algorithm 1's maps: ``(..., m)``, the targets being ``base + map p``)."""

    a: np.ndarray
    p: np.ndarray
    o: np.ndarray


class Problem(NamedTuple):
    """The fixed part of a problem: ``chain``, ``table``, ``band (T, W)`` the lower band of the joint
    terms' Hessian ``Q`` (``band[t, k] = Q[t, t - k]``), the box ``lo``, ``hi (T, d)``, and ``parts
    (R, 2)`` int64 what the parameter is made of (rows ``(PART_*, knot or width)``; Algorithm 1)."""

    chain: Chain
    table: Table
    band: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    parts: np.ndarray


class NewtonConstants(NamedTuple):
    """The Newton solve's constants (those names of :mod:`torch_argmin._newton`, lower case)."""

    armijo: float
    halvings: int
    qp_rounds: int
    max_damping: float
    good_model: float
    fair_model: float
    relax: float
    halve: float
    grow: float
    poor_floor: float
    short_floor: float
    cap: float
    zero_below: float
    retry_growth: float
    retry_floor: float
    negligible: float
    slack_floor: float
    slack_eps: float
    extrapolate_model: float
    longer_step: float
    gn_keep: float
    ratio_guard: float
    stalled_eps: float
    qp_tiny: float
    extrapolate: np.ndarray  # (3,)


class LadderConstants(NamedTuple):
    """The damping ladder's constants (those names of :mod:`torch_argmin.derivatives.damping`)."""

    ladder: np.ndarray  # (3,)
    damping_start: float
    damping_growth: float
    damping_tries: int
    safety: float
    retry_above_start: float
    scale_offset: float


class NewtonRun(NamedTuple):
    """A Newton call: Gauss-Newton steps allowed, the projected-gradient tolerance, the iteration cap,
    the caller's round-off ``eps`` and the active-set tolerance."""

    gauss_newton: bool
    tol: float
    max_iters: int
    eps: float
    active_tol: float


class AdaptRun(NamedTuple):
    """An Algorithm 1 call: the step scales ``etas (E,)`` in the order tried, the iteration cap, the
    reach tolerance, least-cost candidate (else the largest eta that lowers the cost), bounds
    ignored (else the active variables held), the undamped solve (else the damped Cholesky), the
    active-set tolerance."""

    etas: np.ndarray
    max_iters: int
    tol: float
    min_cost: bool
    ignore_bounds: bool
    lu: bool
    active_tol: float


class NewtonOut(NamedTuple):
    """x, gradient ``(B, T, d)``; cost ``(B,)``; iterations, status (:class:`Status`),
    factorisations ``(B,)`` int64; damped ``(B,)`` bool; projected gradient ``(B,)``; active set
    ``(B, T, d)`` bool."""

    x: np.ndarray
    g: np.ndarray
    f: np.ndarray
    iters: np.ndarray
    status: np.ndarray
    rounds: np.ndarray
    damped: np.ndarray
    pg: np.ndarray
    active: np.ndarray

    @classmethod
    def empty(cls, b: int, T: int, d: int) -> "NewtonOut":
        return cls(np.empty((b, T, d)), np.empty((b, T, d)), np.empty(b), np.empty(b, np.int64),
                   np.empty(b, np.int64), np.empty(b, np.int64), np.empty(b, np.bool_), np.empty(b),
                   np.empty((b, T, d), np.bool_))


class AdaptOut(NamedTuple):
    """x ``(B, T, d)``; the last p ``(B, m)``; cost ``(B,)``; iterations, stop codes (:class:`Stop`)
    ``(B,)`` int64; damped ``(B,)`` bool; eta history ``(B, iters)``, cost history ``(B, iters + 1)``
    (NaN where no step); candidates scored ``(B,)`` int64."""

    x: np.ndarray
    p: np.ndarray
    f: np.ndarray
    iters: np.ndarray
    codes: np.ndarray
    damped: np.ndarray
    eta_hist: np.ndarray
    cost_hist: np.ndarray
    scored: np.ndarray

    @classmethod
    def empty(cls, b: int, T: int, d: int, m: int, max_iters: int) -> "AdaptOut":
        return cls(np.empty((b, T, d)), np.empty((b, m)), np.empty(b), np.empty(b, np.int64), np.empty(b, np.int64),
                   np.empty(b, np.bool_), np.full((b, max_iters), np.nan), np.full((b, max_iters + 1), np.nan),
                   np.empty(b, np.int64))


class Partials(NamedTuple):
    """A quantity's partials in the table's weights (one problem): smoothness ``rho_s (3,)``, joint
    targets ``a_rho (A,)``, the orientation ``orient (3,)`` (its weight, roll and pitch), positions
    ``p_rho (P,)``, obstacles ``o_rho (K,)`` (the entries of :class:`Table`)."""

    rho_s: np.ndarray
    a_rho: np.ndarray
    orient: np.ndarray
    p_rho: np.ndarray
    o_rho: np.ndarray


class VjpOut(NamedTuple):
    """The backward of a batch: ``u = -H_FF^{-1} v`` ``(B, T, d)``; damping, ok ``(B,)``; then ``<d/d
    theta grad_x f, u>`` for the table's constants ``theta``: the targets' ``a (B, A, d)``, ``p (B, P,
    3)``, ``o (B, K, 3)`` (the rows of :class:`Targets`), the weights' ``rho_s (B, 3)``, ``a_rho (B,
    A)``, ``orient (B, 3)`` (the orientation's weight, roll and pitch), ``p_rho (B, P)``, ``o_rho (B,
    K)`` (the entries of :class:`Table`)."""

    u: np.ndarray
    damping: np.ndarray
    ok: np.ndarray
    a: np.ndarray
    p: np.ndarray
    o: np.ndarray
    rho_s: np.ndarray
    a_rho: np.ndarray
    orient: np.ndarray
    p_rho: np.ndarray
    o_rho: np.ndarray

    @classmethod
    def empty(cls, b: int, T: int, d: int, table: Table) -> "VjpOut":
        A, P, K = table.a_way.shape[0], table.p_way.shape[0], table.o_first.shape[0]
        return cls(np.empty((b, T, d)), np.empty(b), np.empty(b, np.bool_), np.empty((b, A, d)), np.empty((b, P, 3)),
                   np.empty((b, K, 3)), np.empty((b, 3)), np.empty((b, A)), np.empty((b, 3)), np.empty((b, P)),
                   np.empty((b, K)))


def rows(value, lo: int, hi: int):
    """Rows ``lo:hi`` of a batch: an array, or a NamedTuple of arrays (each sliced)."""
    if isinstance(value, tuple):
        return type(value)(*(v[lo:hi] for v in value))
    return value[lo:hi]
