"""``python -m experiments learn-weights``: recover hidden cost weights from demonstrations.

The classic use of a differentiable argmin (inverse optimal control): demonstrations are optimal
trajectories of the via-point problem (B) for several via points under *hidden* weights of the
orientation, position and acceleration terms (``rho_o``, ``rho_x``, ``rho_a``). Starting from the
paper's weights, the weights are learned by gradient descent on the trajectory error
``mean |xi*(weights) - xi_demo|^2``, with gradients through :class:`torch_argmin.ArgminLayer`
with respect to the weights (implicit backward, no unrolled solver): the layer is built once and
each step's weights go with the call (``layer(p, warm, params={"weight:rho_o": ...})``, fresh
tensors of the log-weights; the weights given as ``nn.Parameter`` objects instead, an optimizer over
``layer.parameters()`` learns them directly, as the README shows). A common scale of all
weights leaves the optimum unchanged, so the learned weights are log-ratios to a fixed one
(``rho_j``, kept at the paper's value).
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import robots
import torch_argmin as ta
from torch_argmin.tasks import orient
from torch_argmin.trajectory import PAPER_SMOOTHNESS

from . import _cli, registry

LEARNED = ("rho_o", "rho_x", "rho_a")
PAPER = {"rho_o": 1000.0, "rho_x": 1000.0, "rho_a": PAPER_SMOOTHNESS["rho_a"]}  # the start
HIDDEN = {"rho_o": 200.0, "rho_x": 4000.0, "rho_a": 3000.0}  # what the demonstrations used


@dataclass
class WeightsResult:
    """Per step: ``losses`` (trajectory error, rad^2 per joint and way-point) and ``weights``
    (name -> value); ``hidden``: the weights the demonstrations used; ``seconds``."""

    losses: list
    weights: list
    hidden: dict
    seconds: float

    def errors(self, step: int = -1) -> dict:
        """``|log(learned / hidden)|`` per weight at ``step`` (0: both equal)."""
        return {k: abs(math.log(self.weights[step][k] / self.hidden[k])) for k in self.hidden}


def _tasks(robot, T: int, n: int, seed: int):
    """One start and goal on the target orientation and ``n`` via points around the straight line's
    middle: the problem (its via point is the parameter), the via points, the straight line."""
    g = torch.Generator().manual_seed(seed)
    mid_range = 0.5 * (robot.lower + robot.upper)
    q = mid_range + 0.25 * (robot.upper - robot.lower) * (torch.rand(2, robot.dof, generator=g, dtype=robot.dtype) - 0.5)
    q, _ = orient(robot, q, tol=1e-8)
    _, p_line, line, ctx = registry.task_problem("via-point", robot, q[:1], q[1:], T)
    shift = 0.08 * (torch.rand(n, 3, generator=g, dtype=robot.dtype) - 0.5)
    return ctx, p_line + shift, line.expand(n, T, robot.dof).clone()


def _problem(robot, T: int, ctx: dict, weights: dict):
    return registry.context_problem("via-point", robot, T, "urdf", ctx, **weights)


def learn(T: int = 20, demos: int = 8, steps: int = 150, lr: float = 0.15, seed: int = 0,
          hidden: dict | None = None, log=print, every: int = 10) -> WeightsResult:
    """Demonstrations under ``hidden`` weights, then ``steps`` of Adam on the log-weights."""
    hidden = dict(HIDDEN if hidden is None else hidden)
    robot = robots.load("panda")
    ctx, p, line = _tasks(robot, T, demos, seed)
    demo = ta.solve(_problem(robot, T, ctx, hidden), p, line, tol=1e-10)
    if not bool(demo.converged.all()):
        raise RuntimeError(f"demonstrations did not converge: {demo.status}")
    xi_demo = demo.xi
    log_w = torch.tensor([math.log(PAPER[k]) for k in LEARNED], dtype=robot.dtype, requires_grad=True)
    opt = torch.optim.Adam([log_w], lr=lr)
    problem = _problem(robot, T, ctx, PAPER)  # built once: the weights of each step go with the call
    layer = ta.ArgminLayer(problem, tol=1e-10, max_iters=100)
    warm = ta.solve(problem, p, line, tol=1e-10).xi
    losses, history = [], []
    t0 = time.perf_counter()
    for step in range(steps + 1):
        weights = dict(zip(LEARNED, log_w.exp().unbind()))  # fresh tensors each step, by name
        history.append({k: float(v.detach()) for k, v in weights.items()})
        xi = layer(p, warm, params={f"weight:{k}": w for k, w in weights.items()})
        loss = (xi - xi_demo).square().mean()
        losses.append(float(loss.detach()))
        if log and (step % every == 0 or step == steps):
            log(f"step {step:3d}  loss {losses[-1]:.3e}  " + "  ".join(f"{k} {history[-1][k]:8.1f}" for k in LEARNED))
        if step == steps:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
        warm = xi.detach()
    return WeightsResult(losses, history, hidden, time.perf_counter() - t0)


def figure(result: WeightsResult, path: Path) -> Path:
    """The weights (log scale, hidden ones dashed) and the trajectory loss per step."""
    from . import figures  # (headless matplotlib)

    plt = figures.plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, k in enumerate(LEARNED):
        a.plot([w[k] for w in result.weights], color=f"C{i}", label=f"{k} learned")
        a.axhline(result.hidden[k], color=f"C{i}", ls="--", lw=0.8, label=f"{k} hidden")
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_ylabel("weight (rho_j fixed at the paper's value)")
    a.legend(fontsize=7)
    b.plot(result.losses)
    b.set_yscale("log")
    b.set_xlabel("step")
    b.set_ylabel("trajectory error, mean squared (rad^2)")
    fig.suptitle("Recovering hidden cost weights of the via-point problem through ArgminLayer")
    return figures.save(fig, path)


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments learn-weights``."""
    ap = argparse.ArgumentParser(prog="python -m experiments learn-weights", description=__doc__.split("\n\n")[0])
    ap.add_argument("--T", type=_cli.int_range(4), default=20, help="way-points per trajectory, >= 4 (default 20)")
    ap.add_argument("--demos", type=_cli.positive_int, default=8, help="demonstrations (via points), >= 1 (default 8)")
    ap.add_argument("--steps", type=_cli.positive_int, default=150, help="Adam steps on the log-weights, >= 1 (default 150)")
    ap.add_argument("--seed", type=_cli.seed, default=0, help="seed of the tasks (default 0)")
    ap.add_argument("--figure", type=_cli.path, default=Path("results/learn-weights.png"),
                    help="where the figure goes (default results/learn-weights.png)")
    return ap


OUTPUT_FLAG = "--figure"


def outputs(args) -> list:
    """Every file the command writes: its figure."""
    return [args.figure]


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    _cli.check_output_files(ap, OUTPUT_FLAG, outputs(args))
    r = learn(args.T, args.demos, args.steps, seed=args.seed)
    err = r.errors()
    print(f"{len(r.losses) - 1} steps in {r.seconds:.1f} s; loss {r.losses[0]:.3e} -> {r.losses[-1]:.3e}")
    for k in LEARNED:
        print(f"  {k}: start {PAPER[k]:.0f}, learned {r.weights[-1][k]:.1f}, hidden {r.hidden[k]:.0f} "
              f"(factor {math.exp(err[k]):.3f} from it)")
    print(f"figure: {figure(r, args.figure)}")
    return 0
