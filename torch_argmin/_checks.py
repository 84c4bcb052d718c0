"""Argument checks at the public boundary. Each raises ValueError("name: expected ..., got ...")."""
from __future__ import annotations

import math

import torch

from . import protocols as P


def _shape(x) -> str:
    return str(tuple(x.shape)) if isinstance(x, torch.Tensor) else type(x).__name__


def tensor(name: str, x, ndim: int | None = None, last: tuple | None = None, dtype=None, device=None,
           finite: bool = True) -> torch.Tensor:
    """Check that ``x`` is a floating tensor with ``ndim`` dims whose trailing dims equal ``last``
    (``None`` entries are free) on ``dtype``/``device``, and finite."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.dtype.is_floating_point:
        raise ValueError(f"{name}: expected a floating-point tensor, got {x.dtype}")
    if ndim is not None and x.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions{_pattern(ndim, last)}, got shape {_shape(x)}")
    if last is not None:
        tail = tuple(x.shape[x.ndim - len(last):]) if x.ndim >= len(last) else None
        if tail is None or any(e is not None and e != g for e, g in zip(last, tail)):
            raise ValueError(f"{name}: expected shape {_pattern(ndim, last).strip()}, got {_shape(x)}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    if device is not None and x.device != torch.device(device):
        raise ValueError(f"{name}: expected device {device}, got {x.device}")
    if finite and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return x


def _pattern(ndim, last) -> str:
    if last is None:
        return ""
    lead = ["B"] * ((ndim or len(last)) - len(last))
    return " (" + ", ".join(lead + ["*" if e is None else str(e) for e in last]) + ")"


def batch(name: str, x: torch.Tensor, b: int) -> None:
    """``x`` has leading batch size 1 or ``b``."""
    if x.shape[0] not in (1, b):
        raise ValueError(f"{name}: expected batch size 1 or {b} (that of xi/p), got {x.shape[0]}")


def problem_check(problem, xi, p, names, offers: P.Offers | None = None) -> None:
    """``problem.check(xi, p)`` with the caller's argument names where the problem supports it;
    for a problem without ``check``, the generic checks: tensors, finite, one dtype and device,
    ``p`` 2-D, equal batch sizes. ``offers``: the problem's :class:`~torch_argmin.protocols.Offers`
    (asked here when None)."""
    o = P.offers(problem) if offers is None else offers
    if not o.check:
        nx, np_ = names
        ref = None
        for name, t in ((nx, xi), (np_, p)):
            if t is None:
                continue
            tensor(name, t, ndim=2 if name == np_ else None)
            if t.ndim == 0:
                raise ValueError(f"{name}: expected a batch dimension first, got a 0-dim tensor")
            if ref is not None:
                if t.dtype != ref.dtype or t.device != ref.device:
                    raise ValueError(f"{name}: expected dtype {ref.dtype} on {ref.device} (that of {nx}), "
                                     f"got {t.dtype} on {t.device}")
                if t.shape[0] != ref.shape[0]:
                    raise ValueError(f"{name}: expected batch size {ref.shape[0]} (that of {nx}), got {t.shape[0]}")
            ref = t
        return
    if o.check_names:
        problem.check(xi, p, names=names)
    else:
        problem.check(xi, p)


def choice(name: str, value, options) -> None:
    if value not in options:
        raise ValueError(f"{name}: expected one of {list(options)}, got {value!r}")


# -- options shared by solve, adapt and ArgminLayer ---------------------------------------------


def count(name: str, value, minimum: int = 0) -> int:
    """An int (not a bool) >= ``minimum``."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return value


def tolerance(name: str, value) -> float:
    """A finite real number >= 0 (not a bool)."""
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and value >= 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return float(value)


def step_scales(name: str, values) -> tuple:
    """A non-empty sequence of positive finite numbers (one number is not a sequence)."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise ValueError(f"{name}: expected a sequence of positive step scales, e.g. (0.5, 1.0), got {values!r}")
    out = []
    for v in values:
        v = v.item() if isinstance(v, torch.Tensor) and v.numel() == 1 else v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected positive finite step scales, got {values!r}")
        out.append(float(v))
    if not out:
        raise ValueError(f"{name}: expected at least one step scale, got an empty sequence")
    return tuple(out)


# -- the problem contract -----------------------------------------------------------------------
def members(problem) -> None:
    """``problem`` has the members of :class:`~torch_argmin.protocols.Problem`."""
    missing = P.missing_problem_members(problem)
    if missing:
        raise ValueError("problem: expected an object with cost(xi, p) -> (B,), lower and upper, "
                         f"got a {type(problem).__name__} without {missing}")


def contract(problem, xi: torch.Tensor | None, p: torch.Tensor | None, names=("xi", "p"),
             achieved: bool = False, offers: P.Offers | None = None) -> None:
    """Validate ``problem`` against what every entry point needs of it, with the caller's names.

    A problem provides ``cost(xi (B, *S), p (B, m)) -> (B,)`` and ``lower``/``upper``
    broadcastable to ``S`` with ``lower <= upper`` (no NaN); ``adapt`` also needs
    ``achieved(xi) -> (B, m)``. Optional: ``check``, ``take``, ``tensors``, ``initial_guess``.
    The inputs are checked by :func:`problem_check`; for a
    problem without its own ``check`` the cost's shape is checked on the inputs. ``offers``: the
    problem's :class:`~torch_argmin.protocols.Offers` (asked here when None).
    """
    members(problem)
    o = P.offers(problem) if offers is None else offers
    if achieved and not o.achieved:
        raise ValueError("problem: adapt needs achieved(xi) -> p (the parameter a trajectory achieves), "
                         f"got a {type(problem).__name__} without it")
    problem_check(problem, xi, p, names, o)
    if xi is None:
        return
    shape = tuple(xi.shape[1:])
    box = []
    for attr in ("lower", "upper"):
        try:
            b = torch.as_tensor(getattr(problem, attr))
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"problem.{attr}: expected a number or a tensor, got "
                             f"{type(getattr(problem, attr)).__name__}") from None
        ok = b.ndim <= len(shape) and all(m in (1, n) for m, n in zip(reversed(b.shape), reversed(shape)))
        if not ok:
            raise ValueError(f"problem.{attr}: expected a shape that broadcasts to {shape} (that of {names[0]} "
                             f"without its batch dimension), got {tuple(b.shape)}")
        box.append(b)
    lo, hi = box[0], box[1].to(box[0].device)
    if bool(torch.isnan(lo).any() | torch.isnan(hi).any() | (lo > hi).any()):  # one test in the common case
        for attr, b in (("lower", lo), ("upper", hi)):
            if torch.isnan(b).any():
                raise ValueError(f"problem.{attr}: expected no NaN")
        raise ValueError("problem: expected lower <= upper everywhere, got lower > upper")
    if p is not None and not o.check:
        tensors_match(problem, p, names[1])
        outputs(problem, xi, p, names, achieved)


def outputs(problem, xi: torch.Tensor, p: torch.Tensor, names=("xi", "p"), achieved: bool = False) -> None:
    """What a problem's callables return, checked once on the inputs before any work: ``cost`` a
    floating tensor ``(B,)`` differentiable in ``xi`` (every method differentiates it), and with
    ``achieved`` (for ``adapt``) ``achieved(xi)`` a floating tensor of the shape, dtype and device
    of ``p``. (Non-finite values are not errors here: they end in an honest status.)"""
    x = xi.detach().requires_grad_(True)
    with torch.enable_grad():
        f = problem.cost(x, p.detach())
    if not isinstance(f, torch.Tensor) or tuple(f.shape) != (xi.shape[0],):
        raise ValueError(f"problem.cost: expected a tensor of shape ({xi.shape[0]},) (one cost per "
                         f"problem of the batch), got {_shape(f)}")
    if not f.is_floating_point():
        raise ValueError(f"problem.cost: expected a floating-point tensor, got {f.dtype}")
    if not f.requires_grad:
        raise ValueError(f"problem.cost: expected a cost differentiable in {names[0]} (torch operations on "
                         "the xi it is given), got one without a gradient: computed on a detached copy, "
                         "through NumPy or .item()?")
    if not achieved:
        return
    with torch.no_grad():
        a = problem.achieved(xi.detach())
    if not isinstance(a, torch.Tensor) or tuple(a.shape) != tuple(p.shape):
        raise ValueError(f"problem.achieved: expected a tensor of shape {tuple(p.shape)} (that of {names[1]}: the "
                         f"parameter each trajectory achieves), got {_shape(a)}")
    if a.dtype != p.dtype or a.device != p.device:
        raise ValueError(f"problem.achieved: expected {p.dtype} on {p.device} (that of {names[1]}), got "
                         f"{a.dtype} on {a.device}")


def tensors_match(problem, p: torch.Tensor, name: str = "p") -> None:
    """The floating tensors ``problem`` holds have the dtype and the device of ``p`` (else its cost
    would fail deep inside, or silently compute in another precision)."""
    from . import _tensors

    held = _tensors.named(problem)  # (the box is converted to the inputs' dtype and device: not checked)
    other = {k: t for k, t in held.items() if isinstance(t, torch.Tensor) and t.is_floating_point()
             and k not in ("lower", "upper") and (t.dtype != p.dtype or t.device != p.device)}
    if other:
        k, t = next(iter(other.items()))
        raise ValueError(f"{name}: {p.dtype} on {p.device}, but the {type(problem).__name__} problem holds "
                         f"{sorted(other)[:5]} as {t.dtype} on {t.device}; convert one of them (p.to(...), or the "
                         f"problem's tensors: ArgminLayer.to(...) converts them)")
