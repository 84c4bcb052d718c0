"""The paper's three trajectory problems (docs/design.md, section 4), as presets of
:class:`~torch_argmin.trajectory.TrajectoryProblem`: each builds its dict of terms from the paper's
named weights (``rho_v``, ``rho_a``, ``rho_j``, ``rho_b``, ``rho_o``, ``rho_x``), the orientation
targets ``roll``, ``pitch`` and its context (fixed targets such as ``q_start``, ``x_goal``).

Those names stay the presets' interface: ``weights`` and ``context`` (whole or an entry), ``roll``,
``pitch`` and ``wrap_roll`` are assignable (checked, the terms rebuilt), ``tensors()`` names them
``"weight:rho_o"``, ``"roll"``, ``"q_start"``; the terms themselves follow them (``terms`` is not
assignable on a preset).
"""
from __future__ import annotations

import torch

from .. import _checks
from .parameters import is_parameter, refuse_reshaped
from . import problem as _problem
from .problem import PAPER_T, TrajectoryProblem, _Entries, _check_robot, _check_T
from .terms import JointTarget, Orientation, PositionTarget, Smoothness, radians_from_degrees

# The authors' published settings (docs/design.md, section 4).
PAPER_SMOOTHNESS = dict(rho_v=100.0, rho_a=1000.0, rho_j=10000.0)
PAPER_ROLL = radians_from_degrees(-87.2)
PAPER_PITCH = radians_from_degrees(-41.0)
# The authors' joint bounds for the Franka Panda, degrees (the URDF's limits differ a little).
PAPER_PANDA_LOWER_DEG = (-165.0, -100.0, -165.0, -165.0, -165.0, -1.0, -165.0)
PAPER_PANDA_UPPER_DEG = (165.0, 101.0, 165.0, 1.0, 165.0, 214.0, 165.0)


class _Preset(TrajectoryProblem):
    """What the three presets share: named weights, orientation targets and context, from which
    :meth:`_terms` builds the dict of terms (again whenever one of them is assigned)."""

    def __init__(self, robot, T: int, weights: dict, bounds, roll, pitch, context: dict, wrap_roll: bool = False):
        self.wrap_roll = _check_wrap(wrap_roll)
        self._setup(robot, T, bounds)
        self.weights = _Entries(self, "weights", self._checked_weights(weights))
        self.roll = self._scalar("roll", roll)
        self.pitch = self._scalar("pitch", pitch)
        self.context = _Entries(self, "context", self._checked_context(context))
        self._rebuild()
        self._ready = True

    def _terms(self) -> dict:  # the presets
        raise NotImplementedError

    def _rebuild(self) -> None:
        terms = {k: self._attach(k, t) for k, t in self._terms().items()}
        for t in terms.values():  # they follow the preset's names: an assignment to one is refused
            object.__setattr__(t, "_preset", type(self).__name__)
        self.__dict__["terms"] = _Entries(self, "terms", terms)

    # -- attributes after construction ------------------------------------------------------------
    def _assign(self, name, value):
        if name not in ("roll", "pitch", "wrap_roll", "weights", "context", "terms"):
            object.__setattr__(self, name, value)
            return
        if name in ("roll", "pitch"):
            value = self._scalar(name, value)
        elif name == "wrap_roll":
            value = _check_wrap(value)
        elif name in ("weights", "context"):
            value = self._checked_entries(name, value)
        elif name == "terms":
            raise AttributeError(f"terms: a {type(self).__name__}'s terms follow its weights, roll, pitch and "
                                 "context: assign those (or compose a TrajectoryProblem of your own)")
        else:
            object.__setattr__(self, name, value)
            return
        object.__setattr__(self, name, value)
        self._rebuild()

    def _set_entry(self, kind: str, name: str, value):
        if kind == "terms":
            raise AttributeError(f"terms: a {type(self).__name__}'s terms follow its weights, roll, pitch and "
                                 "context: assign those")
        old = self.__dict__[kind]
        if name not in old:
            raise ValueError(f"{name}: not one of the problem's {kind} ({sorted(old)})")
        if kind == "weights":
            return self._checked_weights({name: value})[name]
        return self._checked_context({**old, name: value})[name]

    def _scalar(self, name, value) -> torch.Tensor:
        import math

        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                raise ValueError(f"{name}: expected a scalar, got shape {tuple(value.shape)}")
            _checks.tensor(name, value, dtype=self.dtype, device=self.device)
            if value.ndim and is_parameter(value):
                refuse_reshaped(name, value, "()")
            return value if value.ndim == 0 else value.reshape(())
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number or a scalar tensor, got {value!r}")
        return torch.tensor(float(value), dtype=self.dtype, device=self.device)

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
            if v.ndim == 1 and is_parameter(v):
                refuse_reshaped(name, v, f"(1, {want}) or (B, {want})")
            out[name] = v.reshape(1, want) if v.ndim == 1 else _checks.tensor(name, v, ndim=2)
            if out[name].shape[0] == 0:
                raise ValueError(f"{name}: expected ({want},) or a batch of at least one, (B, {want}), got an empty batch")
        sizes = {v.shape[0] for v in out.values()} - {1}
        if len(sizes) > 1:
            raise ValueError(f"context: expected batch sizes 1 or one common B, got "
                             f"{ {k: v.shape[0] for k, v in out.items()} }")
        return out

    # -- batching, conversion, tensors --------------------------------------------------------------
    def take(self, index: torch.Tensor) -> "_Preset":
        """A shallow copy whose context rows are ``context[index]`` (broadcast context is kept)."""
        return self._put(context={k: (v if v.shape[0] == 1 else v[index]) for k, v in self.context.items()})

    def _converted(self, robot) -> "_Preset":
        conv = lambda t: t.to(dtype=robot.dtype, device=robot.device)  # noqa: E731
        return self._put(robot=robot, dtype=robot.dtype, device=robot.device,
                         weights={k: conv(v) for k, v in self.weights.items()}, roll=conv(self.roll),
                         pitch=conv(self.pitch), lower=conv(self.lower), upper=conv(self.upper),
                         context={k: conv(v) for k, v in self.context.items()}, cache=_problem._cache.Cache())

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every tensor the cost depends on besides ``xi`` and ``p``: weights, targets, context."""
        out = {f"weight:{k}": v for k, v in self.weights.items()}
        out.update(roll=self.roll, pitch=self.pitch)
        out.update(self.context)
        return out

    def with_tensors(self, mapping: dict) -> "_Preset":
        """A copy whose tensors named in ``mapping`` (the names of :meth:`tensors`) are the given
        ones, each of the shape, dtype and device of the one it replaces; the terms are rebuilt,
        this problem is unchanged. The attribute paths ``"weights.rho_o"`` and ``"context.q_start"``
        name the same tensors as ``"weight:rho_o"`` and ``"q_start"``."""
        mapping = {_alias(k): v for k, v in mapping.items()}
        _problem._check_replacements(self, mapping)
        weights, context, attrs = dict(self.weights), dict(self.context), {}
        for k, t in mapping.items():
            try:  # the checks the constructor applies to the same values, named as the caller named them
                if k.startswith("weight:"):
                    weights[k[len("weight:"):]] = self._checked_weights({k[len("weight:"):]: t})[k[len("weight:"):]]
                elif k in ("roll", "pitch"):
                    attrs[k] = self._scalar(k, t)
                else:
                    context[k] = self._checked_context({**context, k: t})[k]
            except ValueError as exc:
                raise ValueError(f"params: {k!r}: {exc}") from None
        return self._put(weights=weights, context=context, **attrs)

    def check_parameters(self) -> None:
        plain = torch.Tensor
        if (all(type(v) is plain for v in self.weights.values()) and type(self.roll) is plain
                and type(self.pitch) is plain and all(type(v) is plain for v in self.context.values())):
            return  # (no parameter: nothing written since construction)
        params = {k: v for k, v in self.weights.items() if is_parameter(v)}
        if params:
            self._checked_weights(params)
        for name in ("roll", "pitch"):
            if is_parameter(getattr(self, name)):
                self._scalar(name, getattr(self, name))
        if any(is_parameter(v) for v in self.context.values()):
            self._checked_context(dict(self.context))

    def _batched_named(self) -> dict:
        return dict(self.context)

    def symbolic_constants(self) -> dict[str, torch.Tensor]:
        return dict(self.context)

    def symbolic_name(self, term) -> str:
        for k, v in self.context.items():
            if term.target is v:
                return k
        raise KeyError(term.name)

    def _orientation(self) -> Orientation:
        return Orientation(self.weights["rho_o"], self.roll, self.pitch, self.wrap_roll)

    def _smoothness(self) -> Smoothness:
        w = self.weights
        return Smoothness(w["rho_v"], w["rho_a"], w["rho_j"])


def _alias(name):
    """A preset's tensor by its attribute path (``"weights.rho_o"``, ``"context.x_goal"``) -> its name."""
    if isinstance(name, str) and name.startswith("weights."):
        return "weight:" + name[len("weights."):]
    if isinstance(name, str) and name.startswith("context."):
        return name[len("context."):]
    return name


def _check_wrap(wrap_roll) -> bool:
    if not isinstance(wrap_roll, bool):
        raise ValueError(f"wrap_roll: expected True or False, got {wrap_roll!r}")
    return wrap_roll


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


class FinalConfiguration(_Preset):
    """(A) Orientation-constrained interpolation between joint configurations.

    ``f = f_s + rho_b (|q_1 - q_0|^2 + |q_T - q_m|^2) + rho_o * orient``, ``p = (q_0, q_m)``,
    ``m = 2 d``. Paper: rho_b = 1000, rho_o = 10. Terms: ``smoothness``, ``start``
    (``JointTarget`` at knot 0, ``p[:, :d]``), ``goal`` (at the last, ``p[:, d:]``), ``orientation``.
    """

    def __init__(self, robot, T: int = PAPER_T, preset: str = "paper", bounds="urdf",
                 roll=PAPER_ROLL, pitch=PAPER_PITCH, wrap_roll: bool = False, **weights):
        self.param_dim = 2 * int(_check_robot(robot).dof)
        w = _preset_weights(preset, dict(rho_b=1000.0, rho_o=10.0), weights)
        super().__init__(robot, T, w, bounds, roll, pitch, {}, wrap_roll)

    def _terms(self):
        d, w = self.dof, self.weights
        return {"smoothness": self._smoothness(), "start": JointTarget(0, w["rho_b"], p=slice(0, d)),
                "goal": JointTarget(-1, w["rho_b"], p=slice(d, 2 * d)), "orientation": self._orientation()}

    def initial_guess(self, p):
        s = torch.linspace(0.0, 1.0, self.T, dtype=p.dtype, device=p.device)[None, :, None]
        d = self.dof
        return self.clip(p[:, None, :d] + s * (p[:, None, d:] - p[:, None, :d]))


class ViaPoint(_Preset):
    """(B) Orientation-constrained trajectory through a via point.

    ``f = f_s + rho_b |q_1 - q_start|^2 + rho_o * orient + rho_x (|x(q_T) - x_goal|^2 +
    |x(q_mid) - x_via|^2)``, ``p = x_via (B, 3)``; ``q_start (B|1, d)``, ``x_goal (B|1, 3)`` fixed.
    ``mid``: the via knot, ``T // 2`` when None. Paper: rho_b = 1000, rho_o = 1000,
    rho_x = 1000, mid = 25 (= T // 2 at T = 50). Terms: ``smoothness``, ``start``, ``orientation``,
    ``goal`` and ``via`` (``PositionTarget`` at ``mid``, ``p[:, 0:3]``).
    """

    param_dim = 3
    WEIGHTS = dict(rho_b=1000.0, rho_o=1000.0, rho_x=1000.0)  # the paper's (a subclass may add its own)

    def __init__(self, robot, q_start: torch.Tensor, x_goal: torch.Tensor, mid: int | None = None,
                 T: int = PAPER_T, preset: str = "paper", bounds="urdf", roll=PAPER_ROLL,
                 pitch=PAPER_PITCH, wrap_roll: bool = False, **weights):
        T = _check_T(T)
        mid = T // 2 if mid is None else mid
        if not isinstance(mid, int) or isinstance(mid, bool) or not 0 <= mid < T:
            raise ValueError(f"mid: expected a way-point index in [0, {T}), got {mid!r}")
        self.mid = mid
        w = _preset_weights(preset, dict(self.WEIGHTS), weights)
        super().__init__(robot, T, w, bounds, roll, pitch, {"q_start": q_start, "x_goal": x_goal}, wrap_roll)

    def _terms(self):
        w, c = self.weights, self.context
        return {"smoothness": self._smoothness(), "start": JointTarget(0, w["rho_b"], target=c["q_start"]),
                "orientation": self._orientation(), "goal": PositionTarget(-1, w["rho_x"], target=c["x_goal"]),
                "via": PositionTarget(self.mid, w["rho_x"], p=slice(0, 3))}

    def initial_guess(self, p):
        q = self.context["q_start"].expand(p.shape[0], self.dof)
        return self.clip(q[:, None, :].expand(p.shape[0], self.T, self.dof).clone())


class FinalPosition(_Preset):
    """(C) Orientation-constrained trajectory to a final end-effector position.

    ``f = f_s + rho_o * orient + rho_x (|x(q_T) - x_goal|^2 + |x(q_1) - x_start|^2)``,
    ``p = x_goal (B, 3)``; ``x_start (B|1, 3)`` fixed. No joint boundary term.
    Paper: rho_o = 10, rho_x = 100. Terms: ``smoothness``, ``orientation``, ``goal``
    (``PositionTarget`` at the last knot, ``p[:, 0:3]``), ``start`` (at knot 0, ``x_start``).
    """

    param_dim = 3

    def __init__(self, robot, x_start: torch.Tensor, T: int = PAPER_T, preset: str = "paper",
                 bounds="urdf", roll=PAPER_ROLL, pitch=PAPER_PITCH, wrap_roll: bool = False, **weights):
        w = _preset_weights(preset, dict(rho_o=10.0, rho_x=100.0), weights)
        super().__init__(robot, T, w, bounds, roll, pitch, {"x_start": x_start}, wrap_roll)

    def _terms(self):
        w = self.weights
        return {"smoothness": self._smoothness(), "orientation": self._orientation(),
                "goal": PositionTarget(-1, w["rho_x"], p=slice(0, 3)),
                "start": PositionTarget(0, w["rho_x"], target=self.context["x_start"])}


_problem._LIBRARY_PROBLEMS = (TrajectoryProblem, FinalConfiguration, ViaPoint, FinalPosition)
