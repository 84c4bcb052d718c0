"""Algorithm 1 of the paper: adapt prior optimal trajectories to perturbed task parameters.

For each of B problems, starting from a prior ``xi_0`` optimal for ``p_0``, repeat: the direction
``delta = -H^{-1} C (p_bar - p_k)`` (one structured solve, one right-hand side), score the candidates
``clip(xi_k + eta delta)`` for every eta of every running problem in one batched cost call, keep the
selected one, and roll forward ``p_{k+1} = achieved(xi_{k+1})`` (docs/design.md, section 3).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from . import _checks, _repr, modes
from . import engine as _engine
from . import implicit
from . import protocols as P
from ._numeric import numeric, ordinary
from ._problem import box, candidates, clip, take
from .solve import solve


PAPER_ETAS = tuple(round(0.05 * k, 2) for k in range(1, 21))  # 0.05, 0.10, ..., 1.00
POLISH_CAP = 100  # Newton steps at most for polish="converge" unless polish_cap says otherwise
# "max-eta": a stage after the first scores at least this many candidates in all (or all the etas
# left): for a few problems a cost call's fixed overhead outweighs the candidates' own work
# (measured, Panda, T = 50, one problem: 1 candidate 0.43-0.59 ms, 20 candidates 0.78-1.0 ms)
STAGE_CANDIDATES = 64

# The named option sets of adapt(variant=...): one name means one algorithm everywhere (the
# experiments' methods are "alg1-" + these names). An option passed to adapt overrides its variant's.
VARIANTS: dict[str, dict] = {
    # the paper's Algorithm 1 as the authors run it: least-cost eta, full Hessian by undamped LU
    "paper": dict(select="min-cost", bounds="ignore", max_iters=30, polish=0, linear_solver="lu"),
    # ours, one change at a time: a damped Cholesky where H is indefinite; the active variables held
    "damped": dict(select="min-cost", bounds="ignore", max_iters=30, polish=0, linear_solver="damped"),
    "active": dict(select="min-cost", bounds="active", max_iters=30, polish=0, linear_solver="damped"),
    # ... and one projected Newton step after it
    "active-polish1": dict(select="min-cost", bounds="active", max_iters=30, polish=1, linear_solver="damped"),
    # ... a faster line search: the largest eta that lowers the cost, tried from the largest down
    "active-maxeta": dict(select="max-eta", bounds="active", max_iters=30, polish=0, linear_solver="damped"),
    # our exact adaptation: one bound-aware predictor step (Algorithm 1's direction and its 20-eta
    # line search), then Newton steps until each problem converges (more predictor steps cost more
    # than the Newton iterations they save: docs/design.md, section 5)
    "exact": dict(select="min-cost", bounds="active", max_iters=1, polish="converge", linear_solver="damped"),
}
assert tuple(VARIANTS) == modes.VARIANT_NAMES  # (the names' Literal type, and these option sets)


@dataclass
class AdaptResult:
    """Per problem of the batch (leading dimension B).

    xi (B, T, d): adapted trajectory; p_reached (B, m) = ``achieved(xi)`` (in the columns no
    trajectory achieves, an obstacle's centre, the continuation parameter ``p_k``, see
    :func:`roll_forward`, or the target where Newton steps polished the trajectory; the stop test
    ``reached`` compares ``p_k`` with the target, ``p_0 = p_prior``: a problem whose ``p_prior`` is
    already the target stops before any step with ``reached``, its ``p_reached`` then that of the
    prior, which need not equal ``p_prior`` where the prior does not achieve it exactly); cost (B,):
    ``f(xi, p_target)``; iterations (B,): accepted line-search steps; stop_reason: list of B strings
    (``modes.STOP_REASONS``); eta_history (B, max_iters) and cost_history (B, max_iters + 1), NaN-padded
    (cost_history[:, 0] is the prior's cost on the perturbed problem); clipped_prior (B,) bool;
    damped (B,) bool: some direction used a damped Hessian; polish: the :class:`SolveResult` of the
    polishing Newton steps, or None; seconds: wall time; info["candidates"]: the candidate
    trajectories whose costs Algorithm 1's line searches computed, over the batch (each a
    kinematics pass over its T way-points: what ``select`` trades; the polishing steps' work is
    in ``polish``).
    """

    xi: torch.Tensor
    p_reached: torch.Tensor
    cost: torch.Tensor
    iterations: torch.Tensor
    stop_reason: list[modes.StopReason]
    eta_history: torch.Tensor
    cost_history: torch.Tensor
    clipped_prior: torch.Tensor
    damped: torch.Tensor
    polish: object = None
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        polish = "None" if self.polish is None else _repr.counts(self.polish.status)
        return _repr.line("AdaptResult", xi=_repr.shape(self.xi), stop_reason=_repr.counts(self.stop_reason),
                          iterations=_repr.spread(self.iterations), polish=polish, seconds=f"{self.seconds:.3g}",
                          variant=self.info.get("variant", "-"), engine=self.info.get("engine", "-"))


def options(variant: str = "paper", **given) -> dict:
    """The options ``variant`` runs with (:data:`VARIANTS`), those of ``given`` that are not None
    overriding it: ``{"max_iters", "select", "bounds", "polish", "linear_solver"}``."""
    _checks.choice("variant", variant, modes.VARIANT_NAMES)
    unknown = sorted(set(given) - set(VARIANTS[variant]))
    if unknown:
        raise ValueError(f"{unknown[0]}: not an option a variant sets (expected some of {sorted(VARIANTS[variant])})")
    return {k: v if given.get(k) is None else given[k] for k, v in VARIANTS[variant].items()}


def _check(problem, xi_prior, p_prior, p_target, etas, max_iters, select, bounds, polish, tol, hessian,
           polish_tol, polish_cap, offers):
    _checks.choice("select", select, modes.SELECT)
    _checks.choice("bounds", bounds, modes.BOUNDS)
    _checks.choice("hessian", hessian, modes.HESSIANS)
    if hessian == "matrix-free":
        raise ValueError("hessian: adapt factors the Hessian for its predictor steps; 'matrix-free' is for solve's "
                         "Newton-CG and the layer's CG solves (use 'auto' or 'dense')")
    etas = _checks.step_scales("etas", etas)
    _checks.count("max_iters", max_iters)
    if polish != "converge":
        try:
            _checks.count("polish", polish)
        except ValueError:
            raise ValueError(f"polish: expected an int >= 0 or 'converge', got {polish!r}") from None
    _checks.tolerance("tol", tol)
    if polish_tol is not None:
        if not polish:
            raise ValueError("polish_tol: expected None with polish=0 (there are no polishing steps)")
        _checks.tolerance("polish_tol", polish_tol)
    if polish_cap is not None:
        if polish != "converge":
            raise ValueError(f"polish_cap: expected None with polish={polish!r} (it caps polish='converge'; "
                             f"polish=k takes k steps)")
        _checks.count("polish_cap", polish_cap, minimum=1)
    _checks.tensor("xi_prior", xi_prior)
    _checks.contract(problem, xi_prior, p_prior, ("xi_prior", "p_prior"), achieved=True, offers=offers)
    for name, t in (("p_prior", p_prior), ("p_target", p_target)):
        _checks.tensor(name, t, ndim=2, dtype=xi_prior.dtype, device=xi_prior.device)
    if p_target.shape != p_prior.shape:
        raise ValueError(f"p_target: expected shape {tuple(p_prior.shape)} (that of p_prior), "
                         f"got {tuple(p_target.shape)}")
    return etas


def _line_search(prob, x, delta, lo, hi, eta, f_cur, p_t, select):
    """One step of every running problem: the selected candidate ``(R, T, d)``, its cost and eta
    ``(R,)``, whether it lowers the cost ``(R,)``, and how many candidates were scored (an int).

    ``"min-cost"`` scores every eta at once (the authors' code). ``"max-eta"`` wants the largest
    eta that lowers the cost: it tries the etas from the largest down in stages of 1, 2, 4, ...
    etas, only for the problems still searching, so that the common case (the largest eta
    lowers the cost) costs one candidate per problem instead of all of them (same choice); a
    later stage takes more etas where the problems still searching are few (at least
    ``STAGE_CANDIDATES`` candidates a stage, or all the etas left: at B = 1, the rest at once)."""
    if select == "min-cost":
        cand, fc = candidates(prob, x, delta, eta, lo, hi, p_t)
        best = torch.where(torch.isfinite(fc), fc, torch.full_like(fc, float("inf"))).argmin(1)
        rows = torch.arange(x.shape[0], device=x.device)
        f_best = fc[rows, best]
        return cand[rows, best], f_best, eta[best], torch.isfinite(f_best) & (f_best < f_cur), fc.numel()
    order = torch.argsort(eta, descending=True, stable=True)
    new, f_new = x.clone(), f_cur.clone()
    e_new = torch.full_like(f_cur, float("nan"))
    ok = torch.zeros_like(f_cur, dtype=torch.bool)
    searching = torch.arange(x.shape[0], device=x.device)
    start, size, scored = 0, 1, 0
    while start < order.numel() and searching.numel():
        etas = eta[order[start:start + size]]
        cand, fc = candidates(prob, x, delta, etas, lo, hi, p_t, searching)
        scored += fc.numel()
        lower = torch.isfinite(fc) & (fc < f_cur[searching, None])
        hit = lower.any(1)
        first = lower.to(torch.int8).argmax(1)  # the largest eta of this stage that lowers the cost
        rows = torch.nonzero(hit).flatten()
        done = searching[rows]
        new[done], f_new[done] = cand[rows, first[rows]], fc[rows, first[rows]]
        e_new[done], ok[done] = etas[first[rows]], True
        searching = searching[~hit]
        start, size = start + size, max(2 * size, -(-STAGE_CANDIDATES // max(searching.numel(), 1)))
    return new, f_new, e_new, ok, scored


def adapt(problem, xi_prior: torch.Tensor, p_prior: torch.Tensor, p_target: torch.Tensor,
          etas=PAPER_ETAS, max_iters: int | None = None, select: modes.Select | None = None,
          bounds: modes.Bounds | None = None, polish: int | str | None = None, tol: float = 1e-6,
          hessian: modes.Hessian = "auto", linear_solver: modes.LinearSolver | None = None,
          polish_tol: float | None = None, polish_cap: int | None = None,
          engine: modes.Engine = "auto", variant: modes.Variant = "paper") -> AdaptResult:
    """Adapt ``xi_prior (B, T, d)``, optimal for ``p_prior (B, m)``, to ``p_target (B, m)``.

    ``variant`` names an option set of :data:`VARIANTS` (``max_iters``, ``select``, ``bounds``,
    ``polish``, ``linear_solver``); each of these options left None takes the variant's value, one
    given overrides it. The default, ``"paper"``, is the authors' algorithm (30 steps, least-cost
    eta, the full Hessian by undamped LU, no polishing); ``"exact"`` is our exact adaptation (one
    bound-aware predictor step, then Newton steps until each problem converges).
    ``info["variant"]`` and ``info["options"]`` say what ran.

    ``select="min-cost"`` takes the candidate of least cost (the authors' code), ``"max-eta"`` the
    largest eta that lowers the cost (the paper's text). ``bounds="ignore"`` uses the full Hessian
    (the paper), ``"active"`` holds active variables fixed (ours). ``polish="converge"`` adds
    Newton steps of :func:`solve` until each problem converges (projected gradient <=
    ``polish_tol``, the solver's default when None: 1e-8 in float64, 1e-3 in float32, where a
    tolerance below round-off ends at the cap; at most ``polish_cap`` steps, ``POLISH_CAP`` when
    None; the per-problem status is in ``result.polish.status``): predictor, then corrector.
    ``polish=k`` adds k projected Newton steps on the perturbed problem at the end (they stop
    early where the projected gradient reaches ``polish_tol``).
    A problem stops when no candidate lowers ``f(xi_k, p_target)`` (``no_decrease``, keeping
    ``xi_k``), when ``|p_target - p_k|_inf <= tol`` (``reached``), after ``max_iters`` steps, on
    a non-finite value, or where the linear system is singular (``singular``); a stopped problem
    leaves the batch and never changes again. Where polishing steps follow, a problem whose
    Newton steps converged (their status ``converged``) reports ``converged``;
    ``info["predictor_stop_reason"]`` keeps Algorithm 1's own stop reasons.
    ``linear_solver="lu"`` (the authors' solve, the default) solves ``H delta = -C dp`` by LU with
    no damping, also where ``H`` is indefinite; ``"damped"`` (ours) damps a Cholesky there
    (``damped`` in the result says where).
    ``engine``: ``"compiled"`` runs Algorithm 1 (and the corrector) in compiled CPU kernels, one
    problem after another (the library's trajectory problems, see :mod:`torch_argmin.engine`;
    its ``info["candidates"]`` counts the candidates it scored: the largest-eta rule stops at the
    first that lowers the cost), ``"torch"`` in batched torch operations, ``"auto"`` compiled where
    it applies; ``info["engine"]`` says which ran.
    """
    opts = options(variant, max_iters=max_iters, select=select, bounds=bounds, polish=polish,
                   linear_solver=linear_solver)
    max_iters, select, bounds, polish, linear_solver = (opts[k] for k in ("max_iters", "select", "bounds", "polish",
                                                                          "linear_solver"))
    offers = P.offers(problem)  # what the problem offers, asked once and passed down
    etas = _check(problem, xi_prior, p_prior, p_target, etas, max_iters, select, bounds, polish, tol, hessian,
                  polish_tol, polish_cap, offers)
    _checks.choice("linear_solver", linear_solver, modes.LINEAR_SOLVERS)
    _checks.choice("engine", engine, modes.ENGINES)
    t0 = time.perf_counter()
    lo, hi = box(problem, xi_prior)
    eta = torch.tensor(etas, dtype=xi_prior.dtype, device=xi_prior.device)
    which, form = _engine.resolve(problem, p_target, engine, hessian, offers)
    # the torch engine runs in inference mode where nothing needs autograd (see _numeric)
    with numeric(problem, hessian, offers) if which == "torch" else torch.no_grad():
        p_target = p_target.detach()
        if which == "compiled":
            st = _State(**_engine.algorithm1(problem, form, xi_prior.detach(), p_prior.detach(), p_target, eta,
                                             max_iters, tol, select, bounds, linear_solver))
        else:
            st = _torch_loop(problem, xi_prior.detach(), p_prior.detach(), p_target, lo, hi, eta, max_iters, tol,
                             select, bounds, hessian, linear_solver, offers)
        polish_res = _polish(st, problem, p_target, polish, hessian, polish_tol,
                             POLISH_CAP if polish_cap is None else polish_cap, engine) if polish else None
        # (exactly the problem's own, on either engine; polished trajectories solve the target itself)
        p_reached = reached(problem, st.xi, p_target if polish_res is not None else st.p)
    res = _result(st, p_reached, polish_res, {"candidates": st.candidates, "engine": which, "variant": variant,
                                               "options": opts})
    res = ordinary(res) if which == "torch" else res  # (the compiled engine makes no inference tensors)
    res.seconds = time.perf_counter() - t0
    return res


def _result(st: "_State", p_reached, polish_res, info: dict) -> AdaptResult:
    """The result of the state: a problem whose polishing Newton steps converged says
    ``converged``; Algorithm 1's own stop reasons go to ``info["predictor_stop_reason"]``."""
    reason = list(st.reason)
    if polish_res is not None:
        reason = ["converged" if s == "converged" else r for r, s in zip(reason, polish_res.status)]
    return AdaptResult(st.xi, p_reached, st.f, st.iters, reason, st.eta_hist, st.cost_hist, st.clipped, st.damped,
                       polish_res, info={**info, "predictor_stop_reason": list(st.reason)})


def _torch_loop(problem, xi_prior, p_prior, p_target, lo, hi, eta, max_iters, tol, select, bounds, hessian,
                linear_solver, offers):
    """Algorithm 1 on the torch engine, the batch's running problems stepping together."""
    st, run = _start(problem, xi_prior, p_prior, p_target, lo, hi, max_iters)
    for it in range(max_iters):
        run = _stop_reached(st, run, p_target, tol)
        if run.numel() == 0:
            break
        run = _step(st, problem, run, it, p_target, lo, hi, eta, select, bounds, hessian, linear_solver, offers)
    # a problem whose last allowed step reached the target has "reached", not "max_iters"
    _stop_reached(st, run, p_target, tol)
    return st


@dataclass
class _State:
    """Algorithm 1's state, per problem of the whole batch: xi (B, T, d), p (B, m) achieved,
    f (B,) = f(xi, p_target), histories, counters, stop reasons."""

    xi: torch.Tensor
    p: torch.Tensor
    f: torch.Tensor
    eta_hist: torch.Tensor
    cost_hist: torch.Tensor
    iters: torch.Tensor
    damped: torch.Tensor
    clipped: torch.Tensor
    reason: list
    candidates: int = 0  # candidates the line searches scored


def _start(problem, xi_prior, p_prior, p_target, lo, hi, max_iters):
    """The priors clipped into the bounds and scored on the perturbed problem; returns the state
    and the problems that run (those with a finite cost)."""
    b, dev, dt = xi_prior.shape[0], xi_prior.device, xi_prior.dtype
    xi = clip(xi_prior, lo, hi)
    f = problem.cost(xi, p_target)
    st = _State(xi, p_prior.clone(), f,
                torch.full((b, max_iters), float("nan"), dtype=dt, device=dev),
                torch.full((b, max_iters + 1), float("nan"), dtype=dt, device=dev),
                torch.zeros(b, dtype=torch.long, device=dev), torch.zeros(b, dtype=torch.bool, device=dev),
                (xi != xi_prior).flatten(1).any(1), ["max_iters"] * b)
    st.cost_hist[:, 0] = f
    run = torch.arange(b, device=dev)
    bad = ~torch.isfinite(f)
    for i in run[bad].tolist():
        st.reason[i] = "nonfinite"
    return st, run[~bad]


def _stop_reached(st: _State, run, p_target, tol):
    """Mark the running problems whose achieved parameter is within ``tol`` of the target as
    ``reached``; returns the others."""
    if run.numel() == 0:
        return run
    reached = (p_target[run] - st.p[run]).abs().amax(1) <= tol
    for i in run[reached].tolist():
        st.reason[i] = "reached"
    return run[~reached]


def _step(st: _State, problem, run, it, p_target, lo, hi, eta, select, bounds, hessian, linear_solver, offers):
    """One iteration of Algorithm 1 for the problems ``run``: direction, line search, forward
    roll. Returns the problems that took a step (the others have their stop reason)."""
    lost = ~torch.isfinite(p_target[run] - st.p[run]).all(1)  # achieved() gave a non-finite parameter
    if bool(lost.any()):
        for i in run[lost].tolist():
            st.reason[i] = "nonfinite"
        run = run[~lost]
        if run.numel() == 0:
            return run
    prob = take(problem, run)
    x = st.xi[run]
    delta, damping, singular = implicit.direction(prob, x, st.p[run], p_target[run] - st.p[run], bounds,
                                                  hessian, linear_solver, offers=offers)
    st.damped[run] |= damping > 0
    delta = delta.reshape(x.shape)
    nonfinite = ~torch.isfinite(delta.flatten(1)).all(1) & ~singular
    ok = torch.zeros_like(singular)
    new, f_new, e_new = x, st.f[run], torch.full_like(st.f[run], float("nan"))
    go = torch.nonzero(~nonfinite & ~singular).flatten()  # a direction to search along
    if go.numel() == run.numel():
        new, f_new, e_new, ok, scored = _line_search(prob, x, delta, lo, hi, eta, st.f[run], p_target[run], select)
        st.candidates += scored
    elif go.numel():
        new, f_new, e_new = new.clone(), f_new.clone(), e_new.clone()
        out = _line_search(take(prob, go), x[go], delta[go], lo, hi, eta, st.f[run[go]], p_target[run[go]], select)
        new[go], f_new[go], e_new[go], ok[go] = out[:4]
        st.candidates += out[4]
    for i in run[nonfinite].tolist():
        st.reason[i] = "nonfinite"
    for i in run[singular].tolist():
        st.reason[i] = "singular"
    for i in run[~ok & ~nonfinite & ~singular].tolist():
        st.reason[i] = "no_decrease"
    acc = run[ok]
    if acc.numel():
        st.xi[acc] = new[ok]
        st.f[acc] = f_new[ok]
        st.eta_hist[acc, it] = e_new[ok]
        st.cost_hist[acc, it + 1] = st.f[acc]
        st.iters[acc] += 1
        st.p[acc] = roll_forward(take(problem, acc), new[ok], st.p[acc], p_target[acc], e_new[ok])
    return acc


def continuation(problem) -> torch.Tensor | None:
    """``(m,)`` bool: the columns of ``p`` no trajectory achieves (a trajectory problem's obstacle
    centres: ``problem.continuation``), None where every column is achieved."""
    mask = getattr(problem, "continuation", None)
    return mask if isinstance(mask, torch.Tensor) and bool(mask.any()) else None


def roll_forward(problem, xi: torch.Tensor, p_k: torch.Tensor, p_target: torch.Tensor, eta: torch.Tensor):
    """Algorithm 1's forward roll ``p_{k+1} = achieved(xi_{k+1})``; the columns no trajectory
    achieves (:func:`continuation`) are a continuation parameter instead, moving with the accepted
    step: ``p_{k+1} = p_k + eta (p_bar - p_k)`` there (so that one step of ``eta = 1`` takes them to
    the target). ``xi (R, T, d)``, ``p_k``, ``p_target (R, m)``, ``eta (R,)``."""
    rolled = problem.achieved(xi)
    mask = continuation(problem)
    if mask is None:
        return rolled
    moved = p_k + eta[:, None].to(p_k.dtype) * (p_target - p_k)
    return torch.where(mask.to(rolled.device), moved, rolled)


def reached(problem, xi: torch.Tensor, p_k: torch.Tensor) -> torch.Tensor:
    """What the result reports as reached: ``achieved(xi)``, and ``p_k`` in the continuation columns."""
    rolled = problem.achieved(xi)
    mask = continuation(problem)
    return rolled if mask is None else torch.where(mask.to(rolled.device), p_k, rolled)


def _polish(st: _State, problem, p_target, polish, hessian, tol, cap, engine="auto"):
    """Newton steps of :func:`solve` from the adapted trajectories (``polish`` steps at most, or
    until convergence within ``cap`` steps, to the projected-gradient tolerance ``tol``); a
    problem keeps the lower of the two costs."""
    res = solve(problem, p_target, st.xi, tol=tol, max_iters=cap if polish == "converge" else polish, hessian=hessian,
                engine=engine)
    better = res.cost <= st.f
    st.xi = torch.where(better.reshape(-1, *[1] * (st.xi.dim() - 1)), res.xi, st.xi)
    st.f = torch.where(better, res.cost, st.f)
    return res
