"""Which engine runs a solve, and the compiled engine's side of the seam.

Two engines run the same algorithm: ``"torch"`` (the reference: any problem, any device,
autograd, batched tensor operations) and ``"compiled"`` (numba kernels of
:mod:`torch_argmin._kernels` for the library's own trajectory problems on CPU tensors: one
compiled call per solve, problem by problem). ``"auto"`` takes the compiled engine wherever it
applies: it is faster at every batch size measured (see docs/design.md).

The compiled engine applies where the problem gives a :class:`~torch_argmin.trajectory.KernelForm`
(``problem.kernel_form(p)``: the three trajectory problems, not subclasses that redefine a term,
on a robot with ``folded_chain``), the tensors are on the CPU, ``hessian`` is ``"auto"`` or
``"structured"`` and numba can be imported (a missing or broken numba falls back to the torch
engine with one warning naming the reason). It computes in float64; a float32 problem gets its
results in float32, with the float32 tolerances and round-off floors of the torch engine.
"""
from __future__ import annotations

import functools
import os
import warnings

import numpy as np
import torch

from . import modes
from . import protocols as P

ENGINES = modes.ENGINES
STATUS_NAMES = ("max_iters", "converged", "line_search_failed", "nonfinite")  # the kernels' codes


@functools.lru_cache(maxsize=1)
def _numba_reason() -> str | None:
    """None where numba and the kernels import, else why not (once per process)."""
    if os.environ.get("TORCH_ARGMIN_NO_NUMBA"):
        return "TORCH_ARGMIN_NO_NUMBA is set"
    try:
        from . import _kernels  # noqa: F401
    except Exception as exc:  # ImportError, or numba refusing this numpy
        return f"numba could not be imported ({type(exc).__name__}: {exc})"
    return None


def compiled_available() -> bool:
    """Whether the compiled engine can run here (numba imports)."""
    return _numba_reason() is None


@functools.lru_cache(maxsize=1)
def _warn_unavailable(reason: str) -> None:
    warnings.warn(f"torch_argmin: the compiled engine is unavailable ({reason}); using the torch engine",
                  RuntimeWarning, stacklevel=4)


def _why_not(problem, like: torch.Tensor, hessian: str) -> str | None:
    """Why the compiled engine does not apply to ``problem`` (None where it does)."""
    if like.device.type != "cpu":
        return f"the tensors are on {like.device} (the compiled engine runs on the CPU)"
    if hessian == "dense":
        return "hessian='dense' asks for the torch engine's dense path"
    if not P.provides(problem, "kernel_form"):
        return f"{type(problem).__name__} gives no kernel_form (only the library's trajectory problems do)"
    return None


def resolve(problem, p: torch.Tensor, engine: str, hessian: str = "auto"):
    """The engine that runs ``problem``: ``("compiled", form)`` or ``("torch", None)``.

    ``engine="compiled"`` raises a ValueError saying why where the compiled engine cannot run
    ``problem``; ``"auto"`` falls back to the torch engine (with one warning where numba is
    missing)."""
    if engine == "torch":
        return "torch", None
    why = _why_not(problem, p, hessian)
    form = None
    if why is None:
        form = problem.kernel_form(p)
        if form is None:
            why = (f"{type(problem).__name__} redefines a cost term or its derivatives, or its robot gives "
                   "no folded_chain")
    if why is None:
        reason = _numba_reason()
        if reason is not None:
            if engine == "compiled":
                raise ValueError(f"engine: 'compiled' is unavailable here: {reason}")
            _warn_unavailable(reason)
            return "torch", None
        return "compiled", form
    if engine == "compiled":
        raise ValueError(f"engine: 'compiled' does not apply: {why}")
    return "torch", None


def _arr(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


def _newton_constants():
    from . import _newton
    from .derivatives import linalg

    consts = np.array([_newton.ARMIJO, _newton.HALVINGS, _newton.QP_ROUNDS, _newton.MAX_DAMPING], dtype=np.float64)
    lc = np.array(list(linalg.LADDER) + [linalg.DAMPING_START, linalg.DAMPING_GROWTH, linalg.DAMPING_TRIES,
                                         linalg.SAFETY], dtype=np.float64)
    return consts, lc


def newton(form, xi: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, tol: float, max_iters: int,
           gauss_newton: bool):
    """The Newton solve of every problem of ``xi (B, T, d)`` (inside ``lo``, ``hi``) by the
    compiled kernels: a :class:`~torch_argmin._newton.NewtonOutput` in the dtype of ``xi``."""
    from . import _kernels as K
    from ._newton import NewtonOutput

    dt, dev = xi.dtype, xi.device
    shape = xi.shape[1:]
    consts, lc = _newton_constants()
    eps = float(torch.finfo(dt).eps)
    x, g, f, iters, status, rounds, damped = K.newton_batch(
        _arr(xi), _arr(lo.expand(shape)), _arr(hi.expand(shape)), *form.chain(), form.band, form.rho_s,
        form.a_way, form.a_rho, form.a_tgt, form.orient, form.p_way, form.p_rho, form.p_tgt,
        bool(gauss_newton), float(tol), int(max_iters), eps, consts, lc)
    t = lambda a, dtype=dt: torch.from_numpy(a).to(dtype=dtype, device=dev)
    return NewtonOutput(t(x), t(f), t(g), t(iters, torch.long), [STATUS_NAMES[s] for s in status.tolist()],
                        t(damped, torch.bool), t(rounds, torch.long))


__all__ = ["ENGINES", "resolve", "compiled_available", "newton"]
