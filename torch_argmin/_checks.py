"""Argument checks at the public boundary. Each raises ValueError("name: expected ..., got ...")."""
from __future__ import annotations

import torch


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


def problem_check(problem, xi, p, names) -> None:
    """``problem.check(xi, p)`` with the caller's argument names where the problem supports it;
    for a problem without ``check``, the generic checks: tensors, finite, one dtype and device,
    ``p`` 2-D, equal batch sizes."""
    if not hasattr(problem, "check"):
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
    import inspect

    try:
        takes_names = "names" in inspect.signature(problem.check).parameters
    except (TypeError, ValueError):
        takes_names = False
    if takes_names:
        problem.check(xi, p, names=names)
    else:
        problem.check(xi, p)


def choice(name: str, value, options) -> None:
    if value not in options:
        raise ValueError(f"{name}: expected one of {list(options)}, got {value!r}")
