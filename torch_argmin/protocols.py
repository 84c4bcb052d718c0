"""What the library needs of a problem and of a robot, written down once.

The classes are ``typing.Protocol`` s (for annotations and ``isinstance`` checks); the functions
below are the one place where the library asks what an object provides (cheap attribute tests:
they run on every solver iteration). Anything with the members of :class:`Problem` works with
``solve``, ``sensitivity``, ``implicit_grad`` and ``ArgminLayer``; ``adapt`` also needs
:class:`AdaptableProblem`; the structured (block-banded) derivatives need
:class:`StructuredProblem`, and the closed-form one-pass derivatives :class:`ClosedFormProblem`
on a :class:`SecondOrderRobot`.
"""
from __future__ import annotations

import dataclasses
import functools

from typing import Any, Protocol, runtime_checkable

import torch


@runtime_checkable
class Problem(Protocol):
    """``cost(xi (B, *S), p (B, m)) -> (B,)``, problems in a batch independent; ``lower``/``upper``
    broadcastable to ``S`` (numbers or tensors, ``lower <= upper``).

    Optional members: ``check(xi, p, names=...)`` (validate inputs, return B), ``take(index)``
    (a sub-batch of a problem whose context has a batch dimension), ``tensors()`` (name -> every
    tensor the cost depends on besides ``xi`` and ``p``: those that require grad get gradients),
    ``initial_guess(p) -> xi0``, ``derivatives(xi, p) -> (cost, gradient, dense Hessian)``."""

    lower: Any
    upper: Any

    def cost(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class AdaptableProblem(Problem, Protocol):
    """A :class:`Problem` whose trajectories achieve a parameter: ``achieved(xi) -> (B, m)``
    (Algorithm 1's forward roll)."""

    def achieved(self, xi: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class Robot(Protocol):
    """``fk(q (..., dof)) -> Pose(position (..., 3), rotation (..., 3, 3))``, ``dof``, ``lower``,
    ``upper`` (``(dof,)``), ``dtype``, ``device``."""

    dof: int
    lower: torch.Tensor
    upper: torch.Tensor

    def fk(self, q: torch.Tensor) -> Any: ...


@runtime_checkable
class SecondOrderRobot(Robot, Protocol):
    """A :class:`Robot` with analytic derivatives: ``fk_second_order(q)`` (pose, Jacobians and
    contracted second derivatives) and ``jacobian(q)``.

    The expansion ``fk_second_order`` returns has ``position``, ``rotation``, ``dposition``,
    ``drotation`` and ``contract(weight_position, weight_rotation)``; optionally also
    ``dlast_row`` and ``contract(weight_position, weight_last_row=...)`` for weights on the
    rotation's last row only (:func:`last_row_expansion` asks). All of it analytic, without
    autograd: the closed-form solves run it in ``torch.inference_mode``."""

    def fk_second_order(self, q: torch.Tensor) -> Any: ...

    def jacobian(self, q: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class StructuredProblem(Problem, Protocol):
    """A trajectory problem over ``xi (B, T, d)``: ``cost = joint_cost + waypoint_cost``, the
    joint terms quadratic with Hessian ``kron(Q, I_d)`` (``band() -> (T, 4)``, the lower band of
    ``Q``), the way-point terms a sum of functions of one way-point's pose (``pose_cost(position,
    rotation, p)``); ``T``, ``dof``, ``robot``, ``dtype``, ``device``."""

    T: int
    dof: int
    robot: Any

    def band(self) -> torch.Tensor: ...

    def joint_cost(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor: ...

    def waypoint_cost(self, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class ClosedFormProblem(StructuredProblem, Protocol):
    """A :class:`StructuredProblem` with closed-form derivatives: ``joint_derivatives(xi, p) ->
    (value, gradient)``, ``pose_derivatives(position, rotation, p) -> PoseDerivatives`` and
    ``target_tangents(dp)`` (how the targets move with ``p``, for ``C dp``). Optionally
    ``gauss_newton_model = True`` with ``pose_derivatives(..., gauss_newton=True)`` filling
    ``PoseDerivatives.gauss_newton_row``: the solver's Gauss-Newton steps (see
    ``derivatives.gauss_newton_available``)."""

    def joint_derivatives(self, xi: torch.Tensor, p: torch.Tensor) -> Any: ...

    def pose_derivatives(self, position: torch.Tensor, rotation: torch.Tensor, p: torch.Tensor) -> Any: ...

    def target_tangents(self, dp: torch.Tensor) -> Any: ...


def _has(obj, names) -> bool:
    return all(hasattr(obj, n) for n in names)


def provides(obj, name: str) -> bool:
    """Whether ``obj`` has the method ``name``: an optional member of the contracts above
    (``check``, ``take``, ``tensors``, ``initial_guess``, ``derivatives``, ``achieved``,
    ``pose_cost``, ``to``; a robot's ``rotation_last_row``)."""
    return callable(getattr(obj, name, None))


def last_row_expansion(expansion) -> bool:
    """Whether a pose expansion offers the last-row shortcut (``dlast_row`` and
    ``contract(..., weight_last_row=...)``; see :class:`SecondOrderRobot`)."""
    return hasattr(type(expansion), "dlast_row")


def missing_problem_members(obj) -> list:
    """The members of :class:`Problem` that ``obj`` lacks (``cost`` also when it is not callable)."""
    out = [a for a in ("cost", "lower", "upper") if not hasattr(obj, a)]
    if "cost" not in out and not callable(obj.cost):
        out.append("a callable cost")
    return out


def is_structured(obj) -> bool:
    """Whether ``obj`` has the trajectory structure (:class:`StructuredProblem`) and its parts stand
    for its cost: ``band``, ``joint_cost``, ``waypoint_cost`` and ``pose_cost`` each defined with
    (or after) the members they stand for (:data:`STANDS_FOR`). A subclass that redefines ``cost``
    alone is not structured: its cost is no longer the sum of the parts it inherited."""
    return (_has(obj, ("band", "waypoint_cost", "joint_cost", "T", "dof"))
            and _stands_for(type(obj), ("band", "joint_cost", "waypoint_cost", "pose_cost"))
            and bool(getattr(obj, "structure_available", True)))  # (a composed problem's terms: registered kinds)


def has_second_order_robot(obj) -> bool:
    return hasattr(getattr(obj, "robot", None), "fk_second_order")


# What each shortcut of a trajectory problem stands for: the structured and closed-form paths use a
# shortcut only where the class that defines it is the class (or a subclass of the class) that
# defines each member it stands for. A subclass that redefines ``cost`` or a term without the
# shortcuts would otherwise be solved with the derivatives of its parent's cost. (What a shortcut
# calls is not listed: ``pose_derivatives`` reads ``position_terms`` as ``pose_terms`` does, so a
# redefined ``position_terms`` reaches both.)
STANDS_FOR = {
    "joint_cost": ("cost",),
    "waypoint_cost": ("cost",),
    "pose_cost": ("cost", "waypoint_cost", "waypoint_terms"),
    "band": ("cost", "joint_cost", "joint_terms", "anchor_terms"),
    "joint_derivatives": ("cost", "joint_cost", "joint_terms", "anchor_terms"),
    "pose_derivatives": ("cost", "waypoint_cost", "waypoint_terms", "pose_terms", "pose_cost"),
    "target_tangents": ("cost", "joint_cost", "waypoint_cost", "joint_terms", "waypoint_terms", "pose_terms",
                        "anchor_terms", "position_terms"),
}


def _owner(cls, name: str):
    return next((c for c in cls.__mro__ if name in vars(c)), None)


@functools.lru_cache(maxsize=256)
def _stands_for(cls, shortcuts: tuple) -> bool:
    """Whether every shortcut in ``shortcuts`` is defined with or after what it stands for."""
    for short in shortcuts:
        owner = _owner(cls, short)
        for member in STANDS_FOR[short]:
            defines = _owner(cls, member)
            if defines is not None and (owner is None or not issubclass(owner, defines)):
                return False
    return True


def is_closed_form(obj) -> bool:
    """Whether ``obj`` gives closed-form derivatives that match its cost: the members of
    :class:`ClosedFormProblem` on a :class:`SecondOrderRobot`, each derivative defined with (or
    after) the cost and the terms it differentiates (:data:`STANDS_FOR`; else the generic
    autograd path is used)."""
    return (is_structured(obj) and _has(obj, ("pose_derivatives", "joint_derivatives", "target_tangents"))
            and has_second_order_robot(obj) and bool(getattr(obj, "closed_form_available", True))
            and _stands_for(type(obj), ("joint_derivatives", "pose_derivatives", "target_tangents")))


@dataclasses.dataclass(frozen=True)
class Offers:
    """What a problem offers, asked once at the public boundary (:func:`offers`) and passed down,
    so that no step asks the problem again. ``engine``: the engine a solve resolved to
    (``"compiled"`` / ``"torch"``), None before it is resolved (``with_engine``)."""

    check: bool  # its own check(xi, p) ...
    check_names: bool  # ... taking the caller's argument names (names=)
    take: bool  # take(index): sub-batches of its context
    tensors: bool  # tensors(): the tensors its cost depends on, named
    initial_guess: bool  # initial_guess(p): a start
    achieved: bool  # achieved(xi): the parameter a trajectory achieves (adapt)
    derivatives: bool  # derivatives(xi, p): its own cost, gradient and Hessian
    structured: bool  # the trajectory structure (band, waypoint and joint costs)
    closed_form: bool  # closed-form derivatives that match its cost
    kernel_form: bool  # kernel_form(p): the compiled engine's form
    casadi: bool  # a CasADi form of its cost (the IPOPT baseline)
    to: bool  # to(dtype, device)
    engine: str | None = None

    def with_engine(self, engine: str) -> "Offers":
        return dataclasses.replace(self, engine=engine)


def offers(problem) -> Offers:
    """The :class:`Offers` of ``problem`` (for an object without the members of :class:`Problem`
    too: it then offers nothing, and the member check names what it lacks)."""
    has = lambda name: provides(problem, name)  # noqa: E731
    return Offers(check=has("check"), check_names=has("check") and check_takes_names(problem), take=has("take"),
                  tensors=has("tensors"), initial_guess=has("initial_guess"), achieved=has("achieved"),
                  derivatives=has("derivatives"), structured=is_structured(problem), closed_form=is_closed_form(problem),
                  kernel_form=has("kernel_form"),
                  casadi=has("symbolic_cost") and has("context_sizes") and has("library_cost") and problem.library_cost(),
                  to=has("to"))


def accepts_keyword(fn, name: str) -> bool:
    """Whether the callable ``fn`` takes a parameter ``name`` (False where it cannot be told)."""
    import inspect

    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def check_takes_names(obj) -> bool:
    """Whether ``obj.check`` accepts ``names=`` (the caller's argument names for its messages;
    once per class where ``check`` is the class's own method)."""
    fn = getattr(type(obj), "check", None)
    if callable(fn) and getattr(obj.check, "__func__", None) is fn:
        return _class_check_takes_names(type(obj))
    return accepts_keyword(obj.check, "names")


@functools.lru_cache(maxsize=256)
def _class_check_takes_names(cls) -> bool:
    return accepts_keyword(cls.check, "names")


def grad_tensors(obj, warn: bool = True) -> list:
    """The tensors of ``obj`` that require grad, each once: those of ``obj.tensors()`` where it
    defines it, else an ``nn.Module``'s parameters, else those its attributes hold (see
    :mod:`torch_argmin._tensors`; a warning names a tensor that requires grad that an explicit
    ``tensors()`` leaves out)."""
    from . import _tensors

    return _tensors.requiring_grad(obj, warn)


__all__ = ["Offers", "offers", "Problem", "AdaptableProblem", "Robot", "SecondOrderRobot", "StructuredProblem",
           "ClosedFormProblem", "provides", "missing_problem_members", "is_structured",
           "is_closed_form", "has_second_order_robot", "grad_tensors", "check_takes_names"]
