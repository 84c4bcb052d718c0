"""A trajectory problem as the compiled kernels' data: what the compiled engine takes.

A problem gives its own form (:meth:`TrajectoryProblem.kernel_form`); the engine never reads its
terms. Each compiled term kind lowers itself onto the kernels' term table (its ``lower(rows)``
method adds its rows to a :class:`TableRows`); its targets fill one of the table's target slots
(``kernel_slot``: ``"a"`` joint targets, ``"p"`` positions, ``"o"`` obstacle centres), a constant or
columns of ``p``. Shapes: ``B`` problems, ``T`` knots, ``d`` joints; the layouts are those of
:mod:`torch_argmin.kernels.layout` (numpy only: building a form needs no numba).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from ..kernels.layout import PART_CONTINUATION, PART_JOINTS, PART_POSITION, Chain, Problem, Table, Targets

SLOT_WIDTH = {"a": None, "p": 3, "o": 3}  # a target row's width (None: the robot's dof)


@dataclass(frozen=True)
class KernelForm:
    """``chain``, ``table`` (the terms' weights, knots and link spheres), ``band (T, W)`` the lower
    band of the joint terms' Hessian ``Q``, the box ``lower``, ``upper (T, d)``, ``parts (R, 2)`` what
    the parameter is made of (:data:`~torch_argmin.kernels.layout.PART_JOINTS` ...), ``maps`` how
    the targets follow ``p`` (``Targets`` of ``(rows, width, m)``: the targets at ``p + dp`` are
    those at ``p`` plus ``maps dp``), ``targets`` at the form's ``p`` (a batch: ``(B, rows,
    width)`` each). ``owners``: where each term's tensors sit in the table, ``{term name: {attribute:
    (field, start, stop)}}`` (a field of :class:`~torch_argmin.kernels.layout.Targets` or
    :class:`~torch_argmin.kernels.layout.Partials`; the kinds' ``kernel_partials``): how the compiled
    backward's partials become the tensors' gradients. ``derived``: a dict for what a caller
    derives from these constants alone (shared by every form of the same weights and bounds), so
    that it is derived once."""

    chain: Chain
    table: Table
    band: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    parts: np.ndarray
    maps: Targets
    targets: Targets
    owners: dict
    derived: dict

    def problem(self) -> Problem:
        """The fixed part as the kernels take it."""
        return Problem(self.chain, self.table, self.band, self.lower, self.upper, self.parts)


class TableRows:
    """The rows the compiled term kinds lower onto (:meth:`Term.lower`), then :meth:`table`."""

    def __init__(self):
        self.rho_s = np.zeros(3)
        self.orient = np.zeros(4)
        self.joint, self.position = [], []  # (knot, weight)
        self.s_seg, self.s_frac, self.s_next = [], [], []
        self.obstacles = []  # (first sphere, last sphere, weight, reach)

    def smoothness(self, rho) -> None:
        self.rho_s = self.rho_s + np.asarray(rho, dtype=np.float64)

    def joint_target(self, knot: int, weight: float) -> None:
        self.joint.append((knot, weight))

    def position_target(self, knot: int, weight: float) -> None:
        self.position.append((knot, weight))

    def orientation(self, weight: float, roll: float, pitch: float, wrap: bool) -> None:
        self.orient = np.array([weight, roll, pitch, 1.0 if wrap else 0.0])

    def spheres(self, segment, fraction, weight: float, reach) -> None:
        """Link spheres ``segment``, ``fraction (S,)`` kept clear of one obstacle per ``reach`` entry."""
        first = len(self.s_seg)
        segment = [int(s) for s in segment]
        for k in range(len(segment)):  # the first sphere of the next segment
            nxt = next((j for j in range(k, len(segment)) if segment[j] != segment[k]), len(segment))
            self.s_next.append(first + nxt)
        self.s_seg.extend(segment)
        self.s_frac.extend(float(f) for f in fraction)
        for r in reach:
            self.obstacles.append((first, len(self.s_seg), weight, float(r)))

    def table(self) -> Table:
        i64 = lambda v: np.array(v, dtype=np.int64).reshape(-1)  # noqa: E731
        f64 = lambda v: np.array(v, dtype=np.float64).reshape(-1)  # noqa: E731
        ob = self.obstacles
        return Table(self.rho_s, i64([k for k, _ in self.joint]), f64([w for _, w in self.joint]), self.orient,
                     i64([k for k, _ in self.position]), f64([w for _, w in self.position]), i64(self.s_seg),
                     f64(self.s_frac), i64(self.s_next), i64([o[0] for o in ob]), i64([o[1] for o in ob]), f64([o[2] for o in ob]),
                     f64([o[3] for o in ob]))


ROW_LISTS = {"a_rho": "joint", "p_rho": "position", "o_rho": "obstacles"}  # Partials field -> TableRows list


def lowered(problem) -> tuple:
    """The static part of ``problem``'s form: ``(table, parts, maps, owners)``."""
    rows = TableRows()
    spans = {}
    for t in problem.terms.values():
        before = {f: len(getattr(rows, lst)) for f, lst in ROW_LISTS.items()}
        t.lower(rows)
        spans[t.name] = {f: (before[f], len(getattr(rows, lst))) for f, lst in ROW_LISTS.items()}
    m, d = problem.param_dim, problem.dof
    maps = {}
    for slot, width in SLOT_WIDTH.items():
        width = width or d
        terms = [t for t in problem.terms.values() if t.kernel_slot == slot]
        mp = np.zeros((sum(t.kernel_rows for t in terms), width, m))
        r = 0
        for t in terms:
            if t.columns is not None:
                for k in range(t.kernel_rows):
                    mp[r + k, :, t.columns.start + k * width:t.columns.start + (k + 1) * width] = np.eye(width)
            spans[t.name][slot] = (r, r + t.kernel_rows)
            r += t.kernel_rows
        maps[slot] = mp
    owners = {}
    for t in problem.terms.values():
        own = {}
        for attr, where in t.kernel_partials.items():
            if isinstance(where, tuple):  # a fixed entry of a field
                own[attr] = (where[0], where[1], where[1] + 1)
            else:
                own[attr] = (where, *spans[t.name][where])
        owners[t.name] = own
    return rows.table(), problem.kernel_achieved(), Targets(maps["a"], maps["p"], maps["o"]), owners


def targets(problem, p: torch.Tensor) -> Targets:
    """The targets at ``p (B, m)``, slot by slot: ``(B, rows, width)`` float64 each (in numpy: this
    runs at every compiled call)."""
    b, d = p.shape[0], problem.dof
    pn = None
    slots = {slot: [] for slot in SLOT_WIDTH}
    for t in problem.terms.values():
        if t.kernel_slot is not None:
            slots[t.kernel_slot].append(t)
    out = []
    for slot, width in SLOT_WIDTH.items():
        width = width or d
        terms = slots[slot]
        arr = np.empty((b, sum(t.kernel_rows for t in terms), width))
        r = 0
        for t in terms:
            if t.columns is not None:
                if pn is None:
                    pn = p.detach().to("cpu", torch.float64).numpy()
                y = pn[:, t.columns]
            else:
                y = t.target.detach().to("cpu", torch.float64).numpy()
            arr[:, r:r + t.kernel_rows, :] = y.reshape(y.shape[0], t.kernel_rows, width)  # (a constant: broadcast)
            r += t.kernel_rows
        out.append(arr)
    return Targets(*out)


def _kinds():
    from .terms import KINDS

    return KINDS.values()


# -- which compositions the kernels compute (TrajectoryProblem.why_not_compiled) ----------------------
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
    """What the parameter is made of, column block by column block, as rows ``(part, knot or
    width)``: the joints or the end position at a knot (a term that achieves its target), or
    continuation columns (an obstacle's centres); None where the blocks do not tile ``0 .. m``."""
    rows, c = [], 0
    while c < m:
        hit = next(((kind, knot, cols) for _, kind, cols, knot in layout if cols is not None and cols[0] == c
                    and kind.kernel), None)
        if hit is None:
            return None
        kind, knot, cols = hit
        if kind.kind == "joint_target":
            rows.append((PART_JOINTS, knot))
        elif kind.kind == "position_target":
            rows.append((PART_POSITION, knot))
        elif not kind.achieves:
            rows.append((PART_CONTINUATION, cols[1] - cols[0]))
        else:
            return None
        c = cols[1]
    out = np.array(rows, dtype=np.int64).reshape(-1, 2)
    out.flags.writeable = False
    return out
