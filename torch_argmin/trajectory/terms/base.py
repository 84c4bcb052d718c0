"""What every cost term of a :class:`~torch_argmin.trajectory.TrajectoryProblem` shares: its weight,
its target (a constant or columns of ``p``), its knot, and how a problem attaches it.

A term is written by the user as a small spec (``PositionTarget(knot=25, weight=1e3, p=slice(0, 3))``)
and *attached* by the problem it is given to (:meth:`Term.attach`): a copy whose numbers are tensors
of the problem's dtype and device (a tensor of that dtype and device is kept as it is, so that one
that requires grad gets gradients), its knot resolved in ``[0, T)`` and its target checked. The
problem sums its attached terms; each term kind says in which of three roles it enters the cost:

- ``"joint"``: quadratic in ``xi (B, T, d)`` with a constant Hessian ``kron(Q, I_d)``, ``Q`` banded
  (:meth:`value_and_gradient`, :meth:`band`);
- ``"pose"``: a sum over knots of a function of one knot's end-effector pose (:meth:`pose_value`;
  the closed-form derivatives where the kind has them);
- ``"knot"``: a sum over knots of a function of one knot's configuration that reads more than the
  end effector (the link spheres of :class:`SphereObstacles`): :meth:`knot_value`.

So the Hessian of every problem is the constant band plus one ``d x d`` block per knot, whatever
its terms. Attached terms keep these attributes assignable: ``weight`` and ``target`` (checked as
at attachment; the problem reads them at every evaluation, so an assignment is honoured), the
others are fixed (an AttributeError says so).
"""
from __future__ import annotations

import copy
import math

import torch

from ... import _checks
from ..parameters import is_parameter, refuse_reshaped

BAND_WIDTH = 4  # diagonals of the joint terms' band: third differences couple four knots


class Target:
    """A term's target: a constant ``(width,)`` or ``(B, width)``, or the columns ``p[:, cols]``."""

    def __init__(self, width: int, target=None, p=None, name: str = "target"):
        if (target is None) == (p is None):
            raise ValueError(f"{name}: expected a constant (target=...) or columns of p (p=slice(a, b)), "
                             f"exactly one, got {'both' if target is not None else 'neither'}")
        self.width, self.constant, self.columns = width, target, None
        if p is not None:
            if not isinstance(p, slice) or p.step not in (None, 1) or not all(
                    isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (p.start, p.stop)):
                raise ValueError(f"p: expected slice(a, b) with integers 0 <= a < b, got {p!r}")
            if p.stop - p.start != width:
                raise ValueError(f"p: expected {width} columns, got {p!r} ({p.stop - p.start} columns)")
            self.columns = slice(p.start, p.stop)


def values_bytes(tensors) -> bytes:
    """The values of ``tensors`` as bytes (what a cache key compares; their dtypes and shapes are in the
    key's structure)."""
    out = []
    for t in tensors:
        t = t.detach() if t.requires_grad else t
        out.append((t.numpy() if t.device.type == "cpu" else t.cpu().numpy()).tobytes())
    return b"".join(out)


class Term:
    """Base of the term kinds. Subclasses set :attr:`role`, :attr:`kind` (their registered name) and
    :attr:`width` (of the target, 0 for a term without one), and implement the forms of their role."""

    role = "joint"
    kind = "term"
    width = 0
    kernel = False  # whether the compiled kernels evaluate this kind (rows of the kernels' term table: lower)
    kernel_slot = None  # the kernels' target slot of its target: "a" joints, "p" positions, "o" obstacle centres
    # where the compiled backward gives the partials of its tensors: attribute -> a field of kernels.layout's
    # Targets / Partials whose rows this term lowered ("a_rho"), or (field, entry) for a fixed entry
    kernel_partials: dict = {}
    closed_form = False  # whether its pose derivatives are given in closed form (role "pose")
    achieves = False  # whether a trajectory achieves this term's target (Algorithm 1's forward roll)
    tensors_named = ("weight",)  # the tensors a problem lists for this term (besides its target)
    _assignable = ("weight", "target")

    def __init__(self, weight, knot=None, target=None, p=None):
        self._spec = dict(weight=weight, knot=knot)
        self._target = Target(self.width, target, p) if self.width else None
        self._attached = False

    # -- attachment --------------------------------------------------------------------------
    def attach(self, name: str, T: int, d: int, dtype, device) -> "Term":
        """A copy of this spec checked for a problem of ``T`` knots, ``d`` joints, ``dtype`` and
        ``device`` (the spec itself is unchanged)."""
        new = copy.copy(self)
        object.__setattr__(new, "_attached", False)
        new.name, new.T, new.d, new.dtype, new.device = name, T, d, dtype, device
        new.weight = new._scalar("weight", self._spec["weight"], nonnegative=True)
        new.knot = new._knot(self._spec["knot"])
        new.columns = None if self._target is None else self._target.columns
        new.target = None
        if self._target is not None and self._target.constant is not None:
            new.target = new._constant(self._target.constant)
        new._attach_more(self)
        if self._attached:  # a term of another problem: its current values, not its spec's
            for name in self._assignable:
                if name == "target":
                    if self.target is not None and new.columns is None:
                        object.__setattr__(new, "target", new._constant(self.target))
                else:
                    object.__setattr__(new, name, new._checked(name, getattr(self, name)))
        object.__setattr__(new, "_preset", None)
        object.__setattr__(new, "_attached", True)
        return new

    def _attach_more(self, spec: "Term") -> None:
        """What a kind checks and converts beyond the weight, knot and target."""

    def __setattr__(self, name, value):
        if name.startswith("_") or not self.__dict__.get("_attached", False):
            object.__setattr__(self, name, value)
            return
        if self.__dict__.get("_preset"):
            raise AttributeError(f"{self.name}.{name}: a {self._preset}'s terms follow its weights, roll, pitch and "
                                 "context: assign those")
        if name not in self._assignable:
            raise AttributeError(f"{self.name}.{name}: fixed when the term was given to its problem; build the "
                                 f"problem with a new {type(self).__name__}")
        if name == "target":
            if self.columns is not None:
                raise AttributeError(f"{self.name}.target: this term's target is p[:, {self.columns.start}:"
                                     f"{self.columns.stop}] (give it through p)")
            value = self._constant(value)
        else:
            value = self._checked(name, value)
        object.__setattr__(self, name, value)

    def _checked(self, name: str, value):
        """An assigned attribute of ``_assignable`` beyond weight and target: the kinds' own."""
        return self._scalar(name, value, nonnegative=name == "weight")

    def _scalar(self, name: str, value, nonnegative: bool = False) -> torch.Tensor:
        label = f"{self.name}.{name}"
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                raise ValueError(f"{label}: expected a scalar, got shape {tuple(value.shape)}")
            _checks.tensor(label, value, dtype=self.dtype, device=self.device)
            if value.ndim and is_parameter(value):
                refuse_reshaped(label, value, "()")
            out = value if value.ndim == 0 else value.reshape(())  # (the tensor itself: its gradient is the caller's)
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            out = torch.tensor(float(value), dtype=self.dtype, device=self.device)
        else:
            raise ValueError(f"{label}: expected a finite number or a scalar tensor, got {value!r}")
        if nonnegative and bool(out < 0):  # a negative weight rewards what the term penalises
            raise ValueError(f"{label}: expected a weight >= 0, got {float(out)!r}")
        return out

    def _knot(self, knot):
        if knot is None:
            return None
        if not isinstance(knot, int) or isinstance(knot, bool) or not -self.T <= knot < self.T:
            raise ValueError(f"{self.name}.knot: expected a knot index in [-{self.T}, {self.T}), got {knot!r}")
        return knot % self.T

    def _constant(self, value) -> torch.Tensor:
        """A constant target ``(width,)`` or ``(B, width)`` -> ``(1 | B, width)``."""
        label = f"{self.name}.target"
        v = _checks.tensor(label, value, last=(self.width,), dtype=self.dtype, device=self.device)
        if v.ndim == 1 and is_parameter(v):
            refuse_reshaped(label, v, f"(1, {self.width}) or (B, {self.width})")
        v = v.reshape(1, self.width) if v.ndim == 1 else _checks.tensor(label, v, ndim=2)
        if v.shape[0] == 0:
            raise ValueError(f"{label}: expected ({self.width},) or a batch of at least one, (B, {self.width}), "
                             "got an empty batch")
        return v

    @property
    def waypoint(self):  # the names the structured derivatives read
        return self.knot

    @property
    def rho(self):
        return self.weight

    # -- the compiled kernels' table (trajectory.kernel_form) --------------------------------------
    @property
    def kernel_rows(self) -> int:
        """How many rows of its ``kernel_slot`` its target fills."""
        return 1

    def lower(self, rows) -> None:
        """Add this term's rows to the kernels' table (a :class:`~..kernel_form.TableRows`); a kind
        with ``kernel = True`` defines it."""
        raise NotImplementedError(f"{type(self).__name__} has no compiled form")

    # -- targets -----------------------------------------------------------------------------
    def target_at(self, p: torch.Tensor) -> torch.Tensor:
        """The target at ``p (B, m)``: ``(B | 1, width)``."""
        return p[:, self.columns] if self.columns is not None else self.target

    def tangent(self, dp: torch.Tensor):
        """How the target moves when ``p`` moves by ``dp (B, m)``: ``(B, width)``, None for a constant."""
        return None if self.columns is None else dp[:, self.columns]

    def batched(self) -> dict:
        """The tensors of this term with a batch dimension (``take`` slices them): name -> tensor."""
        return {"target": self.target} if self.target is not None else {}

    def taken(self, index: torch.Tensor) -> "Term":
        new = copy.copy(self)
        for name, t in self.batched().items():
            if t.shape[0] > 1:
                object.__setattr__(new, name, t[index])
        return new

    def converted(self, dtype, device) -> "Term":
        """This attached term with every tensor converted."""
        new = copy.copy(self)
        object.__setattr__(new, "dtype", dtype)
        object.__setattr__(new, "device", device)
        for name, t in list(vars(self).items()):
            if isinstance(t, torch.Tensor):  # (indices keep their integer dtype)
                object.__setattr__(new, name, t.to(dtype=dtype if t.is_floating_point() else t.dtype, device=device))
        return new

    def tensors(self) -> dict:
        """The tensors the cost depends on through this term, name -> tensor (for gradients)."""
        out = {n: getattr(self, n) for n in self.tensors_named}
        if self.target is not None:
            out["target"] = self.target
        return out

    def key_parts(self, targets: bool = True) -> tuple:
        """This term by value, in two parts: its structure (kind, knot, columns, its tensors' names
        and shapes, its flags) and its tensors (``targets=False``: without the constant target), whose
        values a problem's :meth:`static_key` reads in one pass."""
        attrs = vars(self)
        layout = attrs.get("_key_layout")
        if layout is None or layout[0] != len(attrs):  # which attributes are tensors and flags: once per layout
            tensor_names = tuple(n for n, t in attrs.items() if isinstance(t, torch.Tensor))
            flag_names = tuple(n for n, t in attrs.items() if isinstance(t, bool))
            layout = (len(attrs) + (0 if "_key_layout" in attrs else 1), tensor_names, flag_names)
            object.__setattr__(self, "_key_layout", layout)
        tensors = [attrs[n] for n in layout[1] if n != "target" or targets]
        if any(not isinstance(t, torch.Tensor) for t in tensors):  # (an attribute that is no longer a tensor)
            object.__delattr__(self, "_key_layout")
            return self.key_parts(targets)
        names = tuple((n, tuple(t.shape), t.dtype) for n, t in zip((n for n in layout[1] if n != "target" or targets),
                                                                     tensors))
        flags = tuple(attrs[n] for n in layout[2])
        cols = None if self.columns is None else (self.columns.start, self.columns.stop)
        return (self.kind, self.knot, cols, names, flags) + self._key_extra(), tensors

    def _key_extra(self) -> tuple:
        return ()

    def key(self, targets: bool = True) -> tuple:
        """This term by value (its structure and its tensors' bytes; ``targets=False``: without the
        constant target's): what the problem's caches are keyed on, never tensors' identities."""
        structure, tensors = self.key_parts(targets)
        return structure + (values_bytes(tensors),)

    def describe(self) -> str:
        at = "" if self.knot is None else f" at knot {self.knot}"
        tgt = "" if not self.width else (f", target p[:, {self.columns.start}:{self.columns.stop}]"
                                         if self.columns is not None else ", a constant target")
        return f"{type(self).__name__}(weight={float(self.weight.detach()):g}{at}{tgt})"

    # -- the symbolic (CasADi) form ----------------------------------------------------------------
    def symbolic(self, ca, sym) -> object:
        """This term as a CasADi expression of one problem (``sym``: a :class:`Symbolic`)."""
        raise NotImplementedError(f"{type(self).__name__} has no CasADi form")

    def symbolic_target(self, sym):
        """The target as a CasADi column: columns of ``p`` or the constant's row ``sym.row``."""
        if self.columns is not None:
            return sym.p[self.columns.start:self.columns.stop]
        return sym.constant(self)


def diff(xi: torch.Tensor, order: int) -> torch.Tensor:
    """``order``-th differences along time: ``(B, T, d)`` -> ``(B, T - order, d)``."""
    for _ in range(order):
        xi = xi[:, 1:] - xi[:, :-1]
    return xi


def diff_transpose(r: torch.Tensor) -> torch.Tensor:
    """``D_1^T r`` for first differences along time: ``(B, L, d)`` -> ``(B, L + 1, d)``."""
    return torch.nn.functional.pad(r, (0, 0, 1, 0)) - torch.nn.functional.pad(r, (0, 0, 0, 1))


def lower_band(q: torch.Tensor) -> torch.Tensor:
    """The lower band ``(T, 4)`` of a banded symmetric ``q (T, T)``: ``band[t, k] = q[t, t - k]``."""
    T = q.shape[0]
    band = torch.zeros(T, BAND_WIDTH, dtype=q.dtype)
    for k in range(BAND_WIDTH):
        band[k:, k] = torch.diagonal(q, -k)
    return band


def radians_from_degrees(x: float) -> float:
    return x * math.pi / 180.0
