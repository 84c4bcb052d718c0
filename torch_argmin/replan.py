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
import warnings
from collections import deque
from dataclasses import dataclass, field

import torch

import numpy as np

from . import _checks, _repr
from . import engine as _engine
from . import protocols as P
from .kernels.layout import Status, status_names, stop_names
from .adapt import PAPER_ETAS, POLISH_CAP, VARIANTS, adapt, options
from .layer import implicit_grad
from .solve import default_tol, solve

METHODS = ("solve", "rti", *VARIANTS)
EXACT_METHODS = ("solve", "exact")  # methods whose every update converges: no drift to correct
DEADLINE_METHODS = ("solve", "rti", "exact")  # methods whose Newton steps a deadline can cut
CORRECT_EVERY = 10  # the faithful variants' default: a corrector step every 10 updates
SOLVE_MAX_ITERS = 100  # a re-solve's Newton iterations an update, unless max_iters says otherwise
REACH_TOL = 0.05  # a task residual above this (metres, or radians for joint targets): out of reach
DRIFT_TOL = 1.0  # the faithful variants: a projected gradient above this runs the corrector at once (on a
# final-position stream of 5 mm steps the faithful updates leave 0.003-0.03 for cost gaps of 2e-7 to 9e-6)
HISTORY = 1000  # the updates rp.history keeps
PRIOR_TOL = 1.0  # a prior whose projected gradient is above this is not a solution: a warning


@dataclass
class ReplanStep:
    """One update of a :class:`Replanner` over its B problems.

    xi (B, T, d): the new trajectories; p (B, m): the target; cost (B,): ``f(xi, p)``; status: B
    strings (the adaptation's stop reason, ``converged`` where its corrector or a re-solve
    converged, the re-solve's status, or ``deadline`` where the update's time ran out first: the
    best iterate so far); ok (B,) bool: the update gave a usable trajectory (for the exact methods
    converged or cut by the deadline; for the others no non-finite value or singular system);
    iterations (B,): Algorithm 1's steps plus Newton steps; corrected: this update ran the drift
    corrector (on schedule, or because the projected gradient said the adaptation drifted);
    seconds: wall time of the update; index: the update's number, from 1.

    Quality, per problem: ``projected_gradient (B,)``, the infinity norm of ``xi - clip(xi -
    grad f)`` (0 at an optimum of ``p``); ``residual (B,)``, the task residual: the distance between
    what the trajectory achieves and what ``p`` asks (``problem.achieved``; metres for positions,
    radians for joint targets; the columns no trajectory achieves, obstacle centres, left out), computed on
    first access; ``out_of_reach (B,)`` bool: ``residual > reach_tol`` (the :class:`Replanner`'s).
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
    projected_gradient: torch.Tensor
    reach_tol: float = REACH_TOL
    problem: object = field(default=None, repr=False)
    _residual: torch.Tensor | None = field(default=None, repr=False)

    @property
    def residual(self) -> torch.Tensor:
        if self._residual is None:
            self._residual = residual(self.problem, self.xi, self.p)
        return self._residual

    @property
    def out_of_reach(self) -> torch.Tensor:
        return self.residual > self.reach_tol

    def __repr__(self) -> str:
        return _repr.line("ReplanStep", index=self.index, B=self.xi.shape[0], status=_repr.counts(self.status),
                          ok=f"{int(self.ok.sum())}/{self.ok.numel()}", corrected=self.corrected,
                          seconds=f"{self.seconds:.3g}",
                          projected_gradient=f"{float(self.projected_gradient.max()):.2g}")


def residual(problem, xi: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The task residual ``(B,)``: ``|achieved(xi) - p|`` over the columns a trajectory achieves."""
    with torch.no_grad():
        gap = problem.achieved(xi.detach()) - p.detach()
        mask = getattr(problem, "continuation", None)
        if isinstance(mask, torch.Tensor):
            gap = gap[:, ~mask.to(gap.device)]
        return torch.linalg.vector_norm(gap, dim=1)


class Replanner:
    """Adapt ``xi (B, T, d)``, a solution of ``problem`` at ``p (B, m)``, to each new ``p`` given to
    :meth:`update`.

    ``method``: one of :data:`METHODS` (default ``"exact"``: every update converged to the
    solver's tolerance); ``"rti"``: the real-time iteration of nonlinear MPC, one projected Newton
    iteration (box-QP step and line search) per update from the previous trajectory at the new
    ``p``, whose trajectory converges along the stream (for control loops that need a fixed, small
    cost an update; see the README's re-planning section). ``max_iters``: the Newton iterations of
    an update for ``"solve"`` (default 100) and of ``"exact"``'s corrector (after its predictor step;
    default ``POLISH_CAP``), Algorithm 1's steps for the other variants. ``deadline``: seconds an
    update may take (``"solve"``, ``"rti"``, ``"exact"``): the Newton steps run one iteration at a
    time and stop where the next, taking as long as the last, would end past it (at least one
    runs); the update returns the best iterate so far, status ``deadline`` (a run cut into single
    iterations: its iterates may differ from an uncut run's).
    ``correct_every``: for the non-exact variants, a corrector Newton step every that many updates
    (``CORRECT_EVERY`` when None; 0 for none, the paper's open loop); ``drift_tol``: and at once
    where an adaptation's projected gradient is above it (``DRIFT_TOL`` when None; ``inf``: the
    schedule only). ``tol``: the projected-gradient tolerance of the exact methods and of the
    corrector (the solver's default when None). ``reach_tol``: the task residual above which a step
    says ``out_of_reach``. ``engine``: as for :func:`torch_argmin.adapt` (:attr:`engine` is the one
    that runs). ``history``: how many updates :attr:`history` keeps. ``options``: further options of
    :func:`torch_argmin.adapt` for an adaptation variant (they override the variant's).

    Construction checks everything once (it runs one update to ``p`` itself, which also loads the
    compiled kernels); an update then checks only ``p_new``. On the compiled engine the state stays
    in the kernels' float64 arrays between updates (no new form, no conversions). The tensors an
    update returns and the Replanner shows are copies: changing them changes nothing inside.
    """

    def __init__(self, problem, xi: torch.Tensor, p: torch.Tensor, method: str = "exact",
                 correct_every: int | None = None, tol: float | None = None, engine: str = "auto",
                 max_iters: int | None = None, deadline: float | None = None, reach_tol: float = REACH_TOL,
                 drift_tol: float | None = None, history: int = HISTORY, **options):
        _checks.choice("method", method, METHODS)
        if correct_every is not None:
            _checks.count("correct_every", correct_every)
            if correct_every and method in EXACT_METHODS + ("rti",):
                raise ValueError(f"correct_every: expected None or 0 with method={method!r} (its updates "
                                 f"converge; there is no drift to correct)")
        if options and method in ("solve", "rti"):
            raise ValueError(f"{sorted(options)[0]}: method={method!r} takes no adaptation options (it takes "
                             f"max_iters, deadline, tol, engine)")
        unknown = sorted(set(options) - STREAM_OPTIONS)
        if unknown:
            raise ValueError(f"{unknown[0]}: not an option of a Replanner's adaptation (expected some of "
                             f"{sorted(STREAM_OPTIONS)})")
        if max_iters is not None:
            _checks.count("max_iters", max_iters, minimum=1)
            if method == "rti" and max_iters != 1:
                raise ValueError(f"max_iters: method='rti' takes one Newton iteration an update, got {max_iters}")
            if method not in DEADLINE_METHODS and "max_iters" in options:
                raise ValueError("max_iters: given twice (as the Replanner's max_iters and in its options)")
        if deadline is not None:
            if isinstance(deadline, bool) or not isinstance(deadline, (int, float)) or not (0 < deadline < float("inf")):
                raise ValueError(f"deadline: expected a positive number of seconds, got {deadline!r}")
            if method not in DEADLINE_METHODS:
                raise ValueError(f"deadline: expected one of the methods {list(DEADLINE_METHODS)} (whose Newton "
                                 f"steps it can cut), got method={method!r}")
        for name, value in (("reach_tol", reach_tol), ("drift_tol", drift_tol)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
                raise ValueError(f"{name}: expected a number > 0, got {value!r}")
        _checks.count("history", history, minimum=1)
        _checks.contract(problem, xi, p, ("xi", "p"), achieved=True)  # named as the caller named them
        if method not in DEADLINE_METHODS and max_iters is not None:
            options["max_iters"] = max_iters
        self._problem, self.method, self.options = problem, method, dict(options)
        self.max_iters, self.deadline, self.reach_tol = max_iters, deadline, float(reach_tol)
        self.drift_tol = DRIFT_TOL if drift_tol is None else float(drift_tol)
        self.correct_every = (0 if method in EXACT_METHODS + ("rti",) else CORRECT_EVERY) if correct_every is None \
            else correct_every
        self.tol = default_tol(xi.dtype) if tol is None else tol
        self._engine = engine
        prior_pg = solve(problem, p, xi, max_iters=0, engine=engine).projected_gradient  # how optimal the prior is
        # one update to p itself: every check of adapt / solve (xi, p, the problem, the options), once
        first = self._torch_update(xi, p, p, corrected=False, t_end=None)
        self._engine = first[-1]  # the engine that runs, from here on
        self._xi, self._p = xi.detach().clone(), p.detach().clone()
        self._stream = None
        if self._engine == "compiled":
            self._stream = _CompiledStream(self, xi, p)
        self.updates = 0
        self.history: deque = deque(maxlen=history)
        if bool((prior_pg > PRIOR_TOL).any()):
            warnings.warn(f"Replanner: the prior is not a solution of the problem at p (projected gradient up to "
                          f"{float(prior_pg.max()):.3g}): its updates adapt from a point that is not optimal; solve it "
                          "first", RuntimeWarning, stacklevel=2)

    @property
    def problem(self):
        """The problem the stream adapts (read-only: build a new Replanner for another)."""
        return self._problem

    @property
    def engine(self) -> str:
        """The engine the updates run on: ``"compiled"`` or ``"torch"``."""
        return self._engine

    @property
    def last(self) -> ReplanStep | None:
        """The last update's record (None before the first update)."""
        return self.history[-1] if self.history else None

    @property
    def xi(self) -> torch.Tensor:
        """The current trajectories ``(B, T, d)`` (a copy)."""
        return self._stream.xi() if self._stream is not None else self._xi.clone()

    @property
    def p(self) -> torch.Tensor:
        """The parameter ``(B, m)`` the current trajectories were adapted to (a copy)."""
        return self._p.clone()

    def __repr__(self) -> str:
        return (f"Replanner(method={self.method!r}, engine={self.engine!r}, B={self._p.shape[0]}, "
                f"problem={type(self._problem).__name__}, updates={self.updates}"
                + (f", max_iters={self.max_iters}" if self.max_iters is not None else "")
                + (f", deadline={self.deadline:g}" if self.deadline is not None else "") + ")")

    def stats(self) -> dict:
        """Over :attr:`history`: the updates counted, latency ``median`` / ``p99`` / ``max`` (seconds),
        the worst ``projected_gradient`` and task ``residual``, and the statuses' counts."""
        if not self.history:
            return {"updates": 0}
        secs = np.array([s.seconds for s in self.history])
        status: dict = {}
        for s in self.history:
            for name in s.status:
                status[name] = status.get(name, 0) + 1
        return {"updates": len(secs), "median": float(np.median(secs)), "p99": float(np.quantile(secs, 0.99)),
                "max": float(secs.max()),
                "projected_gradient": float(torch.cat([s.projected_gradient for s in self.history]).max()),
                "residual": float(torch.cat([s.residual for s in self.history]).max()), "status": status}

    def update(self, p_new: torch.Tensor) -> torch.Tensor:
        """Adapt the current trajectories to ``p_new (B, m)``; returns the new ``xi (B, T, d)``
        (its gradient flows to ``p_new`` and the problem's tensors by :func:`implicit_grad` where
        they require grad). The record of the update is :attr:`last` (and :attr:`history`)."""
        _checks.tensor("p_new", p_new, ndim=2, dtype=self._p.dtype, device=self._p.device)
        if p_new.shape != self._p.shape:
            raise ValueError(f"p_new: expected shape {tuple(self._p.shape)} (that of p), got {tuple(p_new.shape)}")
        t0 = time.perf_counter()
        t_end = None if self.deadline is None else t0 + self.deadline
        target = p_new.detach()
        corrected = bool(self.correct_every) and (self.updates + 1) % self.correct_every == 0
        key = _state_key(self._problem) if self._stream is not None else None
        if self._stream is not None and self._stream.key != key:
            # the problem changed since the stream was prepared (a weight, a bound, a target): prepare again
            self._stream = _CompiledStream(self, self._stream.xi(), self._p)
        elif self._stream is not None and self._unchanged(target) and not corrected:
            return self._again(p_new, t0)
        if self._stream is not None:
            xi, cost, status, iters, corrected, pg = self._stream.update(target, corrected, t_end)
        else:
            xi, cost, status, iters, corrected, pg, _ = self._torch_update(self._xi, self._p, target, corrected,
                                                                             t_end)
            self._xi = xi.clone()
        ok = torch.tensor([s not in ("nonfinite", "singular") for s in status], device=xi.device)
        if self.method in EXACT_METHODS + ("rti",):
            ok = ok & torch.tensor([s in ("converged", "deadline") or self.method == "rti" for s in status],
                                   device=xi.device)
        self._p = target.clone()
        self.updates += 1
        self.history.append(ReplanStep(xi.clone(), self._p.clone(), cost, status, ok, iters, corrected,
                                       time.perf_counter() - t0, self.updates, pg, self.reach_tol, self._problem))
        wants_grad = p_new.requires_grad or bool(P.grad_tensors(self._problem, warn=False))
        return implicit_grad(self._problem, xi, p_new, engine=self._engine) if wants_grad else xi

    def _unchanged(self, target: torch.Tensor) -> bool:
        """Whether an update to ``target`` has nothing to do: the same ``p`` as the last update's, every
        problem converged there (and the problem unchanged: the caller checked)."""
        last = self.last
        return (last is not None and all(s == "converged" for s in last.status) and torch.equal(target, self._p))

    def _again(self, p_new: torch.Tensor, t0: float) -> torch.Tensor:
        """The update at an unchanged ``p`` from a converged state: the same trajectories, no
        iteration (what a solve from there would give), recorded as an update."""
        last = self.last
        xi = last.xi.clone()
        self.updates += 1
        self.history.append(ReplanStep(xi.clone(), last.p.clone(), last.cost.clone(), list(last.status), last.ok.clone(),
                                       torch.zeros_like(last.iterations), False, time.perf_counter() - t0,
                                       self.updates, last.projected_gradient.clone(), self.reach_tol, self._problem,
                                       last._residual))
        wants_grad = p_new.requires_grad or bool(P.grad_tensors(self._problem, warn=False))
        return implicit_grad(self._problem, xi, p_new, engine=self._engine) if wants_grad else xi

    def _solve(self, xi, target, max_iters, t_end, tol=None):
        """Newton from ``xi`` at ``target`` on the torch engine, cut at ``t_end`` where given:
        (xi, cost, status, iterations, projected gradient)."""
        tol = self.tol if tol is None else tol
        if t_end is None:
            res = solve(self._problem, target, xi, tol=tol, max_iters=max_iters, engine=self._engine)
            return res.xi, res.cost, list(res.status), res.iterations, res.projected_gradient, res
        def one(x):
            res = solve(self._problem, target, x, tol=tol, max_iters=1, engine=self._engine)
            return res.xi, res.iterations, list(res.status), res

        xi, iters, status, res = _until_deadline(one, xi, max_iters, t_end)
        return xi, res.cost, status, iters, res.projected_gradient, res

    def _torch_update(self, xi, p_prior, target, corrected, t_end):
        """One update by :func:`solve` / :func:`adapt` on the torch engine (or the construction's
        first, on any): (xi, cost, status, iterations, corrected, projected gradient, engine)."""
        if self.method in ("solve", "rti"):
            cap = 1 if self.method == "rti" else (self.max_iters or SOLVE_MAX_ITERS)
            xi, cost, status, iters, pg, res = self._solve(xi, target, cap, t_end)
            return xi, cost, status, iters, False, pg, res.info.get("engine", "torch")
        opts = dict(self.options)
        cut = self.method == "exact" and (t_end is not None)
        if self.method == "exact":
            if self.max_iters is not None:
                opts["polish_cap"] = self.max_iters
            if cut:
                opts["polish"] = 0  # the corrector's Newton steps below, cut at the deadline
        if corrected:
            opts["polish"] = 1
        if (corrected or self.method == "exact") and not cut:
            opts.setdefault("polish_tol", self.tol)  # (a polish_tol given in the options wins, as on the compiled engine)
        res = adapt(self._problem, xi, p_prior, target, variant=self.method, engine=self._engine, **opts)
        xi, cost, status, engine = res.xi, res.cost, list(res.stop_reason), res.info["engine"]
        iters = res.iterations + (res.polish.iterations if res.polish is not None else 0)
        if cut:
            xi, cost, status, more, pg, _ = self._solve(xi, target, self.max_iters or POLISH_CAP, t_end)
            return xi, cost, status, iters + more, corrected, pg, engine
        pg = solve(self._problem, target, xi, max_iters=0, engine=self._engine).projected_gradient
        if self.method != "exact" and not corrected and bool((pg > self.drift_tol).any()):
            xi, cost, status, more, pg, _ = self._solve(xi, target, 1, None)  # it drifted: correct it now
            status = ["converged" if s == "converged" else r for s, r in zip(status, list(res.stop_reason))]
            return xi, cost, status, iters + more, True, pg, engine
        return xi, cost, status, iters, corrected, pg, engine


def _until_deadline(one, x, max_iters: int, t_end: float):
    """Newton one iteration at a time, ``one(x) -> (x, iterations, status names, extra)``, until every
    problem stopped or the next iteration, as long as the last, would end past ``t_end`` (the still
    running problems then say ``deadline``); at least one runs. Returns (x, iterations summed,
    status names, the last call's extra)."""
    iters = 0
    for _ in range(max_iters):
        t0 = time.perf_counter()
        x, n, status, extra = one(x)
        iters = iters + n
        if all(s != "max_iters" for s in status):
            break
        now = time.perf_counter()
        if now + (now - t0) > t_end:
            status = ["deadline" if s == "max_iters" else s for s in status]
            break
    return x, iters, status, extra


def _state_key(problem) -> tuple | None:
    """What a compiled stream was prepared from, by value (the problem's constants and constant
    targets), so that a change to the problem is seen; None for a problem without ``static_key``."""
    if not P.provides(problem, "static_key"):
        return None
    return problem.static_key(targets=True)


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
        self.max_iters, self.drift_tol = rp.max_iters, rp.drift_tol
        self.key = _state_key(rp.problem)
        _, form = _engine.resolve(rp.problem, p, "compiled")
        self.prep = _engine.Prepared(rp.problem, form, p)
        self.form, self.tol = form, rp.tol
        self.gn = _engine.gauss_newton(rp.problem, form)
        self.eps, self.active_tol = _engine.KERNEL_EPS, D.ACTIVE_TOL  # (the kernels' float64 round-off)
        self.x = np.minimum(np.maximum(_engine.arrays(xi), form.lower), form.upper)
        self.p = _engine.arrays(p)
        if rp.method not in ("solve", "rti"):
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
        return _engine.newton_arrays(self.form, x, self.prep.targets(pt), tol, max_iters, self.gn, self.eps,
                                     self.active_tol)

    def _newton_cut(self, x, pt, tol, max_iters, t_end):
        """Newton from ``x`` at ``pt``, cut into single iterations checked against ``t_end`` where
        given: (x, cost, iterations, status names, projected gradient)."""
        if t_end is None:
            out = self._newton(x, pt, tol, max_iters)
            return out.x, out.f, out.iters, status_names(out.status), out.pg

        def one(x0):
            out = self._newton(x0, pt, tol, 1)
            return out.x, out.iters, status_names(out.status), out

        x, iters, status, out = _until_deadline(one, x, max_iters, t_end)
        return x, out.f, iters, status, out.pg

    def update(self, target: torch.Tensor, corrected: bool, t_end=None):
        pt = _engine.arrays(target)
        if self.method in ("solve", "rti"):
            cap = 1 if self.method == "rti" else (self.max_iters or SOLVE_MAX_ITERS)
            x, f, iters, status, pg = self._newton_cut(self.x, pt, self.tol, cap, t_end)
        else:
            o = self.opts
            res = self.prep.algorithm1(self.x, self.p, pt, self.eta, o["max_iters"], self.reach_tol, o["select"],
                                       o["bounds"], o["linear_solver"])
            x, f, iters, status = res.x, res.f, res.iters, stop_names(res.codes)
            cut = self.method == "exact" and t_end is not None
            polish = 1 if corrected else (0 if cut else o["polish"])
            if self.method == "exact" and self.max_iters is not None:
                steps_cap = self.max_iters
            else:
                steps_cap = self.polish_cap
            if cut:
                x, f, more, status, pg = self._newton_cut(x, pt, self.tol, steps_cap, t_end)
                iters = iters + more
            else:
                if polish:
                    x, f, iters, status = self._polish(x, f, iters, status, pt, polish, steps_cap)
                pg = self._newton(x, pt, self.polish_tol, 0).pg
                if self.method != "exact" and not corrected and bool((pg > self.drift_tol).any()):
                    x, f, iters, status = self._polish(x, f, iters, status, pt, 1, steps_cap)
                    pg = self._newton(x, pt, self.polish_tol, 0).pg
                    corrected = True
        self.x, self.p = x, pt
        t = lambda a, dtype=self.dtype: torch.from_numpy(a).to(dtype=dtype, device=self.device)  # noqa: E731
        return t(x.copy()), t(f), status, t(iters, torch.long), corrected, t(np.asarray(pg, dtype=np.float64).copy())

    def _polish(self, x, f, iters, status, pt, polish, cap):
        """Newton steps after Algorithm 1 (``polish`` of them, or until convergence within ``cap``);
        each problem keeps the lower cost, as adapt's polishing does."""
        steps = cap if polish == "converge" else polish
        out = self._newton(x, pt, self.polish_tol, steps)
        better = out.f <= f
        x, f, iters = np.where(better[:, None, None], out.x, x), np.where(better, out.f, f), iters + out.iters
        status = ["converged" if c == Status.CONVERGED else s for s, c in zip(status, out.status.tolist())]
        return x, f, iters, status
