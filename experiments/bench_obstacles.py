"""``python -m experiments bench-obstacles``: the via-point task around a sphere obstacle, composed of
named terms (``torch_argmin.trajectory``), against the ``ViaPoint`` preset, in one run.

For each of ``--tasks`` start / goal pairs (drawn as the data sets' priors are) the via-point
preset is solved from the straight line (the prior); a sphere obstacle (radius 5 cm, margin 3 cm)
is placed 3 cm above the prior's via knot, so that the prior runs through it; the composed problem
is the preset's terms plus ``SphereObstacles`` bound to ``p[:, 3:6]``. Measured at B=1:

- the warm re-solve from the prior of the preset (its via point moved 3 cm) and of the composed
  problem on the compiled engine: time, iterations, and the time per Newton iteration (the call's
  fixed cost, a call with ``max_iters=0`` from the same start, taken out); the kernels' evaluation
  time (cost, gradient, Hessian blocks) of each; the torch engine and IPOPT (CasADi's compiled
  functions where a C compiler is found) on the composed problem, warm from the same prior;
- the prior's and the solution's clearance (smallest surface distance, metres);
- the layer's gradient in the obstacle's centre against central differences of re-solves (the
  first task), and the exact adaptation to the obstacle moved 3 cm against the re-solve's cost.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

import robots
import torch_argmin as ta
from torch_argmin import engine as E
from torch_argmin import ipopt
from torch_argmin import trajectory as tr

from . import _cli, registry, sampling
from ._timing import table

F64 = torch.float64


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments bench-obstacles", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="panda", choices=robots.available(), help="the arm (default: panda)")
    ap.add_argument("--T", type=_cli.int_range(4, 400), default=50, help="way-points (default: the paper's 50)")
    ap.add_argument("--tasks", type=_cli.int_range(1, 200), default=8, help="start / goal pairs (default 8)")
    ap.add_argument("--repeats", type=_cli.int_range(1, 1000), default=7, help="timed calls per task (median)")
    ap.add_argument("--no-ipopt", action="store_true", help="leave the IPOPT column out")
    return ap


def _median_call(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _per_iteration(problem, p, xi, repeats, **kw):
    """(seconds of the warm solve, its iterations, seconds per iteration without the call's fixed cost)."""
    whole, res = _median_call(lambda: ta.solve(problem, p, xi, **kw), repeats)
    fixed, _ = _median_call(lambda: ta.solve(problem, p, xi, max_iters=0, **kw), repeats)
    iters = int(res.iterations[0])
    return whole, res, (whole - fixed) / max(iters, 1)


def _per(res) -> str:
    """Factorisations per iteration (box-QP rounds and damping retries: what an iteration repeats)."""
    return f"{float(res.info['factorisations'][0]) / max(int(res.iterations[0]), 1):.1f}"


def scene(robot, T: int, n: int, seed: int = 0):
    """``n`` tasks: (preset, its p, the prior, the composed problem, its p)."""
    q_start, q_goal = sampling.endpoints(robot, n, seed=seed, bounds=registry.bounds(robot))
    out = []
    for i in range(n):
        preset, p, line, _ = registry.task_problem("via-point", robot, q_start[i:i + 1], q_goal[i:i + 1], T,
                                                   bounds=registry.bounds(robot))
        prior = ta.solve(preset, p, line).xi
        centre = robot.fk(prior[:, preset.mid]).position + torch.tensor([[0.0, 0.0, 0.03]], dtype=F64)
        composed = tr.TrajectoryProblem(robot, T=T, bounds=registry.bounds(robot), terms={
            **preset.terms, "obstacle": tr.SphereObstacles(weight=1e4, radius=0.05, margin=0.03, p=slice(3, 6))})
        out.append((preset, p, prior, composed, torch.cat((p, centre), 1)))
    return out


def _gradient_check(problem, p, xi) -> float:
    """The largest relative error of the layer's gradient in the obstacle's centre against central
    differences of re-solves (the loss: a fixed weighting of the trajectory)."""
    w = torch.linspace(-1.0, 1.0, xi[0].numel(), dtype=F64).reshape(xi.shape)
    p_req = p.clone().requires_grad_(True)
    (ta.ArgminLayer(problem)(p_req, xi) * w).sum().backward()
    err, h = 0.0, 1e-5
    for k in range(3, 6):
        dp = torch.zeros_like(p)
        dp[0, k] = h
        plus = ta.solve(problem, p + dp, xi, tol=1e-12).xi
        minus = ta.solve(problem, p - dp, xi, tol=1e-12).xi
        fd = float(((plus - minus) * w).sum()) / (2 * h)
        err = max(err, abs(float(p_req.grad[0, k]) - fd) / max(1.0, abs(fd)))
    return err


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    robot = robots.load(args.robot)
    cases = scene(robot, args.T, args.tasks)
    jit = (not args.no_ipopt) and registry.ipopt_available() and ipopt.jit_available()
    rows, ratios, eval_ratios = [], [], []
    for i, (preset, p, prior, composed, po) in enumerate(cases):
        moved = p + torch.tensor([[0.0, 0.03, 0.0]], dtype=F64)
        t_v, r_v, it_v = _per_iteration(preset, moved, prior, args.repeats, engine="compiled")
        t_o, r_o, it_o = _per_iteration(composed, po, prior, args.repeats, engine="compiled")
        e_v = E.evaluation_seconds(preset.kernel_form(moved), prior)
        e_o = E.evaluation_seconds(composed.kernel_form(po), prior)
        t_torch = ta.solve(composed, po, prior, engine="torch")
        row = [i, f"{1e3 * t_v:.2f} ({int(r_v.iterations[0])})", f"{1e3 * t_o:.2f} ({int(r_o.iterations[0])})",
               f"{1e3 * it_v:.3f}", f"{1e3 * it_o:.3f}", f"{it_o / it_v:.2f}x", _per(r_v), _per(r_o),
               f"{1e6 * e_v:.0f}", f"{1e6 * e_o:.0f}",
               f"{1e3 * t_torch.seconds:.0f}"]
        if jit:
            opts = dict(ipopt.JIT)
            ta.solve(composed, po, prior, method="ipopt", options=opts)  # build once
            t_ip, r_ip = _median_call(lambda: ta.solve(composed, po, prior, method="ipopt", options=opts),
                                      max(1, args.repeats // 2))
            gap = float((r_o.cost - r_ip.cost) / r_ip.cost)
            row += [f"{1e3 * t_ip:.2f}", f"{t_o / t_ip:.2f}x", f"{gap:+.1e}"]
        row += [f"{float(composed.clearance(prior, po)):+.3f}", f"{float(composed.clearance(r_o.xi, po)):+.4f}",
                r_o.status[0]]
        rows.append(row)
        ratios.append(it_o / it_v)
        eval_ratios.append(e_o / e_v)
    head = ["task", "ViaPoint ms (iters)", "+obstacle ms (iters)", "ViaPoint ms/iter", "+obstacle ms/iter",
            "iter ratio", "ViaPoint factorisations/iter", "+obstacle factorisations/iter", "ViaPoint eval us",
            "+obstacle eval us", "torch engine ms"]
    if jit:
        head += ["IPOPT-jit ms", "ours / IPOPT", "cost gap vs IPOPT"]
    head += ["prior clearance m", "clearance m", "status"]
    print(f"Via point around a sphere obstacle, {args.robot}, T={args.T}, B=1, float64, one thread "
          f"(medians of {args.repeats} calls after a warm-up; compiled engine unless said)")
    print(table(head, rows))
    print(f"\ntime per Newton iteration, composed with the obstacle / ViaPoint preset: median "
          f"{statistics.median(ratios):.2f}x, at most {max(ratios):.2f}x (target <= 1.5x); evaluation "
          f"median {statistics.median(eval_ratios):.2f}x")
    preset, p, prior, composed, po = cases[0]
    solved = ta.solve(composed, po, prior, tol=1e-10).xi
    moved = po.clone()
    moved[0, 3:6] += torch.tensor([0.0, 0.03, 0.0], dtype=F64)
    resolved = ta.solve(composed, moved, solved, tol=1e-10)
    exact = ta.adapt(composed, solved, po, moved, variant="exact")
    paper = ta.adapt(composed, solved, po, moved)
    print(f"task 0: layer gradient in the obstacle centre vs central differences of re-solves: largest "
          f"relative error {_gradient_check(composed, po, solved):.1e} (target <= 1e-4)")
    print(f"task 0: obstacle moved 3 cm: exact adaptation cost - re-solve cost = "
          f"{float(exact.cost - resolved.cost):+.1e} (relative {float((exact.cost - resolved.cost) / resolved.cost):+.1e},"
          f" target within 1e-6), {exact.stop_reason[0]}, {exact.seconds * 1e3:.2f} ms; the faithful Algorithm 1: "
          f"cost {float(paper.cost):.4f} vs {float(resolved.cost):.4f}, {paper.stop_reason[0]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
