"""Re-planning: keep a batch of trajectories optimal while their task parameter moves.

A robot that re-plans at control rate adapts its current trajectory to each new task parameter,
one update after another. :class:`Replanner` keeps the state such a loop needs (the trajectory,
the parameter it was adapted to, the update count) and makes the choices that are easy to get
wrong by hand:

- the prior parameter of each adaptation is the previous update's target (the parameter the
  current trajectory was adapted to), not the parameter it reaches;
- the faithful algorithm's drift is held in check by a corrector: every ``correct_every``
  updates, one projected Newton step on the current target follows the adaptation;
- each update's time, status, cost and iterations are recorded (:class:`ReplanStep`).

``method``: ``"solve"`` (a warm Newton re-solve from the previous trajectory, to the solver's
tolerance), or an adaptation variant of :data:`torch_argmin.adapt.VARIANTS` (``"exact"``, the
predictor-corrector exact adaptation; ``"paper"``, the authors' Algorithm 1; ...). The README's
"Re-planning" section gives the measured latencies and drifts.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

import numpy as np

from . import _checks, _repr, modes
from . import engine as _engine
from . import protocols as P
from .adapt import PAPER_ETAS, POLISH_CAP, VARIANTS, adapt, options
from .layer import implicit_grad
from .solve import default_tol, solve

METHODS = ("solve", *VARIANTS)
EXACT_METHODS = ("solve", "exact")  # methods whose every update converges: no drift to correct
CORRECT_EVERY = 10  # the faithful variants' default: a corrector step every 10 updates


@dataclass
class ReplanStep:
    """One update of a :class:`Replanner` over its B problems.

    xi (B, T, d): the new trajectories; p (B, m): the target; cost (B,): ``f(xi, p)``; status: B
    strings (the adaptation's stop reason, ``converged`` where its corrector or a re-solve
    converged, or the re-solve's status); ok (B,) bool: the update gave a usable trajectory
    (converged for the exact methods; no non-finite value or singular system for the others);
    iterations (B,): Algorithm 1's steps plus Newton steps; corrected: this update ran the drift
    corrector; seconds: wall time of the update; index: the update's number, from 1.
    """

    xi: torch.Tensor
    p: torch.Tensor
    cost: torch.Tensor
    status: list
    ok: torch.Tensor
    iterations: torch.Tensor
    corrected: bool
    seconds: float
    index: int

    def __repr__(self) -> str:
        return _repr.line("ReplanStep", index=self.index, B=self.xi.shape[0], status=_repr.counts(self.status),
                          ok=f"{int(self.ok.sum())}/{self.ok.numel()}", corrected=self.corrected,
                          seconds=f"{self.seconds:.3g}")


class Replanner:
    """Adapt ``xi (B, T, d)``, a solution of ``problem`` at ``p (B, m)``, to each new ``p`` given to
    :meth:`update`.

    ``method``: one of :data:`METHODS` (default ``"exact"``: every update converged to the
    solver's tolerance). ``correct_every``: for the non-exact variants, a corrector Newton step every
    that many updates (``CORRECT_EVERY`` when None; 0 for none, the paper's open loop).
    ``tol``: the projected-gradient tolerance of the exact methods and of the corrector (the
    solver's default when None). ``engine``: as for :func:`torch_argmin.adapt`. ``options``: further
    options of :func:`torch_argmin.adapt` for an adaptation variant (they override the variant's).

    Construction checks everything once (it runs one update to ``p`` itself, which also loads the
    compiled kernels); an update then checks only ``p_new``. On the compiled engine the state stays
    in the kernels' float64 arrays between updates (no new form, no conversions): an update costs
    its kernel calls and ~0.1 ms.
    """

    def __init__(self, problem, xi: torch.Tensor, p: torch.Tensor, method: str = "exact",
                 correct_every: int | None = None, tol: float | None = None, engine: str = "auto", **options):
        _checks.choice("method", method, METHODS)
        if correct_every is not None:
            _checks.count("correct_every", correct_every)
            if correct_every and method in EXACT_METHODS:
                raise ValueError(f"correct_every: expected None or 0 with method={method!r} (its updates "
                                 f"converge; there is no drift to correct)")
        if options and method == "solve":
            raise ValueError(f"options: method='solve' takes none, got {sorted(options)}")
        unknown = sorted(set(options) - STREAM_OPTIONS)
        if unknown:
            raise ValueError(f"{unknown[0]}: not an option of a Replanner's adaptation (expected some of "
                             f"{sorted(STREAM_OPTIONS)})")
        _checks.contract(problem, xi, p, ("xi", "p"), achieved=method != "solve")  # named as the caller named them
        self.problem, self.method, self.engine, self.options = problem, method, engine, dict(options)
        self.correct_every = (0 if method in EXACT_METHODS else CORRECT_EVERY) if correct_every is None \
            else correct_every
        # one update to p itself: every check of adapt / solve (xi, p, the problem, the options), once
        first = self._torch_update(xi, p, p, corrected=False, tol=tol)
        self.tol = default_tol(xi.dtype) if tol is None else tol
        self._xi, self._p = xi.detach().clone(), p.detach().clone()
        self._stream = None
        if first[-1] == "compiled":
            self._stream = _CompiledStream(self, xi, p)
        self.updates = 0
        self.last: ReplanStep | None = None

    @property
    def xi(self) -> torch.Tensor:
        """The current trajectories ``(B, T, d)``."""
        return self._stream.xi() if self._stream is not None else self._xi

    @property
    def p(self) -> torch.Tensor:
        """The parameter ``(B, m)`` the current trajectories were adapted to."""
        return self._p

    def update(self, p_new: torch.Tensor) -> torch.Tensor:
        """Adapt the current trajectories to ``p_new (B, m)``; returns the new ``xi (B, T, d)``
        (its gradient flows to ``p_new`` and the problem's tensors by :func:`implicit_grad` where
        they require grad). The record of the update is :attr:`last`."""
        _checks.tensor("p_new", p_new, ndim=2, dtype=self._p.dtype, device=self._p.device)
        if p_new.shape != self._p.shape:
            raise ValueError(f"p_new: expected shape {tuple(self._p.shape)} (that of p), got {tuple(p_new.shape)}")
        t0 = time.perf_counter()
        target = p_new.detach()
        corrected = bool(self.correct_every) and (self.updates + 1) % self.correct_every == 0
        if self._stream is not None:
            xi, cost, status, iters = self._stream.update(target, corrected)
        else:
            xi, cost, status, iters, _ = self._torch_update(self._xi, self._p, target, corrected, self.tol)
            self._xi = xi
        ok = torch.tensor([s not in ("nonfinite", "singular") for s in status], device=xi.device)
        if self.method in EXACT_METHODS:
            ok = ok & torch.tensor([s == "converged" for s in status], device=xi.device)
        self._p = target.clone()
        self.updates += 1
        self.last = ReplanStep(xi, self._p, cost, status, ok, iters, corrected, time.perf_counter() - t0, self.updates)
        wants_grad = p_new.requires_grad or bool(P.grad_tensors(self.problem, warn=False))
        return implicit_grad(self.problem, xi, p_new, engine=self.engine) if wants_grad else xi

    def _torch_update(self, xi, p_prior, target, corrected, tol):
        """One update by :func:`solve` / :func:`adapt`: (xi, cost, status, iterations, engine)."""
        if self.method == "solve":
            res = solve(self.problem, target, xi, tol=tol, engine=self.engine)
            return res.xi, res.cost, res.status, res.iterations, res.info.get("engine", "torch")
        opts = dict(self.options)
        if corrected:
            opts["polish"] = 1
        if (corrected or self.method == "exact") and tol is not None:
            opts["polish_tol"] = tol
        res = adapt(self.problem, xi, p_prior, target, variant=self.method, engine=self.engine, **opts)
        iters = res.iterations + (res.polish.iterations if res.polish is not None else 0)
        return res.xi, res.cost, list(res.stop_reason), iters, res.info["engine"]


STREAM_OPTIONS = {"etas", "max_iters", "select", "bounds", "polish", "tol", "linear_solver", "polish_tol",
                  "polish_cap"}


class _CompiledStream:
    """A Replanner's state on the compiled engine: the trajectories as the kernels' float64 arrays,
    the problem prepared once (:class:`torch_argmin.engine.Prepared`), the variant's options
    resolved once. Each update is the kernel calls of :func:`torch_argmin.adapt` (Algorithm 1,
    then the polishing Newton steps, each problem keeping the lower cost) or of the Newton
    re-solve, with the same options, statuses and results."""

    def __init__(self, rp: Replanner, xi: torch.Tensor, p: torch.Tensor):
        from . import derivatives as D

        self.method, self.dtype, self.device = rp.method, xi.dtype, xi.device
        _, form = _engine.resolve(rp.problem, p, "compiled")
        self.prep = _engine.Prepared(rp.problem, form, p)
        self.form, self.tol = form, rp.tol
        self.gn = _engine.gauss_newton(rp.problem, form)
        self.eps, self.active_tol = float(torch.finfo(xi.dtype).eps), D.ACTIVE_TOL
        self.x = np.minimum(np.maximum(_engine.arrays(xi), form.lower), form.upper)
        self.p = _engine.arrays(p)
        if rp.method != "solve":
            o = dict(rp.options)
            self.opts = options(rp.method, **{k: o.pop(k, None) for k in ("max_iters", "select", "bounds", "polish",
                                                                         "linear_solver")})
            self.eta = _engine.eta_order(np.asarray(o.pop("etas", PAPER_ETAS), dtype=np.float64),
                                         self.opts["select"])
            self.reach_tol = o.pop("tol", 1e-6)
            self.polish_tol = o.pop("polish_tol", None) or rp.tol
            self.polish_cap = o.pop("polish_cap", None) or POLISH_CAP

    def xi(self) -> torch.Tensor:
        return torch.from_numpy(self.x.copy()).to(self.dtype)

    def _newton(self, x, pt, tol, max_iters):
        a_tgt, p_tgt = self.prep.targets(pt)
        return _engine.newton_arrays(self.form, x, a_tgt, p_tgt, tol, max_iters, self.gn, self.eps, self.active_tol)

    def update(self, target: torch.Tensor, corrected: bool):
        pt = _engine.arrays(target)
        if self.method == "solve":
            x, _, f, iters, codes = self._newton(self.x, pt, self.tol, 100)[:5]
            status = [_engine.STATUS_NAMES[c] for c in codes.tolist()]
        else:
            o = self.opts
            x, _, f, iters, codes = self.prep.algorithm1(self.x, self.p, pt, self.eta, o["max_iters"], self.reach_tol,
                                                         o["select"], o["bounds"], o["linear_solver"])[:5]
            status = [modes.STOP_REASONS[c] for c in codes.tolist()]
            polish = 1 if corrected else o["polish"]
            if polish:
                steps = self.polish_cap if polish == "converge" else polish
                xn, _, fn, itn, cn = self._newton(x, pt, self.polish_tol, steps)[:5]
                better = fn <= f  # each problem keeps the lower cost (as adapt's polishing does)
                x, f, iters = np.where(better[:, None, None], xn, x), np.where(better, fn, f), iters + itn
                status = ["converged" if _engine.STATUS_NAMES[c] == "converged" else s
                          for s, c in zip(status, cn.tolist())]
        self.x, self.p = x, pt
        t = lambda a, dtype=self.dtype: torch.from_numpy(a).to(dtype=dtype, device=self.device)
        return t(x.copy()), t(f), status, t(iters, torch.long)
