"""The tensors a problem holds, found as ``nn.Module`` finds its parameters.

A problem's cost may depend on tensors besides ``xi`` and ``p`` (weights, targets, context). The
backward pass needs those that require grad; the dtype check needs all of them. They are, in
order of precedence:

- ``problem.tensors()`` where the problem defines it (the explicit list; a warning names a tensor
  that requires grad and that the walk below finds but the list leaves out);
- the parameters of a problem that is an ``nn.Module``;
- else the tensors reachable from the problem's attributes (:func:`walk`): attributes, entries of
  dicts, items of lists and tuples, and the attributes of plain sub-objects, by dotted path
  (``"lam"``, ``"weights.rho"``, ``"net.0"``), at most ``DEPTH`` levels down, each tensor once.
  Robots (objects with ``fk``) are not walked: their kinematic constants are data, not parameters;
  nor are attributes whose name contains ``cache``.
"""
from __future__ import annotations

import warnings

import torch
from torch import nn

DEPTH = 4  # levels of attributes, containers and sub-objects walked below the problem
_SKIP = (type, type(warnings), nn.Module)  # classes, Python modules; nn.Modules answer for themselves


def walk(obj, depth: int = DEPTH) -> dict[str, torch.Tensor]:
    """Every tensor reachable from ``obj``'s attributes: ``{dotted path: tensor}``, each once (the
    first path found)."""
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = {id(obj)}
    _walk(obj, "", depth, out, seen)
    return out


def _children(obj):
    if isinstance(obj, dict):
        return [(str(k), v) for k, v in obj.items()]
    if isinstance(obj, (list, tuple)):
        return [(str(i), v) for i, v in enumerate(obj)]
    if isinstance(obj, nn.Module):
        return list(obj.named_parameters()) + list(obj.named_buffers())
    if isinstance(obj, _SKIP) or callable(obj) or not hasattr(obj, "__dict__") or hasattr(obj, "fk"):
        return []
    return [(k, v) for k, v in vars(obj).items() if "cache" not in k]


def _walk(obj, prefix: str, depth: int, out: dict, seen: set) -> None:
    for name, value in _children(obj):
        path = f"{prefix}{name}"
        if isinstance(value, torch.Tensor):
            if id(value) not in seen:
                seen.add(id(value))
                out[path] = value
        elif depth > 0 and id(value) not in seen and not isinstance(value, (str, bytes, int, float, bool)):
            seen.add(id(value))
            _walk(value, path + ".", depth - 1, out, seen)


def named(problem) -> dict[str, torch.Tensor]:
    """The problem's tensors by name: ``tensors()``, an ``nn.Module``'s parameters and buffers, or
    :func:`walk`."""
    if callable(getattr(problem, "tensors", None)):
        return dict(problem.tensors())
    if isinstance(problem, nn.Module):
        return {**dict(problem.named_parameters()), **dict(problem.named_buffers())}
    return walk(problem)


def requiring_grad(problem, warn: bool = True) -> list[torch.Tensor]:
    """The problem's tensors that require grad, each once: what the backward pass differentiates."""
    return list(requiring_grad_named(problem, warn).values())


def requiring_grad_named(problem, warn: bool = True) -> dict[str, torch.Tensor]:
    """:func:`requiring_grad` by name (the first name of a tensor held under several)."""
    seen, out = set(), {}
    for k, t in named(problem).items():
        if isinstance(t, torch.Tensor) and t.requires_grad and id(t) not in seen:  # (live objects: ids unique)
            seen.add(id(t))
            out[k] = t
    if warn and callable(getattr(problem, "tensors", None)) and not isinstance(problem, ModuleWith):
        left_out = [k for k, t in walk(problem).items() if t.requires_grad and id(t) not in seen]
        if left_out:
            warnings.warn(f"torch_argmin: {type(problem).__name__}.tensors() leaves out {left_out}, which "
                          f"require grad: they get no gradient (list them in tensors(), or detach them)",
                          RuntimeWarning, stacklevel=4)
    return out


def floating_dtypes(problem) -> dict[torch.dtype, list[str]]:
    """The floating dtypes of the problem's tensors: ``{dtype: [names]}``."""
    out: dict[torch.dtype, list[str]] = {}
    for k, t in {**walk(problem), **named(problem)}.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            out.setdefault(t.dtype, []).append(k)
    return out


def _child(obj, key: str):
    if isinstance(obj, dict):
        k = next((k for k in obj if str(k) == key), key)
        return obj[k], k
    if isinstance(obj, (list, tuple)):
        return obj[int(key)], int(key)
    return getattr(obj, key), key


def _with_child(obj, key, value):
    """A shallow copy of ``obj`` whose child ``key`` is ``value``."""
    import copy

    if isinstance(obj, dict):
        new = dict(obj)
        new[key] = value
        return new
    if isinstance(obj, list):
        new = list(obj)
        new[key] = value
        return new
    if isinstance(obj, tuple):
        return tuple(value if i == key else v for i, v in enumerate(obj))
    new = copy.copy(obj)
    object.__setattr__(new, key, value)
    return new


def replace(obj, path: str, value):
    """A copy of ``obj`` whose tensor at the dotted ``path`` (as :func:`walk` names it) is
    ``value``: the objects and containers along the path are copied, nothing else, and ``obj`` is
    not changed."""
    head, _, rest = path.partition(".")
    child, key = _child(obj, head)
    return _with_child(obj, key, replace(child, rest, value) if rest else value)


class _Swapped:
    """Within: the named tensors of the ``nn.Module`` ``module`` (dotted parameter, buffer or
    attribute paths) are the given ones; restored on exit (as ``torch.func.functional_call``
    swaps them, for a module whose cost is not its ``forward``)."""

    def __init__(self, module: nn.Module, mapping: dict):
        self.module, self.mapping, self.saved = module, mapping, []

    def __enter__(self):
        for path, t in self.mapping.items():
            owner_path, _, name = path.rpartition(".")
            owner = self.module.get_submodule(owner_path) if owner_path else self.module
            for kind, store in (("parameter", owner._parameters), ("buffer", owner._buffers)):
                if name in store:
                    self.saved.append((owner, name, kind, store.pop(name)))
                    break
            else:
                self.saved.append((owner, name, "attribute", owner.__dict__.get(name)))
            owner.__dict__[name] = t
        return self.module

    def __exit__(self, *exc):
        for owner, name, kind, old in reversed(self.saved):
            owner.__dict__.pop(name, None)
            if kind == "parameter":
                owner._parameters[name] = old
            elif kind == "buffer":
                owner._buffers[name] = old
            elif old is not None:
                owner.__dict__[name] = old
        self.saved = []
        return False


class ModuleWith:
    """An ``nn.Module`` problem seen with some of its tensors replaced: every method called through
    this view runs with them swapped in (the module itself is unchanged outside the call)."""

    def __init__(self, module: nn.Module, mapping: dict):
        self._module, self._mapping = module, dict(mapping)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_module", "_mapping"):  # (copy and pickle ask a fresh, empty view)
            raise AttributeError(name)
        value = getattr(self._module, name)
        if not callable(value) or isinstance(value, torch.Tensor):
            with _Swapped(self._module, self._mapping):
                return getattr(self._module, name)

        def call(*args, **kwargs):
            with _Swapped(self._module, self._mapping):
                return value(*args, **kwargs)

        return call

    def tensors(self) -> dict:
        return {**{k: v for k, v in named(self._module).items()}, **self._mapping}

    def __repr__(self) -> str:
        return f"{type(self._module).__name__} with {sorted(self._mapping)} replaced"


def with_tensors(problem, mapping: dict):
    """``problem`` with the named tensors of ``mapping`` in place of its own (names as
    :func:`named` gives them), functionally: ``problem.with_tensors`` where it defines it, a
    swapping view of an ``nn.Module``, else a copy along each tensor's path (:func:`replace`)."""
    if not mapping:
        return problem
    if callable(getattr(problem, "with_tensors", None)):
        return problem.with_tensors(mapping)
    names = named(problem)
    unknown = [k for k in mapping if k not in names]
    if unknown:
        raise ValueError(f"params: {unknown[0]!r} is not a tensor of the {type(problem).__name__} problem "
                         f"(its tensors: {sorted(names)})")
    for k, t in mapping.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"params: expected a tensor for {k!r}, got {type(t).__name__}")
        if t.shape != names[k].shape:
            raise ValueError(f"params: expected shape {tuple(names[k].shape)} for {k!r} (that of the problem's), "
                             f"got {tuple(t.shape)}")
    if isinstance(problem, nn.Module):
        return ModuleWith(problem, mapping)
    new = problem
    for k, t in mapping.items():
        new = replace(new, k, t)
    return new
