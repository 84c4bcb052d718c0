"""The paper's three trajectory problems (docs/design.md, section 4) on any robot with the Robot interface.

A problem is ``f(xi, p)`` over trajectories ``xi (B, T, d)`` and parameters ``p (B, m)``, with
bounds ``lower <= xi <= upper`` (``(T, d)`` each). Its cost splits into *joint* terms (quadratic,
constant banded Hessian: :meth:`TrajectoryProblem.band`) and *way-point* terms (block-diagonal
Hessian: :meth:`TrajectoryProblem.waypoint_cost`), which the structured derivatives exploit.
"""
from __future__ import annotations

import copy
import math
import weakref
from dataclasses import dataclass

import numpy as np
import torch

from .. import _cache, _checks
from .. import protocols as P
from .._problem import clip
from .kernel_form import KernelForm
from .terms import BAND_WIDTH, JointAnchor, Orientation, Position, Smoothness, radians_from_degrees

# The authors' published settings (docs/design.md, section 4).
PAPER_T = 50
PAPER_SMOOTHNESS = dict(rho_v=100.0, rho_a=1000.0, rho_j=10000.0)
PAPER_ROLL = radians_from_degrees(-87.2)
PAPER_PITCH = radians_from_degrees(-41.0)
# The authors' joint bounds for the Franka Panda, degrees (the URDF's limits differ a little).
PAPER_PANDA_LOWER_DEG = (-165.0, -100.0, -165.0, -165.0, -165.0, -1.0, -165.0)
PAPER_PANDA_UPPER_DEG = (165.0, 101.0, 165.0, 1.0, 165.0, 214.0, 165.0)


@dataclass
class PoseDerivatives:
    """Closed-form derivatives of the way-point terms in every way-point's end-effector pose.

    value ``(B,)``; grad_position ``(B, T, 3)``; grad_rotation ``(B, T, 3, 3)`` (only the last row
    is non-zero for the roll/pitch terms); curvature_position ``(B, T)``: the Hessian in a
    way-point's position is ``curvature_position[b, t] * I_3``; hess_rotation_row ``(B, T, 3, 3)``:
    the Hessian in the rotation's last row. No cross terms between position and rotation.
    grad_row ``(B, T, 3)`` or None: where given, ``grad_rotation`` is zero but for its last row,
    which is ``grad_row`` (the derivatives then skip the rest of the rotation's derivatives).
    gauss_newton_row ``(B, T, 3, 3)`` or None: the Gauss-Newton part of ``hess_rotation_row``
    (positive semi-definite), where asked for.
    """

    value: torch.Tensor
    grad_position: torch.Tensor
    grad_rotation: torch.Tensor
    curvature_position: torch.Tensor
    hess_rotation_row: torch.Tensor
    grad_row: torch.Tensor | None = None
    gauss_newton_row: torch.Tensor | None = None


class TrajectoryProblem:
    """Base of the trajectory problems. Subclasses define the terms and the forward roll.

    Attributes: ``robot``, ``T``, ``dof`` (= d), ``param_dim`` (= m), ``lower``/``upper (T, d)``,
    ``weights`` (name -> 0-dim tensor), ``roll``/``pitch`` targets (0-dim tensors, radians),
    ``wrap_roll``: the roll error wrapped to ``[-pi, pi)`` (default False: the paper's form).

    The paper's problems also give their derivatives in closed form, which the solver's fast path
    uses (a subclass without them gets autograd): ``joint_derivatives(xi, p) -> (value (B,),
    gradient (B, T, d))`` and ``pose_derivatives(position, rotation, p) -> PoseDerivatives``
    (with ``gauss_newton=True`` also the Gauss-Newton Hessian of the pose terms: the solver's
    model where the exact Hessian needs damping, see ``gauss_newton_model``).
    """

    param_dim: int = 0
    gauss_newton_model = True  # pose_derivatives(..., gauss_newton=True) gives gauss_newton_row

    def __init__(self, robot, T: int, weights: dict, bounds, roll, pitch, context: dict,
                 wrap_roll: bool = False):
        self.wrap_roll = _check_wrap(wrap_roll)
        self.robot = _check_robot(robot)
        self.dof = int(robot.dof)
        self.dtype, self.device = robot.dtype, robot.device
        self.T = _check_T(T)
        self.weights = _Entries(self, "weights", self._checked_weights(weights))
        self.roll = self._scalar("roll", roll)
        self.pitch = self._scalar("pitch", pitch)
        self.lower, self.upper = self._bounds(bounds)
        self.context = _Entries(self, "context", self._checked_context(context))
        self.cache = _cache.Cache()  # the joint terms' band by weights, ...: shared with take()'s copies
        self._build_terms()
        self._ready = True  # from here on, assignments go through __setattr__'s checks

    # -- attributes after construction ------------------------------------------------------------
    def __setattr__(self, name, value):
        """After construction, an attribute that shapes the cost is either honoured (``roll``,
        ``pitch``, ``wrap_roll``, ``lower``, ``upper``, ``weights``, ``context``, and their entries:
        checked as the constructor checks them, the terms rebuilt) or fixed (:data:`FIXED`: a
        clear AttributeError). Never silently ignored."""
        if name.startswith("_") or not self.__dict__.get("_ready", False):
            object.__setattr__(self, name, value)
            return
        if name in P.STANDS_FOR or any(name in v for v in P.STANDS_FOR.values()):
            raise AttributeError(f"{name}: a problem's {name} is its class's (the solvers read the class to "
                                 f"know which derivatives match the cost); subclass {type(self).__name__} instead")
        if name in FIXED:
            raise AttributeError(f"{name}: {type(self).__name__}.{name} is fixed at construction (it shapes "
                                 f"the variables or the parameter); build a new {type(self).__name__}"
                                 + (" or use .to(dtype, device)" if name in ("dtype", "device", "robot") else ""))
        if name in ("roll", "pitch"):
            value = self._scalar(name, value)
        elif name == "wrap_roll":
            value = _check_wrap(value)
        elif name in ("lower", "upper"):
            lo, hi = self._bounds((value, self.upper) if name == "lower" else (self.lower, value))
            value = lo if name == "lower" else hi
        elif name in ("weights", "context"):
            value = self._checked_entries(name, value)
        else:
            object.__setattr__(self, name, value)
            return
        object.__setattr__(self, name, value)
        self._build_terms()

    def __copy__(self):
        new = type(self).__new__(type(self))
        new.__dict__.update(self.__dict__)
        for kind in ("weights", "context"):  # entries that tell their own problem, not this one
            if kind in self.__dict__:
                new.__dict__[kind] = _Entries(new, kind, self.__dict__[kind])
        return new

    def __setstate__(self, state):  # unpickled or deep-copied: the entries tell this problem
        self.__dict__.update(state)
        for kind in ("weights", "context"):
            if kind in state:
                self.__dict__[kind] = _Entries(self, kind, state[kind])

    def _put(self, **attrs) -> "TrajectoryProblem":
        """A copy with ``attrs`` set as they are (the caller has checked them), its terms rebuilt."""
        new = copy.copy(self)
        for name, value in attrs.items():
            new.__dict__[name] = _Entries(new, name, value) if name in ("weights", "context") else value
        new._build_terms()
        return new

    def _checked_entries(self, kind: str, value) -> "_Entries":
        """``weights`` or ``context`` replaced whole: the same names, each checked."""
        old = self.__dict__[kind]
        if not isinstance(value, dict) or set(value) != set(old):
            got = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise ValueError(f"{kind}: expected a dict with the names {sorted(old)} (the problem's), got {got}")
        checked = self._checked_weights(value) if kind == "weights" else self._checked_context(value)
        return _Entries(self, kind, checked)

    def _set_entry(self, kind: str, name: str, value) -> torch.Tensor:
        """One entry of ``weights`` or ``context`` assigned: checked; the caller stores it and
        :meth:`_build_terms` follows."""
        old = self.__dict__[kind]
        if name not in old:
            raise ValueError(f"{name}: not one of the problem's {kind} ({sorted(old)})")
        if kind == "weights":
            return self._checked_weights({name: value})[name]
        return self._checked_context({**old, name: value})[name]

    def _checked_weights(self, weights: dict) -> dict:
        out = {k: self._scalar(k, v) for k, v in weights.items()}
        negative = [k for k, w in out.items() if bool(w < 0)]
        if negative:  # a negative weight rewards what the term penalises: a problem without a minimum
            raise ValueError(f"{negative[0]}: expected a weight >= 0, got {float(out[negative[0]])!r}")
        return out

    def _checked_context(self, context: dict) -> dict:
        out = {}
        for name, value in context.items():
            want = 3 if name.startswith("x_") else self.dof
            v = _checks.tensor(name, value, last=(want,), dtype=self.dtype, device=self.device)
            out[name] = v.reshape(1, want) if v.ndim == 1 else _checks.tensor(name, v, ndim=2)
            if out[name].shape[0] == 0:
                raise ValueError(f"{name}: expected ({want},) or a batch of at least one, (B, {want}), got an empty batch")
        sizes = {v.shape[0] for v in out.values()} - {1}
        if len(sizes) > 1:
            raise ValueError(f"context: expected batch sizes 1 or one common B, got "
                             f"{ {k: v.shape[0] for k, v in out.items()} }")
        return out

    # -- construction helpers -------------------------------------------------------------------
    def _scalar(self, name, value) -> torch.Tensor:
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                raise ValueError(f"{name}: expected a scalar, got shape {tuple(value.shape)}")
            _checks.tensor(name, value, dtype=self.dtype, device=self.device)
            return value.reshape(())
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number or a scalar tensor, got {value!r}")
        return torch.tensor(float(value), dtype=self.dtype, device=self.device)

    def _bounds(self, bounds):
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

    def _build_terms(self):  # subclasses
        raise NotImplementedError

    # -- batching ---------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        """Batch size of the context tensors (1 when they broadcast)."""
        return max([v.shape[0] for v in self.context.values()] + [1])

    def take(self, index: torch.Tensor) -> "TrajectoryProblem":
        """A shallow copy whose context rows are ``context[index]`` (broadcast context is kept)."""
        return self._put(context={k: (v if v.shape[0] == 1 else v[index]) for k, v in self.context.items()})

    def to(self, dtype=None, device=None) -> "TrajectoryProblem":
        """A copy on another dtype and/or device: the robot (``robot.to``), weights, targets,
        context and bounds converted (a weight that requires grad is converted too, so the copy's
        weight is no longer the caller's leaf unless dtype and device are unchanged)."""
        dtype = self.dtype if dtype is None else dtype
        device = self.device if device is None else torch.device(device)
        if dtype == self.dtype and device == self.device:
            return self
        if not P.provides(self.robot, "to"):
            raise ValueError(f"dtype/device: the robot {type(self.robot).__name__} has no to(dtype, device)")
        robot = self.robot.to(dtype=dtype, device=device)
        conv = lambda t: t.to(dtype=robot.dtype, device=robot.device)  # noqa: E731
        return self._put(robot=robot, dtype=robot.dtype, device=robot.device,
                         weights={k: conv(v) for k, v in self.weights.items()}, roll=conv(self.roll),
                         pitch=conv(self.pitch), lower=conv(self.lower), upper=conv(self.upper),
                         context={k: conv(v) for k, v in self.context.items()},
                         cache=_cache.Cache())  # another dtype or device: a cache of its own

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every tensor the cost depends on besides ``xi`` and ``p``: weights, targets, context."""
        out = {f"weight:{k}": v for k, v in self.weights.items()}
        out.update(roll=self.roll, pitch=self.pitch)
        out.update(self.context)
        return out

    def with_tensors(self, mapping: dict) -> "TrajectoryProblem":
        """A copy whose tensors named in ``mapping`` (the names of :meth:`tensors`) are the given
        ones, each of the shape, dtype and device of the one it replaces; the terms are rebuilt,
        this problem is unchanged."""
        names = self.tensors()
        for k, t in mapping.items():
            if k not in names:
                raise ValueError(f"params: {k!r} is not a tensor of {type(self).__name__} (its tensors: "
                                 f"{sorted(names)})")
            old = names[k]
            if not isinstance(t, torch.Tensor) or t.shape != old.shape or t.dtype != old.dtype or t.device != old.device:
                got = f"{tuple(t.shape)} {t.dtype} on {t.device}" if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"params: expected {k!r} of shape {tuple(old.shape)}, {old.dtype} on {old.device} "
                                 f"(that of the problem's), got {got}")
        weights, context, attrs = dict(self.weights), dict(self.context), {}
        for k, t in mapping.items():
            if k.startswith("weight:"):
                weights[k[len("weight:"):]] = t
            elif k in ("roll", "pitch"):
                attrs[k] = t
            else:
                context[k] = t
        return self._put(weights=weights, context=context, **attrs)

    # -- checks -----------------------------------------------------------------------------
    def check(self, xi: torch.Tensor | None = None, p: torch.Tensor | None = None,
              names: tuple[str, str] = ("xi", "p")) -> int:
        """Validate ``xi (B, T, d)`` and ``p (B, m)``; returns B. ``names``: how the caller calls
        them, for the error messages."""
        nx, np_ = names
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
            for k, v in self.context.items():
                _checks.batch(k, v, b)
        return b

    # -- the cost ---------------------------------------------------------------------------
    def joint_terms(self, xi, p) -> dict[str, torch.Tensor]:
        """Quadratic terms, name -> ``(B,)``."""
        raise NotImplementedError

    def position_terms(self, p) -> list:
        """The position terms and their targets, ``[(Position, target (B|1, 3))]`` (the paper's
        problems); with the orientation term ``self._orient`` they make up the way-point terms."""
        raise NotImplementedError

    def pose_terms(self, position, rotation, p) -> dict[str, torch.Tensor]:
        """Way-point terms as functions of every way-point's end-effector pose, name -> ``(B,)``.

        ``position (B, T, 3)``, ``rotation (B, T, 3, 3)``; each term is a sum over way-points of a
        function of one way-point's pose (so the Hessian in ``xi`` is block diagonal). The
        default: the orientation term at every way-point, then :meth:`position_terms`. A subclass
        may override it (its cost then takes the full kinematics at every way-point).
        """
        out = {"orientation": self._orient.per_waypoint(rotation).sum(-1)}
        for term, target in self.position_terms(p):
            out[term.name] = term.value(position, target)
        return out

    def waypoint_terms(self, xi, p) -> dict[str, torch.Tensor]:
        """Way-point terms, name -> ``(B,)``: :meth:`pose_terms` at the FK of ``xi``.

        With the default :meth:`pose_terms`, only what the terms read is computed: the
        rotation's last row at every way-point (roll and pitch depend on nothing else) and the
        position at the way-points of the position terms (one or two), a few times cheaper than
        the full pose at every way-point; the values are the same to rounding."""
        if type(self).pose_terms is not TrajectoryProblem.pose_terms or not P.provides(self.robot, "rotation_last_row"):
            pose = self.robot.fk(xi)
            return self.pose_terms(pose.position, pose.rotation, p)
        out = {"orientation": self._orient.per_waypoint_row(self.robot.rotation_last_row(xi)).sum(-1)}
        terms = self.position_terms(p)
        if terms:
            ways = [term.waypoint % self.T for term, _ in terms]
            pos = self.robot.fk(xi[:, ways]).position  # (B, len(terms), 3)
            for k, (term, target) in enumerate(terms):
                out[term.name] = term.value_at(pos[:, k], target)
        return out

    def target_tangents(self, dp) -> tuple[list, list]:
        """How the terms' targets move when ``p`` moves by ``dp (B, m)`` (they are linear in ``p``):
        ``([(JointAnchor, d target (B, d))], [(Position, d target (B, 3))])``, the terms that see
        ``p``. What the closed-form cross-Hessian product ``C dp`` needs."""
        raise NotImplementedError

    def pose_derivatives(self, position, rotation, p, gauss_newton: bool = False) -> PoseDerivatives:
        """The orientation at every way-point plus :meth:`position_terms`, in closed form;
        ``gauss_newton``: also the orientation's Gauss-Newton Hessian (``gauss_newton_row``)."""
        value, g_row, h_row, gn_row = self._orient.derivatives(rotation, gauss_newton)
        value = value.sum(-1)
        b, T = rotation.shape[0], rotation.shape[1]
        g_pos = curv = 0.0
        pad = torch.nn.functional.pad
        for term, target in self.position_terms(p):
            v, g, c = term.derivatives(position, target)
            w = term.waypoint % T  # the term's gradient and curvature sit at its way-point
            value = value + v
            g_pos = g_pos + pad(g[:, None, :], (0, 0, w, T - 1 - w))
            curv = curv + pad(c.expand(b, 1), (w, T - 1 - w))
        if not isinstance(g_pos, torch.Tensor):  # no position term
            g_pos = torch.zeros_like(position).expand(b, T, 3)
            curv = torch.zeros(b, T, dtype=position.dtype, device=position.device)
        g_rot = torch.nn.functional.pad(g_row[..., None, :], (0, 0, 2, 0))
        return PoseDerivatives(value, g_pos, g_rot, curv, h_row, grad_row=g_row, gauss_newton_row=gn_row)

    def anchor_terms(self, p) -> list:
        """The joint anchors and their targets, ``[(JointAnchor, target (B|1, d))]``: with the
        smoothness ``self._smooth`` they make up the joint terms."""
        raise NotImplementedError

    # -- the CasADi form (the IPOPT baseline, torch_argmin.ipopt) ---------------------------------
    def context_sizes(self) -> dict[str, int]:
        """The context's names and widths, in order: the NLP's parameters after ``p``."""
        return {k: int(v.shape[-1]) for k, v in self.context.items()}

    def symbolic_targets(self, p, context: dict) -> tuple[list, list]:
        """:meth:`anchor_terms` and :meth:`position_terms` with their targets as expressions of
        one problem's ``p (m, 1)`` and context (name -> column), CasADi symbols: what the IPOPT
        baseline writes this problem's task terms from (the smoothness and the orientation are
        the same in every problem)."""
        raise NotImplementedError

    def _joint_derivatives(self, xi, p):
        """Value ``(B,)`` and gradient ``(B, T, d)`` of the joint terms, in closed form: the
        smoothness plus :meth:`anchor_terms` (each problem's ``joint_derivatives``, defined
        beside its ``joint_terms``)."""
        value, grad = self._smooth.value_and_gradient(xi)
        for term, target in self.anchor_terms(p):
            v, g = term.value_and_gradient(xi, target)
            value = value + v
            grad[:, term.waypoint] += g
        return value, grad

    def pose_cost(self, position, rotation, p) -> torch.Tensor:
        return sum(self.pose_terms(position, rotation, p).values())

    def terms(self, xi: torch.Tensor, p: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every term's value, name -> ``(B,)``; they add up to :meth:`cost`."""
        return {**self.joint_terms(xi, p), **self.waypoint_terms(xi, p)}

    def cost(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``xi (B, T, d)``, ``p (B, m)`` -> ``(B,)``."""
        return self.joint_cost(xi, p) + self.waypoint_cost(xi, p)

    def joint_cost(self, xi, p) -> torch.Tensor:
        return sum(self.joint_terms(xi, p).values())

    def waypoint_cost(self, xi, p) -> torch.Tensor:
        return sum(self.waypoint_terms(xi, p).values())

    def band(self) -> torch.Tensor:
        """Lower band ``(T, 4)`` of ``Q``, where the joint terms' Hessian is ``kron(Q, I_d)``."""
        raise NotImplementedError

    def achieved(self, xi: torch.Tensor) -> torch.Tensor:
        """The parameter the trajectory achieves (Algorithm 1's forward roll): ``(B, T, d) -> (B, m)``."""
        raise NotImplementedError

    def initial_guess(self, p: torch.Tensor) -> torch.Tensor:
        """A start for the solver: ``p (B, m)`` -> ``xi0 (B, T, d)`` inside the bounds."""
        lo, hi = self.lower, self.upper
        mid = torch.where(torch.isfinite(lo) & torch.isfinite(hi), 0.5 * (lo + hi),
                          self.clip(torch.zeros_like(lo)))  # infinite bounds: 0, clipped
        return mid.expand(p.shape[0], self.T, self.dof).clone()

    def clip(self, xi: torch.Tensor) -> torch.Tensor:
        return clip(xi, self.lower, self.upper)

    # -- the compiled engine's form -------------------------------------------------------------
    def kernel_form(self, p: torch.Tensor) -> KernelForm | None:
        """This problem at ``p (B, m)`` as plain float64 arrays (:class:`KernelForm`), what the
        compiled engine's kernels take; None where the kernels would not compute this cost: a
        subclass that redefines a term or its derivatives, or a robot without ``folded_chain``."""
        if not self.library_cost() or not P.provides(self.robot, "folded_chain"):
            return None
        b = p.shape[0]
        key = self._static_key()

        def make():  # what does not depend on p or the context, once per weights
            chain = self.robot.folded_chain()
            arr = lambda t: np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())
            o = self._orient
            return dict(k=chain.k, u=chain.u, w=chain.w, tail=chain.tail,
                          rev=np.array(chain.revolute, dtype=np.float64), band=arr(self.band()),
                          rho_s=np.array([float(r.detach()) for r in self._smooth.rho]),
                          orient=np.array([float(o.rho.detach()), float(o.roll.detach()), float(o.pitch.detach()),
                                           1.0 if o.wrap_roll else 0.0]),
                          lower=arr(self.lower), upper=arr(self.upper), derived={})

        static = self.cache.get("kernel form", key, make)
        a_way, a_rho, a_tgt = self._kernel_terms(self.anchor_terms(p), b, self.dof)
        p_way, p_rho, p_tgt = self._kernel_terms(self.position_terms(p), b, 3)
        return KernelForm(a_way=a_way, a_rho=a_rho, a_tgt=a_tgt, p_way=p_way, p_rho=p_rho, p_tgt=p_tgt, **static)

    def _static_key(self) -> tuple:
        """What the static part of :meth:`kernel_form` is made of, by value: the weights, the
        orientation targets, the wrap and the bounds' bytes. Never by the tensors' identities or
        versions: a fresh tensor can get a freed one's ``id``, and a solve must see every
        replacement and every in-place change of a weight."""
        scalars = tuple(float(t.detach()) for t in (*self.weights.values(), self.roll, self.pitch))
        bounds = tuple(t.detach().to("cpu", torch.float64).contiguous().numpy().tobytes() for t in (self.lower, self.upper))
        return (self.wrap_roll, tuple(self.weights), scalars) + bounds

    def kernel_achieved(self) -> np.ndarray:
        """:meth:`achieved` as rows ``(kind, way-point)`` ``(K, 2)`` int64, the parameter being
        their values in order: kind 0 the joints ``(d,)`` at the way-point, kind 1 its end-effector
        position ``(3,)``."""
        raise NotImplementedError

    def kernel_parametrisation(self) -> tuple:
        """How the terms' targets in :meth:`kernel_form` follow the parameter (they are linear in
        it): ``a_map (A, d, m)``, ``p_map (P, 3, m)``, the targets at ``p + dp`` being those at
        ``p`` plus ``a_map dp`` and ``p_map dp``."""
        m = self.param_dim
        eye = torch.eye(m, dtype=self.dtype, device=self.device)
        anchors_t, positions_t = self.target_tangents(eye)
        probe = torch.zeros(1, m, dtype=self.dtype, device=self.device)
        maps = []
        for terms, moving, width in ((self.anchor_terms(probe), anchors_t, self.dof),
                                     (self.position_terms(probe), positions_t, 3)):
            mp = np.zeros((len(terms), width, m))
            for i, (term, _) in enumerate(terms):
                for other, dy in moving:
                    if other is term:
                        mp[i] = dy.detach().to("cpu", torch.float64).numpy().T
            maps.append(mp)
        return maps[0], maps[1]

    def kernel_tangents(self, dp: torch.Tensor) -> tuple:
        """:meth:`target_tangents` as arrays: ``(a_way (A,), a_rho (A,), a_dy (B, A, d), p_way (P,),
        p_rho (P,), p_dy (B, P, 3))``, the compiled ``C dp``'s input."""
        anchors, positions = self.target_tangents(dp)
        b = dp.shape[0]
        return self._kernel_terms(anchors, b, self.dof) + self._kernel_terms(positions, b, 3)

    def _kernel_terms(self, terms, b: int, width: int) -> tuple:
        way = np.array([t.waypoint % self.T for t, _ in terms], dtype=np.int64)
        rho = np.array([float(t.rho.detach()) for t, _ in terms], dtype=np.float64)
        if not terms:
            return way, rho, np.zeros((b, 0, width))
        ys = torch.stack([y.detach().to("cpu", torch.float64).expand(b, width) for _, y in terms], 1)
        return way, rho, np.ascontiguousarray(ys.numpy())

    def library_cost(self) -> bool:
        """Whether every member that defines this cost is the library class's own (so that the
        compiled kernels and the CasADi form compute this cost)."""
        base = next((c for c in type(self).__mro__ if c in _LIBRARY_PROBLEMS), None)
        if base is None:
            return False
        return all(getattr(type(self), name) is getattr(base, name) for name in _COST_MEMBERS)


def _check_robot(robot):
    """``robot`` has what the problems read of it (a TypeError naming ``robot`` otherwise)."""
    missing = [m for m in ("fk", "dof", "dtype", "device", "lower", "upper") if not hasattr(robot, m)]
    if missing:
        hint = f" (robots.load({robot!r}) gives one)" if isinstance(robot, str) else ""
        raise TypeError(f"robot: expected a robot model such as robots.load(name){hint}, got "
                        f"{type(robot).__name__} without {missing}")
    return robot


def _check_wrap(wrap_roll) -> bool:
    if not isinstance(wrap_roll, bool):
        raise ValueError(f"wrap_roll: expected True or False, got {wrap_roll!r}")
    return wrap_roll


# The attributes a problem is built around: assigning one after construction is an AttributeError
# (the others that shape the cost are honoured: TrajectoryProblem.__setattr__).
FIXED = frozenset({"robot", "T", "dof", "param_dim", "dtype", "device", "mid"})


class _Entries(dict):
    """A problem's ``weights`` or ``context``: a dict whose assigned entries are checked as the
    constructor checks them and rebuild the problem's terms (never silently ignored); its names
    are fixed. Holds its problem by weak reference."""

    def __init__(self, owner, kind: str, entries: dict):
        super().__init__(entries)
        self._owner, self._kind = weakref.ref(owner), kind

    def __setitem__(self, name, value):
        owner = self._owner()
        if owner is None:
            return super().__setitem__(name, value)
        super().__setitem__(name, owner._set_entry(self._kind, name, value))
        owner._build_terms()

    def update(self, *args, **kwargs):
        for name, value in dict(*args, **kwargs).items():
            self[name] = value

    def _fixed(self, *args, **kwargs):
        raise TypeError(f"{self._kind}: the names of a problem's {self._kind} are fixed; assign an entry "
                        "(problem.{0}[name] = value) or build a new problem".format(self._kind))

    __delitem__ = pop = popitem = clear = setdefault = _fixed

    def __copy__(self):
        return dict(self)

    def __reduce__(self):
        return (dict, (dict(self),))


def _check_T(T) -> int:
    if not isinstance(T, int) or isinstance(T, bool) or T < 4:
        raise ValueError(f"T: expected an int >= 4 (third differences need four way-points), got {T!r}")
    return T


def _preset_weights(preset, defaults: dict, overrides: dict) -> dict:
    if preset != "paper":
        raise ValueError(f"preset: expected 'paper', got {preset!r}")
    w = dict(PAPER_SMOOTHNESS, **defaults)
    for k, v in overrides.items():
        if v is not None:
            if k not in w:
                raise ValueError(f"{k}: not a weight of this problem (weights: {sorted(w)})")
            w[k] = v
    return w


class FinalConfiguration(TrajectoryProblem):
    """(A) Orientation-constrained interpolation between joint configurations.

    ``f = f_s + rho_b (|q_1 - q_0|^2 + |q_T - q_m|^2) + rho_o * orient``, ``p = (q_0, q_m)``,
    ``m = 2 d``. Paper: rho_b = 1000, rho_o = 10.
    """

    def __init__(self, robot, T: int = PAPER_T, preset: str = "paper", bounds="urdf",
                 roll=PAPER_ROLL, pitch=PAPER_PITCH, wrap_roll: bool = False, **weights):
        self.param_dim = 2 * int(_check_robot(robot).dof)
        w = _preset_weights(preset, dict(rho_b=1000.0, rho_o=10.0), weights)
        super().__init__(robot, T, w, bounds, roll, pitch, {}, wrap_roll)

    def _build_terms(self):
        w = self.weights
        self._smooth = Smoothness(w["rho_v"], w["rho_a"], w["rho_j"])
        self._start = JointAnchor("start", 0, w["rho_b"])
        self._goal = JointAnchor("goal", -1, w["rho_b"])
        self._orient = Orientation(w["rho_o"], self.roll, self.pitch, self.wrap_roll)

    def joint_terms(self, xi, p):
        d = self.dof
        return {"smoothness": self._smooth.value(xi), "start": self._start.value(xi, p[:, :d]),
                "goal": self._goal.value(xi, p[:, d:])}

    def position_terms(self, p):
        return []

    def target_tangents(self, dp):
        d = self.dof
        return [(self._start, dp[:, :d]), (self._goal, dp[:, d:])], []

    def anchor_terms(self, p):
        d = self.dof
        return [(self._start, p[:, :d]), (self._goal, p[:, d:])]

    def symbolic_targets(self, p, context):
        d = self.dof
        return [(self._start, p[:d]), (self._goal, p[d:])], []

    def joint_derivatives(self, xi, p):
        return self._joint_derivatives(xi, p)

    def band(self):
        return self._smooth.band(self.T) + self._start.band(self.T) + self._goal.band(self.T)

    def achieved(self, xi):
        return torch.cat((xi[:, 0], xi[:, -1]), dim=-1)

    def kernel_achieved(self):
        return np.array([[0, 0], [0, self.T - 1]], dtype=np.int64)

    def initial_guess(self, p):
        s = torch.linspace(0.0, 1.0, self.T, dtype=p.dtype, device=p.device)[None, :, None]
        d = self.dof
        return self.clip(p[:, None, :d] + s * (p[:, None, d:] - p[:, None, :d]))


class ViaPoint(TrajectoryProblem):
    """(B) Orientation-constrained trajectory through a via point.

    ``f = f_s + rho_b |q_1 - q_start|^2 + rho_o * orient + rho_x (|x(q_T) - x_goal|^2 +
    |x(q_mid) - x_via|^2)``, ``p = x_via (B, 3)``; ``q_start (B|1, d)``, ``x_goal (B|1, 3)`` fixed.
    ``mid``: the via way-point, ``T // 2`` when None. Paper: rho_b = 1000, rho_o = 1000,
    rho_x = 1000, mid = 25 (= T // 2 at T = 50).
    """

    param_dim = 3

    def __init__(self, robot, q_start: torch.Tensor, x_goal: torch.Tensor, mid: int | None = None,
                 T: int = PAPER_T, preset: str = "paper", bounds="urdf", roll=PAPER_ROLL,
                 pitch=PAPER_PITCH, wrap_roll: bool = False, **weights):
        T = _check_T(T)
        mid = T // 2 if mid is None else mid
        if not isinstance(mid, int) or isinstance(mid, bool) or not 0 <= mid < T:
            raise ValueError(f"mid: expected a way-point index in [0, {T}), got {mid!r}")
        self.mid = mid
        w = _preset_weights(preset, dict(rho_b=1000.0, rho_o=1000.0, rho_x=1000.0), weights)
        super().__init__(robot, T, w, bounds, roll, pitch, {"q_start": q_start, "x_goal": x_goal}, wrap_roll)

    def _build_terms(self):
        w = self.weights
        self._smooth = Smoothness(w["rho_v"], w["rho_a"], w["rho_j"])
        self._start = JointAnchor("start", 0, w["rho_b"])
        self._orient = Orientation(w["rho_o"], self.roll, self.pitch, self.wrap_roll)
        self._goal = Position("goal", -1, w["rho_x"])
        self._via = Position("via", self.mid, w["rho_x"])

    def joint_terms(self, xi, p):
        return {"smoothness": self._smooth.value(xi), "start": self._start.value(xi, self.context["q_start"])}

    def position_terms(self, p):
        return [(self._goal, self.context["x_goal"]), (self._via, p)]

    def target_tangents(self, dp):
        return [], [(self._via, dp)]

    def anchor_terms(self, p):
        return [(self._start, self.context["q_start"])]

    def symbolic_targets(self, p, context):
        return [(self._start, context["q_start"])], [(self._goal, context["x_goal"]), (self._via, p)]

    def joint_derivatives(self, xi, p):
        return self._joint_derivatives(xi, p)

    def band(self):
        return self._smooth.band(self.T) + self._start.band(self.T)

    def achieved(self, xi):
        return self.robot.fk(xi[:, self.mid]).position

    def kernel_achieved(self):
        return np.array([[1, self.mid]], dtype=np.int64)

    def initial_guess(self, p):
        q = self.context["q_start"].expand(p.shape[0], self.dof)
        return self.clip(q[:, None, :].expand(p.shape[0], self.T, self.dof).clone())


class FinalPosition(TrajectoryProblem):
    """(C) Orientation-constrained trajectory to a final end-effector position.

    ``f = f_s + rho_o * orient + rho_x (|x(q_T) - x_goal|^2 + |x(q_1) - x_start|^2)``,
    ``p = x_goal (B, 3)``; ``x_start (B|1, 3)`` fixed. No joint boundary term.
    Paper: rho_o = 10, rho_x = 100.
    """

    param_dim = 3

    def __init__(self, robot, x_start: torch.Tensor, T: int = PAPER_T, preset: str = "paper",
                 bounds="urdf", roll=PAPER_ROLL, pitch=PAPER_PITCH, wrap_roll: bool = False, **weights):
        w = _preset_weights(preset, dict(rho_o=10.0, rho_x=100.0), weights)
        super().__init__(robot, T, w, bounds, roll, pitch, {"x_start": x_start}, wrap_roll)

    def _build_terms(self):
        w = self.weights
        self._smooth = Smoothness(w["rho_v"], w["rho_a"], w["rho_j"])
        self._orient = Orientation(w["rho_o"], self.roll, self.pitch, self.wrap_roll)
        self._goal = Position("goal", -1, w["rho_x"])
        self._first = Position("start", 0, w["rho_x"])

    def joint_terms(self, xi, p):
        return {"smoothness": self._smooth.value(xi)}

    def position_terms(self, p):
        return [(self._goal, p), (self._first, self.context["x_start"])]

    def target_tangents(self, dp):
        return [], [(self._goal, dp)]

    def anchor_terms(self, p):
        return []

    def symbolic_targets(self, p, context):
        return [], [(self._goal, p), (self._first, context["x_start"])]

    def joint_derivatives(self, xi, p):
        return self._joint_derivatives(xi, p)

    def band(self):
        return self._smooth.band(self.T)

    def achieved(self, xi):
        return self.robot.fk(xi[:, -1]).position

    def kernel_achieved(self):
        return np.array([[1, self.T - 1]], dtype=np.int64)


_LIBRARY_PROBLEMS = (FinalConfiguration, ViaPoint, FinalPosition)
# the members a subclass may not redefine for the compiled kernels to compute its cost
_COST_MEMBERS = ("cost", "terms", "joint_cost", "waypoint_cost", "joint_terms", "waypoint_terms",
                 "pose_terms", "pose_cost", "anchor_terms", "position_terms", "symbolic_targets", "joint_derivatives",
                 "pose_derivatives", "target_tangents", "band", "achieved", "kernel_achieved", "_build_terms")

__all__ = ["KernelForm", "TrajectoryProblem", "PoseDerivatives", "FinalConfiguration", "ViaPoint", "FinalPosition", "BAND_WIDTH"]
