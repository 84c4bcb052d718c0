"""Trajectory problems as ``nn.Module`` objects: the weights (and targets) given as ``nn.Parameter``.

A trajectory problem's tensors are its terms' (``problem.tensors()``: ``"via.weight"``,
``"smoothness.jerk"``, a preset's ``"weight:rho_o"``, ``"q_start"``). Those that are
``nn.Parameter`` objects are the module's parameters, under the same names (a dotted name ``"via.weight"``
is the parameter ``weight`` of the submodule ``via``), so that

- ``problem.parameters()`` and the ``ArgminLayer``'s list them (an optimizer over
  ``layer.parameters()`` learns them), ``state_dict()`` saves them and ``load_state_dict()`` writes
  them (in place: the problem holds the same objects);
- ``layer.to(...)``, ``problem.double()`` / ``.float()`` (``nn.Module``'s conversions, which call
  :meth:`ParameterModule._apply`) convert the problem in place, the parameters as the same
  objects (those the optimizer holds);
- ``layer(p, params={name: tensor})`` takes the same names (the layer's own,
  ``"problem.<name>"``, too).

The registry is derived, never stored: ``_parameters`` and ``_modules`` are computed from the
problem's tensors at each access, so a replaced term or weight is never listed stale. A
parameter is checked again at each solve (:meth:`ParameterModule.check_parameters`): an optimizer
writes it in place, past the constructor's checks (a negative weight is refused there, not solved).
"""
from __future__ import annotations

import torch
from torch import nn


class Held(nn.Module):
    """The parameters of one term of a composed problem, as a submodule (``"via"`` holding
    ``weight``): what makes ``"via.weight"`` a name ``nn.Module`` saves and loads."""

    def __init__(self, params: dict):
        super().__init__()
        for name, t in params.items():
            self._parameters[name] = t

    def extra_repr(self) -> str:
        return ", ".join(f"{k}: {tuple(t.shape)}" for k, t in self._parameters.items())


def is_parameter(value) -> bool:
    """Whether ``value`` is an ``nn.Parameter`` (a plain tensor answered at once: ``isinstance`` with
    ``nn.Parameter`` runs Python code for every tensor, and the solvers ask at every call)."""
    return type(value) is not torch.Tensor and isinstance(value, nn.Parameter)


def learnable(problem) -> dict[str, nn.Parameter]:
    """The problem's tensors that are ``nn.Parameter`` objects, by the names of ``tensors()``."""
    return {k: t for k, t in problem.tensors().items() if is_parameter(t)}


def refuse_reshaped(label: str, value, want: str) -> None:
    """A tensor given as an ``nn.Parameter`` is used as it is (it stays the optimizer's tensor): one
    that would have to be reshaped to ``want`` (a view, no longer the caller's parameter) is refused."""
    raise ValueError(f"{label}: an nn.Parameter is used as it is (so that it stays your optimizer's tensor), "
                     f"so it must have the shape the problem stores, {want}; got {tuple(value.shape)}")


class ParameterModule(nn.Module):
    """The ``nn.Module`` side of a trajectory problem (see the module's docstring)."""

    @property
    def _parameters(self) -> dict:
        return {k: t for k, t in learnable(self).items() if "." not in k}

    @_parameters.setter
    def _parameters(self, value) -> None:  # (nn.Module.__init__ sets an empty dict: the registry is derived)
        pass

    @property
    def _modules(self) -> dict:
        groups: dict = {}
        for k, t in learnable(self).items():
            if "." in k:
                head, rest = k.split(".", 1)
                groups.setdefault(head, {})[rest] = t
        return {head: Held(params) for head, params in groups.items()}

    @_modules.setter
    def _modules(self, value) -> None:
        pass

    def check_parameters(self) -> None:
        """The checks of construction, again, on the tensors that are parameters (an optimizer
        writes them in place): a ValueError names the one that fails."""

    def _apply(self, fn, recurse: bool = True):
        """``nn.Module``'s conversions (``.double()``, ``.float()``, a layer's ``.to(...)``): the
        problem converted in place; its parameters stay the same objects (converted as
        ``nn.Module`` converts its own), the rest (robot, bounds, other tensors) is converted as
        :meth:`to` converts it. (``problem.to(...)`` itself returns a converted copy.)"""
        probe = fn(torch.zeros((), dtype=self.dtype, device=self.device))
        changes = probe.dtype != self.dtype or probe.device != self.device
        if changes and not callable(getattr(self.robot, "to", None)):  # (before anything is converted)
            raise ValueError(f"dtype/device: the robot {type(self.robot).__name__} has no to(dtype, device)")
        with torch.no_grad():
            for prm in {id(t): t for t in learnable(self).values()}.values():
                prm.data = fn(prm.data)
                if prm.grad is not None:
                    prm.grad.data = fn(prm.grad.data)
        if not changes:
            return self
        self._become(self.to(dtype=probe.dtype, device=probe.device))
        return self

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict``, in place: the values are copied into the problem's own
        parameters (the objects its terms and your optimizer hold). ``assign=True`` (which would
        swap in the given tensors) is refused: the problem's parameters are derived from its terms."""
        if assign:
            raise ValueError(f"assign: {type(self).__name__}.load_state_dict copies into its parameters in place; "
                             "assign=True is not supported (load with assign=False, or build the problem with the "
                             "tensors you want it to hold)")
        return super().load_state_dict(state_dict, strict=strict)

    def _become(self, other) -> None:
        """This problem takes ``other``'s state (``__setstate__`` re-binds its entries to it)."""
        self.__setstate__(dict(other.__dict__))
