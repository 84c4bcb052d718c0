"""``python -m experiments replan``: re-planning while the task moves, every method side by side.

A Panda task of the reproduction (start at the arm's reference configuration, a goal at the task
orientation) whose task parameter (the via point of (B), the final position of (C)) moves along a
closed curve (a circle of radius ``--radius`` tilted in 3-D, ``--step-mm`` per control step) for
``--steps`` steps. Each method follows the stream with :class:`torch_argmin.Replanner`, each update
from the previous one: the warm Newton re-solve (also with a 0.5 ms deadline an update), the
real-time iteration (one Newton iteration an update), the exact adaptation, the faithful Algorithm 1
open loop and with its drift corrector, the bound-aware largest-eta variant with the corrector;
beside them IPOPT (CasADi, exact Hessian) warm-started from its own previous step. At B=1 and for
a batch of ``--batch`` arms (each its own task and phase on the curve), one update per step for
the whole batch.

Per method: the latency of each update (first, median, p99, max), and the cost gap to the best
known cost at every step (relative: ``(f - f_best) / |f_best|``; ``f_best`` the lowest of every
method's cost and of a tight solve warm from the exact chain). A fresh tight solve from the
straight line at every step tells where another local minimum is lower than the chains' basin. Writes ``replan.txt`` (the table and
the targets), ``replan.json`` (the per-step series) and ``replan-<benchmark>.png`` (latency over
time, latency histogram, cost gap over time) to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

import robots
import torch_argmin as ta
from torch_argmin import ipopt as ipopt_module
from torch_argmin import tasks

from . import _cli, registry
from .obstacle_task import across
from ._files import atomic_write
from ._timing import median_time, table

BENCHMARKS = ("via-point", "final-position", "moving-obstacle")
T = 50
OBSTACLE_START = 0.25  # the moving obstacle starts this far (m) beside the prior's path and crosses it to as far
OBSTACLE_BENCHMARK = "via-point-obstacle"  # the moving-obstacle stream's problem (registry)
# (label, Replanner method, correct_every, options); IPOPT is the row "ipopt-warm". "1step": one
# Algorithm 1 step an update (max_iters=1: in a stream the next update goes on from here), where the
# paper's loop goes on until no candidate lowers the cost (its last step scores 20 candidates to
# find that none does).
METHODS = (("solve", "solve", None, {}), ("solve-deadline-0.5ms", "solve", None, {"deadline": 5e-4}),
           ("rti", "rti", None, {}), ("exact", "exact", None, {}),
           ("paper-open-loop", "paper", 0, {"drift_tol": math.inf}), ("paper-corrected", "paper", None, {}),
           ("paper-1step-open-loop", "paper", 0, {"max_iters": 1, "drift_tol": math.inf}),
           ("paper-1step-corrected", "paper", None, {"max_iters": 1}),
           ("paper-1step-corrected-2", "paper", 2, {"max_iters": 1}),
           ("active-maxeta-1step-corrected", "active-maxeta", None, {"max_iters": 1}))
IPOPT = "ipopt-warm"
DRIFT_WINDOW = 10  # the faithful targets' gap: the worst over the last steps (a whole correction cycle)
EXACT_LABELS = ("solve", "exact")
FAITHFUL_LABELS = {"paper-corrected": "paper-open-loop", "paper-1step-corrected": "paper-1step-open-loop",
                   "paper-1step-corrected-2": "paper-1step-open-loop"}  # corrected -> its open loop


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments replan", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--benchmark", action=_cli.Extend, type=_cli.names(BENCHMARKS, "benchmark"), default=list(BENCHMARKS),
                    help=f"comma-separated, from {list(BENCHMARKS)} (default all); moving-obstacle: the via-point "
                         f"task whose obstacle crosses the arm's path at --step-mm a step (the goal and via point "
                         f"stay), from {OBSTACLE_START:g} m on one side to as far on the other (at most --steps steps)")
    ap.add_argument("--steps", type=_cli.positive_int, default=500, help="control steps, >= 1 (default 500)")
    ap.add_argument("--batch", type=_cli.positive_int, default=16,
                    help="arms in the batched run, >= 1 (default 16; 1 runs B=1 only)")
    ap.add_argument("--step-mm", type=_cli.positive_float, default=5.0,
                    help="how far the task parameter moves a step, in mm, > 0 (default 5)")
    ap.add_argument("--radius", type=_cli.positive_float, default=0.08,
                    help="the curve's radius in m, > 0 (default 0.08)")
    ap.add_argument("--no-ipopt", action="store_true", help="leave out IPOPT")
    ap.add_argument("--no-jit", action="store_true",
                    help="IPOPT with interpreted CasADi functions (default: JIT-compiled where a C compiler is found)")
    ap.add_argument("--cold-runs", type=_cli.nonnegative_int, default=3,
                    help="fresh processes timed from start to their first adapted trajectory, >= 0 (default 3)")
    ap.add_argument("--quick", action="store_true", help="60 steps, a batch of 4")
    ap.add_argument("--out", type=_cli.path, default=Path("results/replan"), help="output folder (default results/replan)")
    return ap


def curve(p0: torch.Tensor, steps: int, step_m: float, radius: float, phase: torch.Tensor) -> torch.Tensor:
    """``(steps + 1, B, 3)``: from ``p0 (B, 3)`` along a circle of ``radius`` through it, tilted
    out of the horizontal plane, ``step_m`` of arc a step, each problem from its own ``phase (B,)``
    (the circle turned about the vertical; position 0 is ``p0``)."""
    k = torch.arange(steps + 1, dtype=p0.dtype)[:, None]
    th = k * (step_m / radius)
    c, s = torch.cos(phase)[None], torch.sin(phase)[None]
    u = torch.stack((radius * (torch.cos(th) - 1.0), radius * torch.sin(th), 0.4 * radius * torch.sin(th)), -1)
    rot = torch.stack((c * u[..., 0] - s * u[..., 1], s * u[..., 0] + c * u[..., 1], u[..., 2].expand(-1, c.shape[1])), -1)
    return p0[None] + rot


def obstacle_stream(problem, p0: torch.Tensor, xi: torch.Tensor, steps: int, step_m: float) -> torch.Tensor:
    """``(steps + 1, B, 6)``: the obstacle of ``p0 (B, 6)`` (its centre, then the via point) moved
    ``step_m`` a step across the end-effector path of ``xi`` (``obstacle_task.across``; it starts
    :data:`OBSTACLE_START` beside the path, :func:`tasks_for`); the via point stays."""
    _, side = across(problem, xi)
    travel = torch.arange(steps + 1, dtype=xi.dtype)[:, None, None] * step_m
    centre = p0[None, :, :3] - travel * side[None]
    return torch.cat((centre, p0[None, :, 3:].expand(steps + 1, -1, -1)), -1)


def obstacle_steps(steps: int, step_m: float) -> int:
    """The moving-obstacle stream's steps: ``steps``, at most what it takes to cross to the other side."""
    return min(steps, int(round(2 * OBSTACLE_START / step_m)))


def tasks_for(robot, benchmark: str, b: int, seed: int = 0):
    """``b`` tasks of ``benchmark``: start at the reference configuration (perturbed for b > 1),
    goal 0.2-0.35 m forward and 0.25 m lower, at the task orientation. Returns (problem, p (b, 3), straight line, prior xi).
    ``moving-obstacle``: the via-point task around an obstacle :data:`OBSTACLE_START` beside the
    via-point prior (``p (b, 6)``: the obstacle's centre, the via point), the prior re-solved with it."""
    if benchmark == "moving-obstacle":
        via, p_via, line, xi = tasks_for(robot, "via-point", b, seed)
        problem = registry.context_problem(OBSTACLE_BENCHMARK, robot, T, registry.bounds(robot), dict(via.context))
        x, side = across(problem, xi)
        p = torch.cat((x + OBSTACLE_START * side, p_via), 1)
        prior = ta.solve(problem, p, xi, tol=1e-10)
        return problem, p, line, prior.xi
    g = torch.Generator().manual_seed(seed)
    q_ref = tasks.reference_configuration(robot)[None].expand(b, -1).clone()
    if b > 1:
        q_ref[1:] += 0.15 * (2 * torch.rand(b - 1, robot.dof, generator=g, dtype=q_ref.dtype) - 1)
        q_ref = torch.minimum(torch.maximum(q_ref, robot.lower + 0.2), robot.upper - 0.2)
    q_start, _ = tasks.orient(robot, q_ref)
    x0 = robot.fk(q_start).position
    ang = math.pi * (torch.rand(b, generator=g, dtype=x0.dtype) - 0.5)  # forward, away from the base
    dist = 0.2 + 0.15 * torch.rand(b, generator=g, dtype=x0.dtype)
    x_goal = x0 + torch.stack((dist * torch.cos(ang), dist * torch.sin(ang), torch.full_like(ang, -0.25)), -1)
    q_goal, ok = tasks.reach(robot, q_start, x_goal)
    if not bool(ok.all()):
        raise RuntimeError(f"{int((~ok).sum())} of {b} goal configurations out of reach (seed {seed})")
    problem, p, line, _ = registry.task_problem(benchmark, robot, q_start, q_goal, T, bounds=registry.bounds(robot))
    prior = ta.solve(problem, p, line, tol=1e-10)
    return problem, p, line, prior.xi


def _follow_ipopt(problem, stream, xi0, jit: bool):
    """IPOPT warm from its own previous step, one problem at a time: (seconds (S,), cost (S, B),
    ok (S, B), iterations (S, B)). The seconds are IPOPT's own calls (``info["solver_seconds"]``,
    as bench-solve counts them): a user calling CasADi directly pays no more; our ``solve``
    wrapper adds ~2 ms a call around them (the CasADi cost and gradient for the warm start's multipliers
    and the solution's projected gradient)."""
    opts = ipopt_module.JIT if jit else None
    n, b = stream.shape[0] - 1, stream.shape[1]
    secs, costs, oks, iters = np.zeros(n), np.zeros((n, b)), np.zeros((n, b), dtype=bool), np.zeros((n, b))
    xi, xis = xi0.clone(), []
    for k in range(n):
        for i in range(b):
            res = ta.solve(problem.take(torch.tensor([i])), stream[k + 1, i:i + 1], xi[i:i + 1], method="ipopt",
                           options=opts)
            xi[i] = res.xi[0]
            costs[k, i], oks[k, i], iters[k, i] = float(res.cost[0]), bool(res.converged[0]), int(res.iterations[0])
            secs[k] += sum(res.info["solver_seconds"])  # IPOPT's own call, not our wrapper's set-up around it
        xis.append(xi.clone())
    return secs, costs, oks, iters, xis


def _follow(problem, stream, xi0, method: str, correct_every, options):
    """One Replanner over the stream: (seconds (S,), cost (S, B), ok (S, B), corrected (S,),
    iterations (S, B), xi at each step)."""
    rp = ta.Replanner(problem, xi0, stream[0], method=method, correct_every=correct_every, **options)
    n = stream.shape[0] - 1
    secs, costs, corr, xis = np.zeros(n), np.zeros((n, stream.shape[1])), np.zeros(n, dtype=bool), []
    oks, iters, pgs, res = np.zeros_like(costs, dtype=bool), np.zeros_like(costs), np.zeros_like(costs), np.zeros_like(costs)
    deadline = np.zeros_like(costs, dtype=bool)
    for k in range(n):
        t0 = time.perf_counter()
        rp.update(stream[k + 1])
        secs[k] = time.perf_counter() - t0
        costs[k], oks[k], corr[k] = rp.last.cost.numpy(), rp.last.ok.numpy(), rp.last.corrected
        iters[k] = rp.last.iterations.numpy()
        pgs[k], res[k] = rp.last.projected_gradient.numpy(), rp.last.residual.numpy()  # (after the timed update)
        deadline[k] = [s == "deadline" for s in rp.last.status]
        xis.append(rp.xi)
    return secs, costs, oks, corr, iters, xis, dict(pg=pgs, residual=res, deadline=deadline)


def _references(problem, stream, line, exact_xis, costs: dict):
    """At each step ``(S, B)``: the best cost of the chains' basin (the lowest of every method's and
    of a tight solve warm from the exact chain's trajectory), and the cost of a fresh tight solve
    from the straight line (inf where it does not converge): it may land in another local minimum."""
    best = np.min(np.stack(list(costs.values())), 0)
    fresh = np.full_like(best, np.inf)
    for k in range(stream.shape[0] - 1):
        p = stream[k + 1]
        warm = ta.solve(problem, p, exact_xis[k], tol=1e-10, max_iters=200)
        best[k] = np.minimum(best[k], np.where(warm.converged.numpy(), warm.cost.numpy(), np.inf))
        cold = ta.solve(problem, p, line, tol=1e-10, max_iters=200)
        fresh[k] = np.where(cold.converged.numpy(), cold.cost.numpy(), np.inf)
    return best, fresh


# A fresh process from nothing to its first adapted trajectory: the phases' seconds as JSON
_COLD = """
import json, time
t = [time.perf_counter()]
import torch
t.append(time.perf_counter())
import robots
import torch_argmin as ta
from torch_argmin import tasks
t.append(time.perf_counter())
panda = robots.load("panda")
t.append(time.perf_counter())
q0 = tasks.reference_configuration(panda)[None]
q1 = q0 + 0.1
problem = ta.FinalConfiguration(panda, T=50)
p = torch.cat([q0, q1], 1)
prior = ta.solve(problem, p, tasks.straight_line(q0, q1, 50))
t.append(time.perf_counter())
p_new = p.clone()
p_new[:, 7] += 0.05
adapted = ta.adapt(problem, prior.xi, p, p_new)
t.append(time.perf_counter())
print(json.dumps({"engine": adapted.info["engine"], "phases": [b - a for a, b in zip(t, t[1:])]}))
"""
COLD_PHASES = ("import torch", "import torch_argmin and robots", "robots.load", "first solve", "first adapt")


def cold_start(runs: int) -> dict:
    """Median seconds of each phase of :data:`_COLD` over ``runs`` fresh processes."""
    import subprocess
    import sys

    phases = []
    for _ in range(runs):
        r = subprocess.run([sys.executable, "-c", _COLD], capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            raise RuntimeError(f"the cold-start process failed: {r.stderr[-2000:]}")
        out = json.loads(r.stdout.strip().splitlines()[-1])
        phases.append(out["phases"])
    med = np.median(np.array(phases), 0)
    return {"engine": out["engine"], **dict(zip(COLD_PHASES, med.tolist())), "total": float(med.sum()),
            "after import torch": float(med[1:].sum())}


def fixed_costs(robot, benchmark: str, reps: int = 300) -> dict:
    """What a call costs besides its iterations, B=1 (medians of ``reps`` calls, seconds): ``solve``
    started at the optimum (no iteration), the compiled kernel alone there, and a ``Replanner``
    update at an unchanged ``p`` from a converged state."""
    from torch_argmin import engine as E
    from torch_argmin.derivatives import ACTIVE_TOL

    problem, p, _, xi = tasks_for(robot, benchmark, 1)
    form = problem.kernel_form(p)
    x0 = E.arrays(xi)
    rp = ta.Replanner(problem, xi, p, method="solve")
    rp.update(p)

    return {"solve at the optimum": median_time(lambda: ta.solve(problem, p, xi), reps),
            "its kernel call": median_time(lambda: E.newton_arrays(form, x0, form.targets, 1e-8, 100, False, 2.2e-16,
                                                                   ACTIVE_TOL), reps),
            "update at an unchanged p": median_time(lambda: rp.update(p), reps)}


def _stats(secs: np.ndarray) -> dict:
    rest = secs[1:] if secs.size > 1 else secs
    return dict(first_ms=1e3 * secs[0], median_ms=1e3 * float(np.median(rest)),
                p99_ms=1e3 * float(np.percentile(rest, 99)), max_ms=1e3 * float(rest.max()))


def _clearance(problem, stream, xis) -> np.ndarray:
    """``(S, B)``: the clearance of each step's trajectories (m; negative where the arm overlaps the obstacle)."""
    with torch.no_grad():
        return np.stack([problem.clearance(xi, stream[k + 1]).numpy() for k, xi in enumerate(xis)])


def run_case(robot, benchmark: str, b: int, steps: int, step_m: float, radius: float, ipopt: bool, jit: bool):
    """Every method on one stream of ``b`` problems: {label: series and statistics}."""
    problem, p0, line, xi0 = tasks_for(robot, benchmark, b)
    obstacle = benchmark == "moving-obstacle"
    if obstacle:
        stream = obstacle_stream(problem, p0, xi0, steps, step_m)
    else:
        phase = torch.linspace(0, 2 * math.pi, b + 1, dtype=p0.dtype)[:-1]
        stream = curve(p0, steps, step_m, radius, phase)
    out, costs, exact_xis = {}, {}, None
    for label, method, every, opts in METHODS:
        secs, cost, ok, corr, iters, xis, quality = _follow(problem, stream, xi0, method, every, opts)
        costs[label] = cost
        exact_xis = xis if label == "exact" else exact_xis
        out[label] = dict(seconds=secs, cost=cost, ok=ok, corrected=corr, iterations=iters, **quality)
        if obstacle:
            out[label]["clearance"] = _clearance(problem, stream, xis)
            out[label]["xi"] = xis if label == "solve" else None
    if ipopt:
        secs, cost, ok, iters, xis = _follow_ipopt(problem, stream, xi0, jit)
        costs[IPOPT] = cost
        out[IPOPT] = dict(seconds=secs, cost=cost, ok=ok, corrected=np.zeros(steps, dtype=bool), iterations=iters)
        if obstacle:
            out[IPOPT]["clearance"] = _clearance(problem, stream, xis)
    best, fresh = _references(problem, stream, line, exact_xis, costs)
    for label, e in out.items():
        gap = np.clip((e["cost"] - best) / np.abs(best), 0.0, None)
        e.update(gap=gap, **_stats(e["seconds"]))
    lower = (best - fresh) / np.abs(best)  # > 0 where the fresh solve found a lower minimum
    info = dict(steps_fresh_lower=int((lower > 1e-6).any(1).sum()), fresh_lower_max=float(max(lower.max(), 0.0)))
    if obstacle:
        info.update(problem=problem, stream=stream, prior=xi0)
    return out, info


def _rows(benchmark, b, res, steps):
    rows = []
    for label, e in res.items():
        gap = e["gap"].max(1)  # the worst problem of the batch at each step
        rows.append([benchmark, b, label, f"{e['first_ms']:.2f}", f"{e['median_ms']:.3f}", f"{e['p99_ms']:.3f}",
                     f"{e['max_ms']:.2f}", f"{e['median_ms'] / b:.3f}", f"{np.median(e['iterations']):.0f}",
                     f"{gap.max():.1e}", f"{gap[-1]:.1e}",
                     f"{float(e['ok'].mean()) * 100:.1f}", int(e["corrected"].sum()),
                     f"{e['pg'].max():.1e}" if "pg" in e else "-",
                     f"{1e3 * e['residual'].max():.1f}" if "residual" in e else "-",
                     int(e["deadline"].sum()) if "deadline" in e else "-",
                     f"{1e3 * e['clearance'].min():+.1f}" if "clearance" in e else "-",
                     _lost(e, res) if "clearance" in e else "-"])
    return rows


CLEAR_TOL = 0.0  # a step "overlaps" where the clearance is below this (m)


def _lost(e, res) -> int:
    """Steps where this method's trajectory overlaps the obstacle (a problem of the batch) while the warm
    re-solve's (``solve``) does not."""
    ref = res["solve"]["clearance"] >= CLEAR_TOL
    return int(((e["clearance"] < CLEAR_TOL) & ref).any(1).sum())


def _targets(results: dict, steps: int) -> list[str]:
    lines = []
    for (bench, b), res in results.items():
        if b != 1:
            continue
        if bench == "moving-obstacle":
            e = res["solve"]
            lines.append(f"{bench}: solve median {e['median_ms']:.3f} ms an update (target <= 0.6 ms): "
                         f"{'met' if e['median_ms'] <= 0.6 else 'missed'}; its smallest clearance "
                         f"{1e3 * e['clearance'].min():+.1f} mm")
            for label in ("exact", "rti", IPOPT):
                if label in res:
                    lost = _lost(res[label], res)
                    lines.append(f"{bench}: {label}: steps overlapping the obstacle where the re-solve clears it: "
                                 f"{lost} (target 0): {'met' if lost == 0 else 'missed'}")
        best_exact = min(EXACT_LABELS, key=lambda m: res[m]["median_ms"])
        e = res[best_exact]
        worst = float(e["gap"].max())
        if IPOPT in res:
            ratio = res[IPOPT]["median_ms"] / e["median_ms"]
            lines.append(f"{bench}: exact re-plan ({best_exact}) median {e['median_ms']:.3f} ms, IPOPT-warm "
                         f"{res[IPOPT]['median_ms']:.3f} ms: IPOPT / ours = {ratio:.1f} (target >= 3): "
                         f"{'met' if ratio >= 3 else 'missed'}")
        lines.append(f"{bench}: exact re-plan worst gap along the stream {worst:.1e} (target <= 1e-6): "
                     f"{'met' if worst <= 1e-6 else 'missed'}")
        for label, loop in FAITHFUL_LABELS.items():
            f, open_loop = res[label], res[loop]
            every = next(m[2] for m in METHODS if m[0] == label) or ta.replan.CORRECT_EVERY
            cycle = max(every, DRIFT_WINDOW)
            end = float(f["gap"][-cycle:].max())  # the drift's bound once it has settled, corrections included
            lines.append(f"{bench}: faithful re-plan {label} (a corrector step every {every}) median "
                         f"{f['median_ms']:.3f} ms (target <= 1 ms): {'met' if f['median_ms'] <= 1.0 else 'missed'}; "
                         f"worst gap over the last {cycle} steps {end:.1e} (target <= 1e-3): "
                         f"{'met' if end <= 1e-3 else 'missed'}, worst along the way {float(f['gap'].max()):.1e}; "
                         f"open loop {float(open_loop['gap'][-cycle:].max()):.1e} over the last {cycle} steps")
    return lines


def _figure(path: Path, bench: str, by_b: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .figures import save

    cols = 4 if any("clearance" in e for res in by_b.values() for e in res.values()) else 3
    fig, axes = plt.subplots(len(by_b), cols, figsize=(5 * cols, 3.8 * len(by_b)), squeeze=False)
    for row, (b, res) in zip(axes, by_b.items()):
        if cols == 4:
            for label, e in res.items():
                row[3].plot(np.arange(1, e["clearance"].shape[0] + 1), 1e3 * e["clearance"].min(1), lw=0.8, label=label)
            row[3].axhline(0.0, color="k", lw=0.6)
            row[3].set(xlabel="step", ylabel="clearance (mm, the worst of the batch)",
                       title="clearance from the moving obstacle")
        rest = np.concatenate([1e3 * e["seconds"][1:] for e in res.values()])
        bins = np.geomspace(max(rest.min(), 1e-2) if rest.size else 1e-2, rest.max() * 1.01 if rest.size else 1.0, 50)
        for label, e in res.items():
            ms = 1e3 * e["seconds"]
            row[0].plot(np.arange(2, ms.size + 1), ms[1:], lw=0.8, label=label)
            row[1].hist(ms[1:], bins=bins, histtype="step", label=label)
            row[2].plot(np.arange(1, ms.size + 1), np.maximum(e["gap"].max(1), 1e-16), lw=0.8, label=label)
        row[0].set(yscale="log", xlabel="step", ylabel="update latency (ms)",
                   title=f"{bench}, B={b}: latency (from the second update; the first is in the table)")
        row[1].set(xscale="log", xlabel="update latency (ms)", ylabel="steps", title="latency histogram (after the first)")
        row[2].set(yscale="log", xlabel="step", ylabel="relative cost gap (worst of the batch)",
                   title="cost gap to the best known")
        row[0].legend(fontsize=7)
    return save(fig, path, dpi=110)


OUTPUT_FLAG = "--out"


def outputs(args) -> list:
    """Every file the command writes."""
    gif = [args.out / "replan-moving-obstacle.gif"] if "moving-obstacle" in args.benchmark else []
    return [args.out / "replan.txt", args.out / "replan.json", *(args.out / f"replan-{b}.png" for b in args.benchmark),
            *gif]


def _write(args, text: str, results: dict, basins: dict) -> None:
    """The table, the per-step series, the figures and (moving-obstacle) the animation, into ``--out``."""
    args.out.mkdir(parents=True, exist_ok=True)
    txt, js, *pngs = outputs(args)[:2 + len(args.benchmark)]
    atomic_write(txt, lambda fh: fh.write((text + "\n").encode()))
    series = {f"{bench}/B={b}/{label}": {k: np.asarray(v).tolist() for k, v in e.items()
                                         if k in ("seconds", "gap", "ok", "corrected", "iterations", "pg", "residual",
                                                  "deadline", "clearance")}
              for (bench, b), res in results.items() for label, e in res.items()}
    atomic_write(js, lambda fh: fh.write(json.dumps(series).encode()))
    for bench, png in zip(args.benchmark, pngs):
        path = _figure(png, bench, {b: r for (bb, b), r in results.items() if bb == bench})
        print(f"wrote {path}")
    if ("moving-obstacle", 1) in results:  # the stream at B=1 as an animation
        from .animation import obstacle_gif

        info, e = basins[("moving-obstacle", 1)], results[("moving-obstacle", 1)]["solve"]
        path = obstacle_gif(outputs(args)[-1], info["problem"], info["stream"], e["xi"], info["prior"], e["seconds"])
        print(f"wrote {path}")


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    _cli.check_output_folder(ap, args.out)
    _cli.check_output_files(ap, OUTPUT_FLAG, outputs(args))
    steps, batch = (60, min(args.batch, 4)) if args.quick else (args.steps, args.batch)
    ipopt = not args.no_ipopt and registry.ipopt_available()
    jit = ipopt and not args.no_jit and ipopt_module.jit_available()
    robot = robots.load("panda")
    results, basins = {}, {}
    for bench in args.benchmark:
        n = obstacle_steps(steps, args.step_mm / 1e3) if bench == "moving-obstacle" else steps
        for b in dict.fromkeys((1, batch)):
            t0 = time.perf_counter()
            results[(bench, b)], basins[(bench, b)] = run_case(robot, bench, b, n, args.step_mm / 1e3, args.radius,
                                                               ipopt, jit)
            print(f"{bench}, B={b}: {time.perf_counter() - t0:.1f} s", flush=True)
    cold = cold_start(args.cold_runs) if args.cold_runs else None
    fixed = {bench: fixed_costs(robot, bench) for bench in args.benchmark}
    rows = [r for (bench, b), res in results.items() for r in _rows(bench, b, res, steps)]
    head = (f"Re-planning along a moving task: Panda, T={T}, {steps} steps of {args.step_mm:g} mm on a circle of "
            f"radius {args.radius:g} m (moving-obstacle: the obstacle crosses the path, "
            f"{obstacle_steps(steps, args.step_mm / 1e3)} steps), float64, {torch.get_num_threads()} torch thread(s), the compiled engine. "
            f"Latency: one update of the whole batch; first = the first update, the others over the steps after it. "
            f"Iterations: the median per problem and update (Algorithm 1's steps plus Newton's; IPOPT's). "
            f"Quality (each update's ReplanStep): the worst projected gradient and task residual (the via point's or "
            f"goal's distance from what the trajectory reaches) along the stream, and how many updates the deadline cut. "
            f"Gap: (f - f_best) / |f_best|, the worst problem of the batch, f_best the lowest "
            f"cost found in the chains' basin (every method's, and a tight Newton solve warm from the exact chain). "
            + (f"IPOPT: {'JIT-compiled' if jit else 'interpreted'} CasADi functions, warm from its own previous step, "
               "one problem after another, its own call time (without building the NLP, which the JIT "
               "compiles once before the first call)." if ipopt else "IPOPT: not run."))
    text = "\n".join([head, "", table(["benchmark", "B", "method", "first ms", "median ms", "p99 ms", "max ms",
                                       "median ms/problem", "iterations", "max gap", "final gap", "ok %",
                                       "corrections", "worst proj. grad", "worst residual mm", "deadline hits",
                                       "min clearance mm", "steps overlapping where solve clears"], rows),
                      "", "Other local minima: steps where a fresh solve from the straight line found a cost lower "
                      "than every chain's (by > 1e-6, relative; the chains, IPOPT's included, stay in the basin "
                      "they start in):",
                      *[f"{bench}, B={b}: {v['steps_fresh_lower']} of {len(results[(bench, b)]['solve']['seconds'])} "
                        f"steps, by up to {100 * v['fresh_lower_max']:.1f} %" for (bench, b), v in basins.items()],
                      "", "Fixed cost per call (B=1, medians of 300 calls; targets: solve at the optimum <= 0.15 ms, "
                      "an update at an unchanged p <= 0.05 ms):",
                      *[f"{bench}: " + ", ".join(f"{k} {1e3 * v:.3f} ms" for k, v in f.items())
                        for bench, f in fixed.items()],
                      "", "Targets (B=1):", *_targets(results, steps),
                      *([] if cold is None else [
                          "", f"Cold start (a fresh process to its first adapted trajectory, {args.cold_runs} runs, "
                          f"medians; the {cold['engine']} engine; FinalConfiguration, T=50): "
                          + ", ".join(f"{k} {1e3 * cold[k]:.0f} ms" for k in COLD_PHASES)
                          + f"; total {1e3 * cold['total']:.0f} ms, after import torch {1e3 * cold['after import torch']:.0f} "
                          f"ms (target < 500 ms on the compiled engine: "
                          f"{'met' if cold['after import torch'] < 0.5 else 'missed'})"])])
    print(text)
    _write(args, text, results, basins)
    return 0
