"""A trajectory problem: a robot, a horizon, bounds and a dict of named cost terms.

``f(xi, p) = sum_name terms[name]``, ``xi (B, T, d)``, ``p (B, m)`` with ``m`` the columns the
terms bind (``p=slice(...)``), ``lower <= xi <= upper`` (``(T, d)`` each). The terms' roles
(:mod:`torch_argmin.trajectory.terms`) give every problem the same structure: the joint terms'
constant band plus one ``d x d`` block per knot, which the structured derivatives exploit; a
problem whose terms the compiled kernels evaluate runs on the compiled engine (:meth:`kernel_form`).
"""
from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from .. import _cache, _checks
from .. import protocols as P
from .._problem import clip
from .entries import _ENTRIES, _Entries
from . import kernel_form as _kernel_form
from ..kernels.layout import Chain
from .kernel_form import KernelForm, _compiled_reason, _kernel_achieved_rows
from .parameters import ParameterModule, is_parameter
from .terms import BAND_WIDTH, KINDS, Term
from .terms.base import values_bytes

PAPER_T = 50


@dataclass
class PoseDerivatives:
    """Closed-form derivatives of the pose terms in every knot's end-effector pose.

    value ``(B,)``; grad_position ``(B, T, 3)``; grad_rotation ``(B, T, 3, 3)`` (only the last row
    is non-zero for the roll/pitch terms); curvature_position ``(B, T)``: the Hessian in a knot's
    position is ``curvature_position[b, t] * I_3``; hess_rotation_row ``(B, T, 3, 3)``: the
    Hessian in the rotation's last row. No cross terms between position and rotation.
    grad_row ``(B, T, 3)`` or None: where given, ``grad_rotation`` is zero but for its last row,
    which is ``grad_row``. gauss_newton_row ``(B, T, 3, 3)`` or None: the Gauss-Newton part of
    ``hess_rotation_row`` (positive semi-definite), where asked for.
    """

    value: torch.Tensor
    grad_position: torch.Tensor
    grad_rotation: torch.Tensor
    curvature_position: torch.Tensor
    hess_rotation_row: torch.Tensor
    grad_row: torch.Tensor | None = None
    gauss_newton_row: torch.Tensor | None = None


# The attributes a problem is built around: assigning one after construction is an AttributeError
# (the others that shape the cost are honoured: TrajectoryProblem.__setattr__).
FIXED = frozenset({"robot", "T", "dof", "param_dim", "dtype", "device", "mid"})


class TrajectoryProblem(ParameterModule):
    """``TrajectoryProblem(robot, T, bounds="urdf", terms={name: term})``.

    ``terms``: the cost, a dict of named terms (:mod:`torch_argmin.trajectory.terms`: ``Smoothness``,
    ``JointTarget``, ``PositionTarget``, ``Orientation``, ``PoseTarget``, ``SphereObstacles``); a
    term's target is a constant (``target=``) or columns of ``p`` (``p=slice(a, b)``), and
    ``param_dim`` (m) is the number of columns they bind (every column bound by some term).
    ``bounds``: ``"urdf"`` (the robot's limits), ``"paper"`` (the authors' Panda bounds) or a
    ``(lower, upper)`` pair, ``(d,)`` or ``(T, d)`` each.

    Attributes: ``robot``, ``T``, ``dof`` (= d), ``param_dim``, ``lower``/``upper (T, d)``, ``terms``
    (name -> the attached term: its ``weight``, ``target`` and the kind's own numbers are assignable,
    checked, and honoured). ``cost``, ``term_costs`` (name -> ``(B,)``), ``achieved``, ``clearance``
    (with obstacles). Runs on the compiled engine where every term is one the kernels evaluate
    (:meth:`why_not_compiled` says which is not).

    An ``nn.Module``: a term's weight (or target) given as an ``nn.Parameter`` is one of its
    parameters, named as :meth:`tensors` names it (``"via.weight"``), listed by ``parameters()``
    (and an ``ArgminLayer``'s), saved by ``state_dict()``; ``.double()``/``.float()`` and a layer's
    ``.to()`` convert the problem in place (the parameters stay the caller's objects), while
    :meth:`to` returns a converted copy (:mod:`torch_argmin.trajectory.parameters`).
    """

    gauss_newton_model = True  # pose_derivatives(..., gauss_newton=True) gives gauss_newton_row
    param_dim: int = 0

    def __init__(self, robot, T: int = PAPER_T, bounds="urdf", terms: dict | None = None):
        self._setup(robot, T, bounds)
        self.terms = self._attached(terms)
        self.param_dim = self._bound_columns()
        self._ready = True

    # -- construction -----------------------------------------------------------------------
    def _setup(self, robot, T, bounds):
        ParameterModule.__init__(self)
        self.robot = _check_robot(robot)
        self.dof = int(robot.dof)
        self.dtype, self.device = robot.dtype, robot.device
        self.T = _check_T(T)
        self.lower, self.upper = self._bounds(bounds)
        self.cache = _cache.Cache()  # the joint terms' band by value, ...: shared with take()'s copies

    def _attached(self, terms) -> "_Entries":
        if not isinstance(terms, dict) or not terms:
            raise ValueError(f"terms: expected a dict of named terms (name -> Smoothness(...), PositionTarget(...), "
                             f"...), got {terms!r}")
        out = {}
        for name, term in terms.items():
            out[name] = self._attach(name, term)
        return _Entries(self, "terms", out)

    def _attach(self, name, term) -> Term:
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"terms: expected names that are identifiers, got {name!r}")
        if not isinstance(term, Term):
            raise ValueError(f"terms[{name!r}]: expected a term (torch_argmin.trajectory.Smoothness, "
                             f"PositionTarget, ...), got {type(term).__name__}")
        out = term.attach(name, self.T, self.dof, self.dtype, self.device)
        if out.role == "knot":
            out.bind(self.robot)
        return out

    def _bound_columns(self) -> int:
        """``m``: the columns of ``p`` the terms bind, each bound by some term (a ValueError names a gap)."""
        bound = [t.columns for t in self.terms.values() if t.columns is not None]
        m = max((c.stop for c in bound), default=0)
        covered = np.zeros(m, dtype=bool)
        for c in bound:
            covered[c] = True
        if not covered.all():
            gap = int(np.flatnonzero(~covered)[0])
            raise ValueError(f"terms: column {gap} of p is bound by no term (p's width is what the terms bind: "
                             f"columns 0..{m - 1})")
        return m

    def _bounds(self, bounds):
        from .presets import PAPER_PANDA_LOWER_DEG, PAPER_PANDA_UPPER_DEG

        T, d = self.T, self.dof
        if isinstance(bounds, str):
            if bounds == "urdf":
                lo, hi = self.robot.lower, self.robot.upper
            elif bounds == "paper":
                if getattr(self.robot, "name", None) != "panda" or d != 7:
                    raise ValueError("bounds: 'paper' is the authors' Franka Panda preset, got a robot "
                                     f"{getattr(self.robot, 'name', type(self.robot).__name__)!r}")
                lo = torch.tensor(PAPER_PANDA_LOWER_DEG, dtype=torch.float64) * math.pi / 180
                hi = torch.tensor(PAPER_PANDA_UPPER_DEG, dtype=torch.float64) * math.pi / 180
            else:
                raise ValueError(f"bounds: expected 'urdf', 'paper' or a (lower, upper) pair, got {bounds!r}")
        else:
            try:
                lo, hi = bounds
            except (TypeError, ValueError):
                raise ValueError(f"bounds: expected 'urdf', 'paper' or a (lower, upper) pair, got {bounds!r}")
            for name, b in (("lower", lo), ("upper", hi)):
                _checks.tensor(f"bounds {name}", b, last=(d,), finite=False)
                if b.ndim not in (1, 2) or (b.ndim == 2 and b.shape[0] != T):
                    raise ValueError(f"bounds {name}: expected shape ({d},) or ({T}, {d}), got {tuple(b.shape)}")
                if torch.isnan(b).any():
                    raise ValueError(f"bounds {name}: expected no NaN")
        lo = lo.to(self.dtype).to(self.device).expand(T, d).clone()
        hi = hi.to(self.dtype).to(self.device).expand(T, d).clone()
        if bool((lo > hi).any()):
            raise ValueError("bounds: expected lower <= upper everywhere, got lower > upper at "
                             f"{(lo > hi).nonzero()[:3].tolist()} (way-point, joint)")
        return lo, hi

    # -- attributes after construction ------------------------------------------------------------
    def __setattr__(self, name, value):
        """After construction, an attribute that shapes the cost is either honoured (checked as the
        constructor checks it) or fixed (:data:`FIXED`, the cost methods: a clear AttributeError).
        Never silently ignored."""
        if name.startswith("_") or not self.__dict__.get("_ready", False):
            object.__setattr__(self, name, value)
            return
        if name in _METHODS_OF_THE_COST:
            raise AttributeError(f"{name}: a problem's {name} is its class's (the solvers read the class to "
                                 f"know which derivatives match the cost); subclass {type(self).__name__} instead")
        if name in FIXED:
            raise AttributeError(f"{name}: {type(self).__name__}.{name} is fixed at construction (it shapes "
                                 f"the variables or the parameter); build a new {type(self).__name__}"
                                 + (" or use .to(dtype, device)" if name in ("dtype", "device", "robot") else ""))
        if name in ("lower", "upper"):
            lo, hi = self._bounds((value, self.upper) if name == "lower" else (self.lower, value))
            object.__setattr__(self, name, lo if name == "lower" else hi)
            return
        self._assign(name, value)

    def _assign(self, name, value):
        """An attribute assigned after construction that is neither fixed nor the bounds."""
        if name in _PRESET_NAMES:  # (a preset's names: here the terms hold the cost's numbers)
            raise AttributeError(f"{name}: a {type(self).__name__}'s cost is its terms; assign a term's own "
                                 f"(problem.terms[name].weight = ..., .roll = ..., .target = ...)")
        if name == "terms":
            checked = self._checked_entries("terms", value)
            old = self.param_dim
            object.__setattr__(self, "terms", checked)
            if self._bound_columns() != old:
                raise ValueError(f"terms: the new terms bind {self._bound_columns()} columns of p, the problem "
                                 f"{old}; build a new problem")
            return
        object.__setattr__(self, name, value)

    def __copy__(self):
        new = type(self).__new__(type(self))
        new.__dict__.update(self.__dict__)
        for kind in _ENTRIES:  # entries that tell their own problem, not this one (and terms of its own)
            if kind in self.__dict__:
                entries = self.__dict__[kind]
                if kind == "terms":
                    entries = {k: copy.copy(t) for k, t in entries.items()}
                new.__dict__[kind] = _Entries(new, kind, entries)
        return new

    def __setstate__(self, state):  # unpickled or deep-copied: the entries tell this problem
        self.__dict__.update(state)
        for kind in _ENTRIES:
            if kind in state:
                self.__dict__[kind] = _Entries(self, kind, state[kind])

    def _put(self, **attrs) -> "TrajectoryProblem":
        """A copy with ``attrs`` set as they are (the caller has checked them)."""
        new = copy.copy(self)
        for name, value in attrs.items():
            new.__dict__[name] = _Entries(new, name, value) if name in _ENTRIES else value
        new._rebuild()
        return new

    def _rebuild(self) -> None:
        """What follows a change of the problem's own entries (the presets rebuild their terms)."""

    def _checked_entries(self, kind: str, value) -> "_Entries":
        """``terms`` (or a preset's ``weights`` / ``context``) replaced whole: the same names, each checked."""
        old = self.__dict__[kind]
        if not isinstance(value, dict) or set(value) != set(old):
            got = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise ValueError(f"{kind}: expected a dict with the names {sorted(old)} (the problem's), got {got}")
        return _Entries(self, kind, {k: self._set_entry(kind, k, v) for k, v in value.items()})

    def _set_entry(self, kind: str, name: str, value):
        """One entry of ``terms`` assigned: attached (the caller stores it)."""
        if name not in self.__dict__[kind]:
            raise ValueError(f"{name}: not one of the problem's {kind} ({sorted(self.__dict__[kind])})")
        new = self._attach(name, value)
        old = self.__dict__[kind][name]
        if new.columns != old.columns:
            raise ValueError(f"terms[{name!r}]: expected the columns of p of the term it replaces "
                             f"({old.columns}), got {new.columns}")
        return new

    def __repr__(self) -> str:
        terms = ", ".join(f"{k}={t.describe()}" for k, t in self.terms.items())
        return (f"{type(self).__name__}(robot={getattr(self.robot, 'name', type(self.robot).__name__)!r}, T={self.T}, "
                f"m={self.param_dim}, batch={self.batch_size}, terms={{{terms}}})")

    # -- the terms by role ------------------------------------------------------------------------
    def _role(self, role: str) -> list:
        return [t for t in self.terms.values() if t.role == role]

    def anchor_terms(self, p) -> list:
        """The joint targets and their targets at ``p``: ``[(JointTarget, (B | 1, d))]``."""
        return [(t, t.target_at(p)) for t in self.terms.values() if t.kind == "joint_target"]

    def position_terms(self, p) -> list:
        """The position targets and their targets at ``p``: ``[(PositionTarget, (B | 1, 3))]``."""
        return [(t, t.target_at(p)) for t in self.terms.values() if t.kind == "position_target"]

    @property
    def closed_form_available(self) -> bool:
        """Whether the derivatives are in closed form: every pose term's kind has them (the knot
        terms, obstacles, then join them by autograd: ``derivatives.structured.knot_part``) and
        every term is a registered kind (a subclass of a kind is not trusted with its parent's)."""
        return self.structure_available and all(t.closed_form for t in self._role("pose"))

    @property
    def structure_available(self) -> bool:
        """Whether every term is a registered kind (``terms.KINDS``): a subclass that changes a kind's
        value would otherwise be solved with its parent's band, closed forms and kernels; such a
        problem takes the generic autograd path."""
        return all(_registered(t) for t in self.terms.values())

    @property
    def knot_terms(self) -> list:
        return self._role("knot")

    # -- batching ---------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """Batch size of the constant targets (1 where they broadcast)."""
        return max([t.shape[0] for term in self.terms.values() for t in term.batched().values()] + [1])

    def take(self, index: torch.Tensor) -> "TrajectoryProblem":
        """A shallow copy whose batched constants are their rows ``index`` (broadcast ones are kept)."""
        return self._put(terms={k: t.taken(index) for k, t in self.terms.items()})

    def to(self, dtype=None, device=None) -> "TrajectoryProblem":
        """A copy on another dtype and/or device: the robot (``robot.to``), the terms' tensors and the
        bounds converted (a weight that requires grad is converted too, so the copy's weight is no
        longer the caller's leaf unless dtype and device are unchanged)."""
        dtype = self.dtype if dtype is None else dtype
        device = self.device if device is None else torch.device(device)
        if dtype == self.dtype and device == self.device:
            return self
        if not P.provides(self.robot, "to"):
            raise ValueError(f"dtype/device: the robot {type(self.robot).__name__} has no to(dtype, device)")
        robot = self.robot.to(dtype=dtype, device=device)
        return self._converted(robot)

    def _converted(self, robot) -> "TrajectoryProblem":
        conv = lambda t: t.to(dtype=robot.dtype, device=robot.device)  # noqa: E731
        return self._put(robot=robot, dtype=robot.dtype, device=robot.device, lower=conv(self.lower),
                         upper=conv(self.upper), cache=_cache.Cache(),
                         terms={k: t.converted(robot.dtype, robot.device) for k, t in self.terms.items()})

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every tensor the cost depends on besides ``xi`` and ``p``, ``"<term>.<name>"`` -> tensor."""
        return {f"{k}.{n}": v for k, term in self.terms.items() for n, v in term.tensors().items()}

    def with_tensors(self, mapping: dict) -> "TrajectoryProblem":
        """A copy whose tensors named in ``mapping`` (the names of :meth:`tensors`) are the given
        ones, each of the shape, dtype and device of the one it replaces; this problem is unchanged."""
        _check_replacements(self, mapping)
        terms = {k: copy.copy(t) for k, t in self.terms.items()}
        for key, t in mapping.items():
            name, attr = key.split(".", 1)
            try:  # the checks an assignment gets, named as the caller named the tensor
                checked = terms[name]._constant(t) if attr == "target" else terms[name]._checked(attr, t)
            except ValueError as exc:
                raise ValueError(f"params: {key!r}: {exc}") from None
            object.__setattr__(terms[name], attr, checked)
        return self._put(terms=terms)

    # -- checks -----------------------------------------------------------------------------
    def check(self, xi: torch.Tensor | None = None, p: torch.Tensor | None = None,
              names: tuple[str, str] = ("xi", "p")) -> int:
        """Validate ``xi (B, T, d)`` and ``p (B, m)``; returns B. ``names``: how the caller calls
        them, for the error messages."""
        nx, np_ = names
        if p is not None:  # (once a call: the entry points check p once)
            self.check_parameters()
        b = None
        if xi is not None:
            _checks.tensor(nx, xi, ndim=3, last=(self.T, self.dof), dtype=self.dtype, device=self.device)
            b = xi.shape[0]
        if p is not None:
            _checks.tensor(np_, p, ndim=2, last=(self.param_dim,), dtype=self.dtype, device=self.device)
            if b is not None and p.shape[0] != b:
                raise ValueError(f"{np_}: expected batch size {b} (that of {nx}), got {p.shape[0]}")
            b = p.shape[0]
        if b is not None:
            for k, v in self._batched_named().items():
                _checks.batch(k, v, b)
        return b

    def check_parameters(self) -> None:
        for term in self.terms.values():
            for name in term._assignable:
                value = term.__dict__.get(name)
                if is_parameter(value):
                    term._constant(value) if name == "target" else term._checked(name, value)

    def _batched_named(self) -> dict:
        return {f"{k}.{n}": v for k, term in self.terms.items() for n, v in term.batched().items()}

    # -- the cost ---------------------------------------------------------------------------
    def joint_terms(self, xi, p) -> dict[str, torch.Tensor]:
        """The joint terms' values, name -> ``(B,)``."""
        return {t.name: t.value(xi, p) for t in self._role("joint")}

    def pose_terms(self, position, rotation, p) -> dict[str, torch.Tensor]:
        """The pose terms as functions of every knot's end-effector pose, name -> ``(B,)``:
        ``position (B, T, 3)``, ``rotation (B, T, 3, 3)``."""
        return {t.name: t.pose_value(position, rotation, p) for t in self._role("pose")}

    def knot_values(self, xi, p) -> dict[str, torch.Tensor]:
        """The knot terms' values (obstacles), name -> ``(B,)``."""
        return {t.name: t.knot_value(xi, p, self.robot) for t in self._role("knot")}

    def waypoint_terms(self, xi, p) -> dict[str, torch.Tensor]:
        """The pose and knot terms, name -> ``(B,)``. Where the pose terms read only the rotation's
        last row and the positions at their knots (orientation and position targets), only those
        are computed (a few times cheaper than the full pose at every knot; the same to rounding)."""
        pose = self._role("pose")
        out = {}
        if (pose and type(self).pose_terms is TrajectoryProblem.pose_terms  # (a subclass's own: the full pose)
                and all(t.reads in ("last_row", "position") for t in pose) and P.provides(self.robot, "rotation_last_row")):
            row = self.robot.rotation_last_row(xi) if any(t.reads == "last_row" for t in pose) else None
            positioned = [t for t in pose if t.reads == "position"]
            pos = self.robot.fk(xi[:, [t.knot for t in positioned]]).position if positioned else None
            k = 0
            for t in pose:
                if t.reads == "last_row":
                    out[t.name] = t.per_waypoint_row(row).sum(-1)
                else:
                    out[t.name] = t.value_at(pos[:, k], p)
                    k += 1
        elif pose:
            fk = self.robot.fk(xi)
            out.update(self.pose_terms(fk.position, fk.rotation, p))
        out.update(self.knot_values(xi, p))
        return out

    def pose_cost(self, position, rotation, p) -> torch.Tensor:
        return _total(self.pose_terms(position, rotation, p), position)

    def term_costs(self, xi: torch.Tensor, p: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every term's value, name -> ``(B,)`` (the joint terms, then the pose and knot terms); they
        add up to :meth:`cost`."""
        return {**self.joint_terms(xi, p), **self.waypoint_terms(xi, p)}

    def cost(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``xi (B, T, d)``, ``p (B, m)`` -> ``(B,)``."""
        return self.joint_cost(xi, p) + self.waypoint_cost(xi, p)

    def joint_cost(self, xi, p) -> torch.Tensor:
        return _total(self.joint_terms(xi, p), xi)

    def waypoint_cost(self, xi, p) -> torch.Tensor:
        return _total(self.waypoint_terms(xi, p), xi)

    def clearance(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The smallest surface-to-surface distance between the arm's link spheres and the obstacles
        over all knots and obstacle terms: ``xi (B, T, d)``, ``p (B, m)`` -> ``(B,)`` (negative where
        they overlap)."""
        obstacles = [t for t in self._role("knot") if t.kind == "sphere_obstacles"]
        if not obstacles:
            raise ValueError(f"clearance: {type(self).__name__} has no SphereObstacles term")
        self.check(xi, p)
        return torch.stack([t.clearance(xi, p, self.robot) for t in obstacles]).amin(0)

    # -- closed-form derivatives (the structured path's fast form) ------------------------------
    def band(self) -> torch.Tensor:
        """Lower band ``(T, 4)`` of ``Q``, where the joint terms' Hessian is ``kron(Q, I_d)``."""
        joint = self._role("joint")
        if not joint:  # (no joint term: Q = 0)
            return torch.zeros(self.T, BAND_WIDTH, dtype=self.dtype, device=self.device)
        return sum(t.band(self.T) for t in joint)

    def joint_derivatives(self, xi, p):
        """Value ``(B,)`` and gradient ``(B, T, d)`` of the joint terms, in closed form."""
        value, grad = 0.0, torch.zeros_like(xi)
        for t in self._role("joint"):
            v, g = t.value_and_gradient(xi, p)
            value, grad = value + v, grad + g
        if not isinstance(value, torch.Tensor):
            value = torch.zeros(xi.shape[0], dtype=xi.dtype, device=xi.device)
        return value, grad

    def pose_derivatives(self, position, rotation, p, gauss_newton: bool = False) -> PoseDerivatives:
        """The pose terms in closed form (orientations and position targets; see
        :attr:`closed_form_available`); ``gauss_newton``: also the orientations' Gauss-Newton Hessian."""
        b, T = rotation.shape[0], rotation.shape[1]
        zeros = lambda *s: torch.zeros(*s, dtype=position.dtype, device=position.device)  # noqa: E731
        value, g_row, h_row = zeros(b), zeros(b, T, 3), zeros(b, T, 3, 3)
        gn_row = zeros(b, T, 3, 3) if gauss_newton else None
        g_pos, curv = zeros(b, T, 3), zeros(b, T)
        for t in self._role("pose"):
            if t.kind == "orientation":
                v, g, h, gn = t.derivatives(rotation, gauss_newton)
                value, g_row, h_row = value + v.sum(-1), g_row + g, h_row + h
                if gauss_newton:
                    gn_row = gn_row + gn
            elif t.kind == "position_target":
                v, g, c = t.pose_derivatives(position, rotation, p)
                value = value + v
                g_pos[:, t.knot] += g
                curv[:, t.knot] += c
            else:
                raise ValueError(f"pose_derivatives: {t.describe()} has no closed form")
        g_rot = torch.nn.functional.pad(g_row[..., None, :], (0, 0, 2, 0))
        return PoseDerivatives(value, g_pos, g_rot, curv, h_row, grad_row=g_row, gauss_newton_row=gn_row)

    def target_tangents(self, dp) -> tuple[list, list]:
        """How the targets move when ``p`` moves by ``dp (B, m)``: ``([(JointTarget, (B, d))],
        [(PositionTarget, (B, 3))])``, the terms that see ``p`` (what the closed-form ``C dp`` needs)."""
        anchors = [(t, t.tangent(dp)) for t, _ in self.anchor_terms(dp) if t.columns is not None]
        positions = [(t, t.tangent(dp)) for t, _ in self.position_terms(dp) if t.columns is not None]
        return anchors, positions

    # -- Algorithm 1's forward roll ------------------------------------------------------------------
    def achieved(self, xi: torch.Tensor) -> torch.Tensor:
        """The parameter the trajectory achieves, column by column of ``p``: ``(B, T, d) -> (B, m)``
        (a joint target's ``q_knot``, a position or pose target's ``x(q_knot)``). Columns no term
        achieves (an obstacle's centre) are NaN: Algorithm 1 moves them as a continuation
        parameter (:attr:`continuation`)."""
        out = torch.full((xi.shape[0], self.param_dim), float("nan"), dtype=xi.dtype, device=xi.device)
        done = torch.zeros(self.param_dim, dtype=torch.bool)
        for t in self.terms.values():
            if t.columns is not None and t.achieves and not bool(done[t.columns].any()):
                out[:, t.columns] = t.achieved(xi, self.robot)
                done[t.columns] = True
        return out

    @property
    def continuation(self) -> torch.Tensor:
        """``(m,)`` bool: the columns of ``p`` no term achieves (obstacle centres)."""
        done = torch.zeros(self.param_dim, dtype=torch.bool)
        for t in self.terms.values():
            if t.columns is not None and t.achieves:
                done[t.columns] = True
        return ~done

    def initial_guess(self, p: torch.Tensor) -> torch.Tensor:
        """A start for the solver: ``p (B, m)`` -> ``xi0 (B, T, d)`` inside the bounds."""
        lo, hi = self.lower, self.upper
        mid = torch.where(torch.isfinite(lo) & torch.isfinite(hi), 0.5 * (lo + hi),
                          self.clip(torch.zeros_like(lo)))  # infinite bounds: 0, clipped
        return mid.expand(p.shape[0], self.T, self.dof).clone()

    def clip(self, xi: torch.Tensor) -> torch.Tensor:
        return clip(xi, self.lower, self.upper)

    # -- the compiled engine's form -------------------------------------------------------------
    def why_not_compiled(self) -> str | None:
        """Why the compiled kernels do not evaluate this cost (None where they do); decided once per
        class and layout of terms."""
        layout = tuple((k, type(t), t.columns and (t.columns.start, t.columns.stop), t.knot) for k, t in self.terms.items())
        return _compiled_reason(type(self), layout, P.provides(self.robot, "folded_chain"), self.param_dim)

    def kernel_form(self, p: torch.Tensor) -> KernelForm | None:
        """This problem at ``p (B, m)`` as the kernels' data (:class:`KernelForm`), what the compiled
        engine takes; None where they would not compute this cost (:meth:`why_not_compiled`). Each
        term lowers itself onto the kernels' table (``Term.lower``)."""
        if self.why_not_compiled() is not None:
            return None

        def make():  # what does not depend on p or the constant targets, once per values
            chain = self.robot.folded_chain()
            arr = lambda t: np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())  # noqa: E731
            table, parts, maps, owners = _kernel_form.lowered(self)
            return dict(chain=Chain(chain.k, chain.u, chain.w, chain.tail, np.array(chain.revolute, dtype=np.float64)),
                        table=table, band=arr(self.band()), lower=arr(self.lower), upper=arr(self.upper),
                        parts=parts, maps=maps, owners=owners, derived={})

        static = self.cache.get("kernel form", self.static_key(), make)
        return KernelForm(targets=_kernel_form.targets(self, p), **static)

    def static_key(self, targets: bool = False) -> tuple:
        """What the problem's cached constants (the band, the compiled form's static arrays) are
        made of, by value: the terms' kinds, knots and numbers (not their constant targets, which
        the compiled form takes at every call, unless ``targets``) and the bounds' bytes. Never by the
        tensors' identities or versions: a fresh tensor can get a freed one's ``id``, and a solve
        must see every replacement and every in-place change."""
        structure, tensors = [], [self.lower, self.upper]
        for t in self.terms.values():
            s, ts = t.key_parts(targets)
            structure.append(s)
            tensors.extend(ts)
        return (self.T, tuple(structure), values_bytes(tensors))

    def kernel_achieved(self) -> np.ndarray:
        """What the parameter is made of, as the kernels' rows ``(part, knot or width)`` ``(R, 2)``
        int64 in column order: the joints ``(d,)`` at a knot, its end-effector position ``(3,)``
        (what :meth:`achieved` gives), or continuation columns (:attr:`continuation`)."""
        layout = tuple((k, type(t), t.columns and (t.columns.start, t.columns.stop), t.knot) for k, t in self.terms.items())
        rows = _kernel_achieved_rows(layout, self.param_dim)
        if rows is None:
            raise ValueError("kernel_achieved: the parameter's columns are not what the kernels' forward roll gives")
        return rows

    def library_cost(self) -> bool:
        """Whether every member that defines this cost is the library class's own (so that the
        compiled kernels and the CasADi form compute this cost)."""
        return type(self).library_cost_of_class()

    @classmethod
    def library_cost_of_class(cls) -> bool:
        return _library_cost(cls)

    # -- the CasADi form (the IPOPT baseline, torch_argmin.ipopt) ---------------------------------
    def symbolic_constants(self) -> dict[str, torch.Tensor]:
        """The constant targets the CasADi form takes as the NLP's parameters after ``p``, in
        order: name -> ``(B | 1, width)``."""
        return {f"{k}.target": t.target for k, t in self.terms.items() if t.target is not None}

    def context_sizes(self) -> dict[str, int]:
        """:meth:`symbolic_constants`' names and widths, in order."""
        return {k: int(v.shape[-1]) for k, v in self.symbolic_constants().items()}

    def symbolic_cost(self, ca, sym) -> object:
        """The cost as a CasADi expression (``sym``: :class:`~torch_argmin.trajectory.symbolic.Symbolic`),
        the terms' own forms summed in the order of :meth:`cost`."""
        f = 0
        order = self._role("joint") + self._role("pose") + self._role("knot")
        for t in order:
            f = f + t.symbolic(ca, sym)
        return f

    def symbolic_name(self, term) -> str:
        """The name of ``term``'s constant target among :meth:`symbolic_constants`."""
        return f"{term.name}.target"


def _registered(term) -> bool:
    return type(term) in KINDS.values()


def _total(values: dict, like: torch.Tensor) -> torch.Tensor:
    out = None
    for v in values.values():
        out = v if out is None else out + v
    return torch.zeros(like.shape[0], dtype=like.dtype, device=like.device) if out is None else out


def _check_replacements(problem, mapping: dict) -> None:
    names = problem.tensors()
    for k, t in mapping.items():
        if k not in names:
            raise ValueError(f"params: {k!r} is not a tensor of {type(problem).__name__} (its tensors: "
                             f"{sorted(names)})")
        old = names[k]
        if not isinstance(t, torch.Tensor) or t.shape != old.shape or t.dtype != old.dtype or t.device != old.device:
            got = f"{tuple(t.shape)} {t.dtype} on {t.device}" if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"params: expected {k!r} of shape {tuple(old.shape)}, {old.dtype} on {old.device} "
                             f"(that of the problem's), got {got}")


def _check_robot(robot):
    """``robot`` has what the problems read of it (a TypeError naming ``robot`` otherwise)."""
    missing = [m for m in ("fk", "dof", "dtype", "device", "lower", "upper") if not hasattr(robot, m)]
    if missing:
        hint = f" (robots.load({robot!r}) gives one)" if isinstance(robot, str) else ""
        raise TypeError(f"robot: expected a robot model such as robots.load(name){hint}, got "
                        f"{type(robot).__name__} without {missing}")
    return robot


def _check_T(T) -> int:
    if not isinstance(T, int) or isinstance(T, bool) or T < 4:
        raise ValueError(f"T: expected an int >= 4 (third differences need four way-points), got {T!r}")
    return T


@functools.lru_cache(maxsize=256)
def _library_cost(cls) -> bool:
    base = next((c for c in cls.__mro__ if c in _LIBRARY_PROBLEMS), None)
    return base is not None and all(getattr(cls, name) is getattr(base, name) for name in _COST_MEMBERS)


_LIBRARY_PROBLEMS: tuple = (TrajectoryProblem,)  # the presets add themselves (presets.py)
_PRESET_NAMES = frozenset({"weights", "roll", "pitch", "wrap_roll", "context"})
# the members a subclass may not redefine for the compiled kernels and the CasADi form to compute its cost
_COST_MEMBERS = ("cost", "term_costs", "joint_cost", "waypoint_cost", "joint_terms", "waypoint_terms", "knot_values",
                 "pose_terms", "pose_cost", "anchor_terms", "position_terms", "symbolic_cost", "joint_derivatives",
                 "pose_derivatives", "target_tangents", "band", "achieved", "kernel_achieved", "_rebuild")
# the methods that define the cost or what the solvers read of it: refused as instance attributes
_METHODS_OF_THE_COST = frozenset(_COST_MEMBERS) | frozenset(P.STANDS_FOR) | frozenset(
    m for v in P.STANDS_FOR.values() for m in v) | {"kernel_form", "static_key", "clearance", "why_not_compiled",
                                                    "library_cost"}
