"""Which engine runs a solve, and the compiled engine's side of the seam.

Two engines run the same algorithm: ``"torch"`` (the reference: any problem, any device,
autograd, batched tensor operations) and ``"compiled"`` (numba kernels of
:mod:`torch_argmin.kernels` for the library's own trajectory problems on CPU tensors: one
compiled call per solve, problem by problem). ``"auto"`` takes the compiled engine wherever it
applies: it is faster at every batch size measured (see docs/design.md).

The compiled engine applies where the problem gives a :class:`~torch_argmin.trajectory.KernelForm`
(``problem.kernel_form(p)``: a trajectory problem composed of the compiled term kinds, not a
subclass that redefines a cost member, on a robot with ``folded_chain``), the tensors are on the CPU, ``hessian`` is ``"auto"`` or
``"structured"`` and numba can be imported (a missing or broken numba falls back to the torch
engine with one warning naming the reason). It computes in float64; a float32 problem gets its
results in float32, with the float32 tolerances and round-off floors of the torch engine. A
batch of ``THREADED_FROM`` problems or more is split over ``THREADS`` threads (the kernels
release the GIL).
"""
from __future__ import annotations

import functools
import os
import typing
import warnings

import numpy as np
import torch

from . import modes
from . import protocols as P


@functools.lru_cache(maxsize=1)
def _numba_reason() -> str | None:
    """None where numba and the kernels import, else why not (once per process)."""
    if os.environ.get("TORCH_ARGMIN_NO_NUMBA"):
        return "TORCH_ARGMIN_NO_NUMBA is set"
    try:
        from . import kernels
        from .kernels import algorithm1, newton  # noqa: F401  (what needs numba)
    except Exception as exc:  # ImportError, or numba refusing this numpy
        return f"numba could not be imported ({type(exc).__name__}: {exc})"
    folder = cold_cache(kernels)
    if folder is not None:
        warnings.warn(f"torch_argmin: compiling the compiled engine's CPU kernels for this machine (the first use "
                      f"after an install or an update: under a minute on two cores, once; then cached in {folder})",
                      CompileWarning, stacklevel=4)
        from . import _compile

        _compile.compile_kernels()
    return None


class CompileWarning(UserWarning):
    """The compiled engine's kernels are being compiled (~30 s on two cores, once per machine and version)."""


def cold_cache(kernels) -> str | None:
    """numba's cache folder where one of the kernels a first call runs has no valid cached
    compilation there (so that the call compiles it), else None (also where numba's cache cannot be
    read: then nothing is announced)."""
    try:
        for name in kernels.ENTRY_KERNELS:
            cache = getattr(kernels, name)._cache._cache_file
            if not cache._load_index():  # missing, or stale (another source): compiled at the first call
                return str(cache._cache_path)
    except Exception:  # noqa: BLE001 - numba's private cache API: an announcement is not worth a failure
        return None
    return None


def compiled_available() -> bool:
    """Whether the compiled engine can run here (numba imports)."""
    return _numba_reason() is None


@functools.lru_cache(maxsize=1)
def _warn_unavailable(reason: str) -> None:
    warnings.warn(f"torch_argmin: the compiled engine is unavailable ({reason}); using the torch engine",
                  RuntimeWarning, stacklevel=4)


def _why_not(problem, like: torch.Tensor, hessian: str, offers: P.Offers) -> str | None:
    """Why the compiled engine does not apply to ``problem`` (None where it does)."""
    if like.device.type != "cpu":
        return f"the tensors are on {like.device} (the compiled engine runs on the CPU)"
    if hessian in ("dense", "matrix-free"):
        return f"hessian={hessian!r} asks for the torch engine's {'dense path' if hessian == 'dense' else 'Newton-CG'}"
    if not offers.kernel_form:
        return f"{type(problem).__name__} gives no kernel_form (only the library's trajectory problems do)"
    return None


def resolve(problem, p: torch.Tensor, engine: str, hessian: str = "auto", offers: P.Offers | None = None):
    """The engine that runs ``problem``: ``("compiled", form)`` or ``("torch", None)``
    (``offers``: the problem's :class:`~torch_argmin.protocols.Offers`, asked here when None).

    ``engine="compiled"`` raises a ValueError saying why where the compiled engine cannot run
    ``problem``; ``"auto"`` falls back to the torch engine (with one warning where numba is
    missing)."""
    if engine == "torch" or p.shape[0] == 0:  # (an empty batch: nothing to run, the torch engine's empty result)
        return "torch", None
    why = _why_not(problem, p, hessian, P.offers(problem) if offers is None else offers)
    form = None
    if why is None:
        form = problem.kernel_form(p)
        if form is None:
            why = (problem.why_not_compiled() if P.provides(problem, "why_not_compiled") else None) or (
                f"{type(problem).__name__} gives no compiled form")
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


KERNEL_EPS = float(np.finfo(np.float64).eps)  # the kernels compute in float64 whatever the inputs' dtype: their round-off
THREADED_FROM = 16  # problems from which a batch is split over threads
CHUNK = 8  # problems a thread takes at a time (the slow problems of a batch then even out)
THREADS = os.cpu_count() or 1  # threads for a batch (set torch_argmin.engine.THREADS = 1 for none)
_POOL: dict = {}


def _run_batch(kernel, b: int, batched: tuple, fixed: tuple, out) -> None:
    """``kernel(*batched, *fixed, out)`` over a batch of ``b`` problems: at once below
    ``THREADED_FROM`` problems (or with one thread), else in slices of ``CHUNK`` problems taken
    by ``THREADS`` threads as they come free (the kernels release the GIL). ``batched``: arrays and
    NamedTuples of arrays whose leading dimension is the batch, sliced with ``out`` (a NamedTuple)."""
    from .kernels.layout import rows

    threads = min(THREADS, -(-b // CHUNK))
    if b < THREADED_FROM or threads <= 1:
        kernel(*batched, *fixed, out)
        return
    from concurrent.futures import ThreadPoolExecutor

    pool = _POOL.get(threads)
    if pool is None:
        pool = _POOL[threads] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="torch_argmin")

    def part(lo: int, hi: int) -> None:
        kernel(*(rows(v, lo, hi) for v in batched), *fixed, rows(out, lo, hi))

    for f in [pool.submit(part, lo, min(lo + CHUNK, b)) for lo in range(0, b, CHUNK)]:
        f.result()


def arrays(t: torch.Tensor) -> np.ndarray:
    """A tensor as the kernels' contiguous float64 array (a copy where it is not one already)."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())





@functools.lru_cache(maxsize=1)
def constants():
    """The torch engine's constants as the kernels take them: ``(NewtonConstants, LadderConstants)``,
    each field the value of the upper-case name in :mod:`torch_argmin._newton` or
    :mod:`torch_argmin.derivatives.damping` (the numbers are typed there only)."""
    from . import _newton
    from .derivatives import damping
    from .kernels.layout import LadderConstants, NewtonConstants

    def read(cls, module):
        out = {}
        for name, kind in typing.get_type_hints(cls).items():  # float, int or np.ndarray
            v = getattr(module, name.upper())
            out[name] = (np.ascontiguousarray(np.ravel(np.asarray(v, dtype=np.float64))) if kind is np.ndarray
                         else kind(v))
        return cls(**out)

    return read(NewtonConstants, _newton), read(LadderConstants, damping)


def gauss_newton(problem, form, hessian: str = "auto", offers: P.Offers | None = None) -> bool:
    """Whether the Newton kernels may take the Gauss-Newton model's step for ``problem``
    (:func:`torch_argmin.derivatives.gauss_newton_available`): a property of its constants,
    derived once per weights (kept in ``form.derived``)."""
    gn = form.derived.get("gauss_newton")
    if gn is None:
        from . import derivatives as D

        gn = form.derived["gauss_newton"] = D.gauss_newton_available(problem, hessian, offers)
    return gn


def newton(form, xi: torch.Tensor, tol: float, max_iters: int, gauss_newton: bool, active_tol: float):
    """The Newton solve of every problem of ``xi (B, T, d)`` (inside the form's box) by the
    compiled kernels: a :class:`~torch_argmin._newton.NewtonOutput` in the dtype of ``xi``, the
    projected gradient's infinity norm ``(B,)`` and the active set ``(B, T, d)`` bool."""
    from ._newton import NewtonOutput
    from .kernels.layout import status_names

    dt, dev = xi.dtype, xi.device
    out = newton_arrays(form, arrays(xi), form.targets, tol, max_iters, gauss_newton, KERNEL_EPS, active_tol)
    t = lambda a, dtype=dt: torch.from_numpy(a).to(dtype=dtype, device=dev)  # noqa: E731
    res = NewtonOutput(t(out.x), t(out.f), t(out.g), t(out.iters, torch.long), status_names(out.status),
                       t(out.damped, torch.bool), t(out.rounds, torch.long))
    return res, t(out.pg), t(out.active, torch.bool)


def newton_arrays(form, x0: np.ndarray, targets, tol: float, max_iters: int, gauss_newton: bool, eps: float,
                  active_tol: float):
    """:func:`newton` on arrays: from ``x0 (B, T, d)`` float64 (inside the box) with the targets
    ``targets`` (a batch of :class:`~torch_argmin.kernels.layout.Targets`) in place of the form's;
    ``eps``: the round-off of the caller's dtype. Returns a
    :class:`~torch_argmin.kernels.layout.NewtonOut`."""
    from .kernels import newton as kernels
    from .kernels.layout import NewtonOut, NewtonRun

    nc, lc = constants()
    b, T, d = x0.shape
    out = NewtonOut.empty(b, T, d)
    run = NewtonRun(bool(gauss_newton), float(tol), int(max_iters), float(eps), float(active_tol))
    _run_batch(kernels.newton_batch, b, (x0, targets), (form.problem(), run, nc, lc), out)
    return out


def hessian_solve(form, xi: torch.Tensor, rhs: torch.Tensor, bounds: str, active_tol: float):
    """``H_FF^{-1} rhs_F`` (zero on the active variables) at the solutions ``xi (B, T, d)`` of
    the form's problems, ``rhs (B, n, K)``, by the compiled kernels (the torch engine's damping
    ladder where ``H_FF`` is not positive definite): the solutions ``(B, n, K)`` in the dtype
    of ``rhs``, the damping used and ok ``(B,)``."""
    from .kernels import newton as kernels

    x0 = arrays(xi)
    b = x0.shape[0]
    sol = np.ascontiguousarray(arrays(rhs))
    damping, ok = np.zeros(b), np.zeros(b, dtype=np.bool_)
    _, lc = constants()
    kernels.hessian_solve_batch(x0, form.targets, form.problem(), bounds == "ignore", float(active_tol), lc, sol,
                                damping, ok)
    t = lambda a, dtype=rhs.dtype: torch.from_numpy(a).to(dtype=dtype, device=rhs.device)  # noqa: E731
    return t(sol), t(damping), t(ok, torch.bool)


def vjp(form, xi: torch.Tensor, v: torch.Tensor, bounds: str, active_tol: float):
    """The implicit backward at the solutions ``xi (B, T, d)`` of the form's problems for the
    incoming gradient ``v (B, T, d)``, by the compiled kernels (:func:`.kernels.backward.vjp_batch`):
    a :class:`~torch_argmin.kernels.layout.VjpOut` of numpy arrays (``u = -H_FF^{-1} v_F``, the
    damping, ok, and the partials of ``<grad_x f, u>`` in the table's targets and weights)."""
    from .kernels import backward as kernels
    from .kernels.layout import VjpOut

    x0 = arrays(xi)
    b, T, d = x0.shape
    out = VjpOut.empty(b, T, d, form.table)
    _, lc = constants()
    _run_batch(kernels.vjp_batch, b, (x0, form.targets, arrays(v)), (form.problem(), bounds == "ignore",
                                                                     float(active_tol), lc), out)
    return out


def evaluation_seconds(form, xi: torch.Tensor, reps: int = 200) -> float:
    """Seconds of one compiled evaluation (cost, gradient, Hessian blocks) of the first problem
    at ``xi (B, T, d)``, timed inside compiled code (median of 5 runs of ``reps``)."""
    import statistics
    import time

    from .kernels import evaluate as kernels

    x = arrays(xi[0])
    args = (x, form.chain, form.table, type(form.targets)(*(a[0] for a in form.targets)))
    kernels.evaluate_repeat(1, *args)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        kernels.evaluate_repeat(reps, *args)
        times.append((time.perf_counter() - t0) / reps)
    return statistics.median(times)


class Prepared:
    """A batch of the form's problems prepared once for many compiled calls at changing ``p``
    (the steps of a re-planning stream): the targets split into the part the problem fixes and
    the part linear in ``p`` (``form.maps``), so that a call at a new ``p (B, m)`` costs small
    products instead of a new form. ``p``: the parameter the form was built at."""

    def __init__(self, problem, form, p: torch.Tensor):
        from .kernels.layout import Targets

        self.form = form
        self.maps = form.maps
        pn = arrays(p)
        self.base = Targets(*(np.ascontiguousarray(t - np.einsum("rwm,bm->brw", mp, pn))
                              for t, mp in zip(form.targets, form.maps)))

    def targets(self, p: np.ndarray):
        """The form's targets (a batch of :class:`~torch_argmin.kernels.layout.Targets`) at ``p (B, m)``."""
        return type(self.base)(*(b + np.einsum("rwm,bm->brw", mp, p) for b, mp in zip(self.base, self.maps)))

    def algorithm1(self, x0: np.ndarray, p_prior: np.ndarray, p_target: np.ndarray, eta: np.ndarray,
                   max_iters: int, tol: float, select: str, bounds: str, linear_solver: str):
        """Algorithm 1 on arrays from ``x0 (B, T, d)`` float64 (inside the box), the step scales
        ``eta`` in the order they are tried (largest first for ``"max-eta"``). Returns a
        :class:`~torch_argmin.kernels.layout.AdaptOut` (stop codes: ``modes.STOP_REASONS``'
        order, :class:`~torch_argmin.kernels.layout.Stop`)."""
        from .derivatives import ACTIVE_TOL
        from .kernels import algorithm1 as kernels
        from .kernels.layout import AdaptOut, AdaptRun

        _, lc = constants()
        b, T, d = x0.shape
        out = AdaptOut.empty(b, T, d, p_target.shape[1], int(max_iters))
        run = AdaptRun(np.ascontiguousarray(eta, dtype=np.float64), int(max_iters), float(tol),
                       select == "min-cost", bounds == "ignore", linear_solver == "lu", float(ACTIVE_TOL))
        _run_batch(kernels.adapt_batch, b, (x0, p_prior, p_target, self.base), (self.maps, self.form.problem(), run, lc),
                   out)
        return out


def eta_order(eta: np.ndarray, select: str) -> np.ndarray:
    """The step scales in the order Algorithm 1's kernel tries them (largest first for ``"max-eta"``)."""
    return np.ascontiguousarray(eta[np.argsort(-eta, kind="stable")] if select == "max-eta" else eta)


def algorithm1(problem, form, xi_prior: torch.Tensor, p_prior: torch.Tensor, p_target: torch.Tensor,
               eta: torch.Tensor, max_iters: int, tol: float, select: str, bounds: str, linear_solver: str) -> dict:
    """Algorithm 1 of every problem of ``xi_prior (B, T, d)`` (clipped into the box here) from
    ``p_prior`` to ``p_target (B, m)`` by the compiled kernels: the fields of ``adapt``'s state
    (xi, p, f, eta_hist, cost_hist, iters, damped, clipped, reason, candidates) in the dtype of
    ``xi_prior``."""
    from .kernels.layout import stop_names

    dt, dev = xi_prior.dtype, xi_prior.device
    prep = Prepared(problem, form, p_target)
    x0 = np.minimum(np.maximum(arrays(xi_prior), form.lower), form.upper)
    clipped = torch.from_numpy((x0 != arrays(xi_prior)).reshape(x0.shape[0], -1).any(1)).to(dev)
    out = prep.algorithm1(x0, arrays(p_prior), arrays(p_target), eta_order(arrays(eta), select), max_iters, tol,
                          select, bounds, linear_solver)
    t = lambda a, dtype=dt: torch.from_numpy(a).to(dtype=dtype, device=dev)  # noqa: E731
    return dict(xi=t(out.x), p=t(out.p), f=t(out.f), eta_hist=t(out.eta_hist), cost_hist=t(out.cost_hist),
                iters=t(out.iters, torch.long), damped=t(out.damped, torch.bool), clipped=clipped,
                reason=stop_names(out.codes), candidates=int(out.scored.sum()))


__all__ = ["Prepared", "algorithm1", "eta_order", "hessian_solve", "resolve", "compiled_available", "newton",
           "newton_arrays"]
