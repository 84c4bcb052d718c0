"""``python -m experiments warm-start``: a learned warm start, and what it saves.

A small network ``p -> xi`` (an MLP on the normalised parameter, its output a correction of the
problem's straight line, clipped to the bounds) is trained on solved trajectories of one benchmark
(``--benchmark``, default the paper's (A): ``p = (q_0, q_m)`` says the whole task), supervised on
``--train`` tasks; then, optionally (``--fine-tune`` steps), on fresh tasks labelled by the layer's
solve started from the network's own guess (no stored data: the solver teaches the network where
it is). On ``--held-out`` tasks drawn apart, each start is solved to convergence on the compiled
engine, one task at a time (B = 1) and as one batch:

- the straight line between the task's ends (the solver's default start);
- the nearest prior: the training task's solution whose parameter is nearest;
- the network's guess (after the supervised phase, and after the fine-tuning).

Printed: Newton iterations (median, mean, largest), converged share, the median time to converge
at B = 1 and the batch's time, and whether the starts reach the same optimum. A figure
(``--figure``): the iterations and the B = 1 times per start. Then a re-planning stream whose task
jumps (the goal configuration to another held-out task's): the ``Replanner`` adapting across the
jump against a stream restarted at the jump from a solve started at the straight line and from the
network's guess (the jump's latency, its status, its cost against the re-solve's).
"""
from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

import robots
import torch_argmin as ta

from . import _cli, registry
from ._problems import make_problem
from ._timing import table

F64 = torch.float64


class WarmStartNet(nn.Module):
    """``p (B, m) -> xi (B, T, d)``: a base trajectory plus an MLP's correction of it, clipped to the
    problem's bounds (:meth:`guess`; :meth:`forward` unclipped, what the loss sees). The base: the
    problem's straight line (``initial_guess``), the MLP reading the parameter normalised by the
    training set's mean and spread; or, given the training solutions ``xi_train``, the nearest prior
    (the training solution whose parameter is nearest), the MLP also reading the parameter's offset
    from the prior's (trained leaving each task's own solution out of the lookup)."""

    def __init__(self, problem, p_train: torch.Tensor, hidden: int = 256, xi_train: torch.Tensor | None = None,
                 seed: int = 0):
        super().__init__()
        self.problem = problem  # (an nn.Module without parameters: nothing of it is learned)
        self.register_buffer("mean", p_train.mean(0))
        self.register_buffer("scale", p_train.std(0).clamp_min(1e-6))
        self.on_prior = xi_train is not None
        if self.on_prior:
            self.register_buffer("p_bank", p_train.clone())
            self.register_buffer("xi_bank", xi_train.clone())
        m, n = p_train.shape[1] * (2 if self.on_prior else 1), problem.T * problem.dof
        with torch.random.fork_rng(devices=[]):  # (the initial weights from the seed, not the global stream)
            torch.manual_seed(seed)
            self.net = nn.Sequential(nn.Linear(m, hidden, dtype=F64), nn.Tanh(), nn.Linear(hidden, hidden, dtype=F64),
                                     nn.Tanh(), nn.Linear(hidden, n, dtype=F64))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)  # the untrained network's guess is its base

    def base(self, p: torch.Tensor, leave_out: torch.Tensor | None = None) -> tuple:
        """``(base (B, T, d), the MLP's input)``; ``leave_out``: each row's own index in the bank."""
        z = (p - self.mean) / self.scale
        if not self.on_prior:
            return self.problem.initial_guess(p), z
        dist = torch.cdist(p, self.p_bank)
        if leave_out is not None:
            dist[torch.arange(p.shape[0]), leave_out] = float("inf")
        k = dist.argmin(1)
        return self.xi_bank[k], torch.cat((z, (p - self.p_bank[k]) / self.scale), 1)

    def forward(self, p: torch.Tensor, leave_out: torch.Tensor | None = None) -> torch.Tensor:
        base, z = self.base(p, leave_out)
        return base + self.net(z).reshape(base.shape)

    def guess(self, p: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.problem.clip(self(p))


BENCHMARKS = ("final-configuration", "final-position")


def tasks(robot, benchmark: str, n: int, T: int, seed: int):
    """``n`` tasks of ``benchmark`` whose parameter says the whole task: ``(problem, p (n, m), straight
    line (n, T, d))``. (A) ``final-configuration``: random oriented start and goal configurations,
    ``p = (q_0, q_m)``. (C) ``final-position``: one start (the same for every seed: the problem's
    context), goals at random oriented configurations, ``p`` the goal position (the straight line
    needs the goal configuration, which the network does not)."""
    if benchmark == "final-configuration":
        return make_problem(benchmark, robot, n, seed=seed, T=T)
    if benchmark != "final-position":
        raise ValueError(f"benchmark: expected one of {list(BENCHMARKS)}, got {benchmark!r}")
    from torch_argmin.tasks import orient

    from ._problems import random_configurations

    q0 = orient(robot, random_configurations(robot, 1, torch.Generator().manual_seed(12345)), tol=1e-6,
                max_iters=60)[0]
    q1 = orient(robot, random_configurations(robot, n, torch.Generator().manual_seed(seed)), tol=1e-6,
                max_iters=60)[0]
    problem, p, line, _ = registry.task_problem(benchmark, robot, q0.expand(n, -1), q1, T)
    problem.context["x_start"] = problem.context["x_start"][:1]  # one start for every task
    return problem, p, problem.clip(line)


def goal_columns(benchmark: str, d: int) -> slice:
    """The columns of ``p`` that say the goal (what a re-planning stream moves)."""
    return slice(d, 2 * d) if benchmark == "final-configuration" else slice(0, 3)


def train_supervised(net: WarmStartNet, p: torch.Tensor, xi: torch.Tensor, steps: int, batch: int, lr: float,
                     seed: int) -> list:
    """Adam on ``|net(p) - xi*|^2`` (mean per entry) over the solved training set; the losses."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, p.shape[0], (min(batch, p.shape[0]),), generator=g)
        loss = (net(p[idx], idx if net.on_prior else None) - xi[idx]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    return losses


def fine_tune(net: WarmStartNet, robot, benchmark: str, T: int, steps: int, batch: int, lr: float, seed: int) -> list:
    """``steps`` rounds on fresh tasks: each labelled by the layer's solve from the network's own
    guess (an ``ArgminLayer`` forward: few Newton iterations where the guess is good), then one Adam
    step on ``|net(p) - xi*|^2``; the losses."""
    layer = ta.ArgminLayer(net.problem)
    opt = torch.optim.Adam(net.net.parameters(), lr=lr)
    losses = []
    for k in range(steps):
        _, p, _ = tasks(robot, benchmark, batch, T, seed + 1000 + k)
        with torch.no_grad():
            label, res = layer(p, net.guess(p), return_info=True)
        keep = res.converged
        loss = (net(p[keep]) - label[keep]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def nearest(p_train: torch.Tensor, xi_train: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The training solutions whose parameters are nearest to each of ``p``'s rows: ``(B, T, d)``."""
    return xi_train[torch.cdist(p, p_train).argmin(1)]


@dataclass
class StartStats:
    """One start on the held-out tasks: iterations and status per task (B = 1), the B = 1 times, the
    batch's time, the costs reached."""

    iters: list
    converged: list
    seconds: list
    batch_seconds: float
    costs: torch.Tensor


def measure(problem, p: torch.Tensor, starts: dict, tol: float, repeats: int = 3) -> dict:
    """Each start (name -> ``(B, T, d)``) solved on every task: ``{name: StartStats}``. The B = 1 times
    are interleaved (task by task, every start in turn, the least of ``repeats`` calls), so that the
    machine's load falls on every start alike."""
    first = next(iter(starts.values()))
    ta.solve(problem, p[:1], first[:1], tol=tol)  # (loaded and warm)
    out = {name: StartStats([], [], [], 0.0, None) for name in starts}
    costs = {name: [] for name in starts}
    for i in range(p.shape[0]):
        for name, s in starts.items():
            best = math.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                r = ta.solve(problem, p[i:i + 1], s[i:i + 1], tol=tol)
                best = min(best, time.perf_counter() - t0)
            out[name].seconds.append(best)
            out[name].iters.append(int(r.iterations[0]))
            out[name].converged.append(bool(r.converged[0]))
            costs[name].append(r.cost[0])
    for name, s in starts.items():
        t0 = time.perf_counter()
        ta.solve(problem, p, s, tol=tol)
        out[name].batch_seconds = time.perf_counter() - t0
        out[name].costs = torch.stack(costs[name])
    return out


def _row(name: str, s: StartStats, best: torch.Tensor) -> list:
    same = ((s.costs - best) <= 1e-8 * best.abs().clamp_min(1.0)).double().mean()
    return [name, f"{statistics.median(s.iters):g}", f"{statistics.mean(s.iters):.1f}", max(s.iters),
            f"{100 * statistics.mean(s.converged):.0f}", f"{1e3 * statistics.median(s.seconds):.2f}",
            f"{1e3 * s.batch_seconds:.0f}", f"{100 * float(same):.0f}"]


def jump_stream(problem, nets: dict, p_from: torch.Tensor, p_to: torch.Tensor, line_to: torch.Tensor, goal: slice,
                steps: int, tol: float) -> list:
    """A stream of ``steps`` small moves of the goal (``p[:, goal]``, 2 mrad or 2 mm each), then a jump of the task to
    ``p_to``: the jump's update by the Replanner across it, and by restarts (a solve from the straight
    line or from the network's guess, then a new Replanner): rows ``[how, ms, status, cost - re-solve
    cost]``."""
    start = ta.solve(problem, p_from, tol=tol)
    rp = ta.Replanner(problem, start.xi, p_from, method="exact")
    p = p_from.clone()
    for _ in range(steps):
        p[:, goal] += 0.002
        rp.update(p.clone())
    best = ta.solve(problem, p_to, line_to, tol=1e-12)
    rows = []
    t0 = time.perf_counter()
    xi = rp.update(p_to)
    ms = 1e3 * (time.perf_counter() - t0)
    rows.append(["Replanner across the jump (exact)", f"{ms:.2f}", rp.last.status[0],
                 f"{float(problem.cost(xi, p_to) - best.cost[0]):+.1e}"])
    restarts = [("restart from the straight line", lambda: line_to)]
    restarts += [(f"restart from the guess of the {label}", lambda net=net: net.guess(p_to)) for label, net in nets.items()]
    for how, first in restarts:
        t0 = time.perf_counter()
        r = ta.solve(problem, p_to, first(), tol=tol)
        ta.Replanner(problem, r.xi, p_to, method="exact")
        ms = 1e3 * (time.perf_counter() - t0)
        rows.append([how, f"{ms:.2f}", r.status[0], f"{float(r.cost[0] - best.cost[0]):+.1e}"])
    return rows


def figure(stats: dict, path: Path, title: str) -> Path:
    """Newton iterations (histograms) and the B = 1 times (box plots) per start."""
    from . import figures

    plt = figures.plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    top = max(max(s.iters) for s in stats.values())
    bins = range(0, top + 2)
    for i, (name, s) in enumerate(stats.items()):
        a.hist(s.iters, bins=bins, histtype="step", lw=1.6, color=f"C{i}", label=name)
    a.set_xlabel("Newton iterations to converge")
    a.set_ylabel("held-out tasks")
    a.legend(fontsize=8)
    b.boxplot([[1e3 * t for t in s.seconds] for s in stats.values()], showfliers=True)
    b.set_xticks(range(1, len(stats) + 1), [n.replace(" (", "\n(") for n in stats], fontsize=8)
    b.set_ylabel("time to converge at B = 1 (ms)")
    b.set_yscale("log")
    fig.suptitle(f"A learned warm start on held-out tasks: {title} (compiled engine)")
    return figures.save(fig, path)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments warm-start", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="panda", choices=robots.available(), help="the arm (default: panda)")
    ap.add_argument("--benchmark", default="final-configuration", choices=list(BENCHMARKS),
                    help="the benchmark (one whose p is the whole task; default final-configuration)")
    ap.add_argument("--T", type=_cli.int_range(4, 400), default=50, help="way-points (default: the paper's 50)")
    ap.add_argument("--train", type=_cli.int_range(8), default=2048, help="solved training tasks (default 2048)")
    ap.add_argument("--held-out", type=_cli.int_range(1), default=128, help="held-out tasks (default 128)")
    ap.add_argument("--steps", type=_cli.int_range(1), default=3000, help="supervised Adam steps (default 3000)")
    ap.add_argument("--fine-tune", type=_cli.int_range(0), default=100,
                    help="fine-tuning rounds on fresh tasks labelled by the layer (default 100; 0: none)")
    ap.add_argument("--batch", type=_cli.int_range(1), default=256, help="tasks per step (default 256)")
    ap.add_argument("--stream", type=_cli.int_range(0), default=20, help="stream steps before the jump (default 20)")
    ap.add_argument("--seed", type=_cli.int_range(0), default=0, help="the tasks' seed (default 0)")
    ap.add_argument("--figure", type=_cli.path, default=Path("results/warm-start.png"),
                    help="where the figure goes (default results/warm-start.png)")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    robot = robots.load(args.robot)
    tol = None  # (the solver's default tolerance)
    t0 = time.perf_counter()
    problem, p_train, line_train = tasks(robot, args.benchmark, args.train, args.T, args.seed)
    solved = ta.solve(problem, p_train, line_train)
    keep = solved.converged
    p_train, xi_train = p_train[keep], solved.xi[keep]
    data_s = time.perf_counter() - t0
    _, p_test, line_test = tasks(robot, args.benchmark, args.held_out, args.T, args.seed + 1)
    starts = {"straight line": line_test, "nearest prior": nearest(p_train, xi_train, p_test)}
    nets, log = {}, []
    for label, bank in (("network", None), ("network on the nearest prior", xi_train)):
        net = WarmStartNet(problem, p_train, xi_train=bank, seed=args.seed)
        t0 = time.perf_counter()
        sup = train_supervised(net, p_train, xi_train, args.steps, args.batch, 3e-3, args.seed)
        log.append(f"{label}: supervised, {args.steps} Adam steps of {args.batch}, loss {sup[0]:.2e} -> {sup[-1]:.2e} "
                   f"rad^2 ({time.perf_counter() - t0:.1f} s)")
        starts[f"{label} (supervised)"] = net.guess(p_test)
        if args.fine_tune:
            t0 = time.perf_counter()
            fine = fine_tune(net, robot, args.benchmark, args.T, args.fine_tune, min(args.batch, 64), 1e-4, args.seed)
            log[-1] += (f"; fine-tuned, {args.fine_tune} rounds of {min(args.batch, 64)} fresh tasks labelled by the "
                        f"layer, loss {fine[0]:.2e} -> {fine[-1]:.2e} ({time.perf_counter() - t0:.1f} s)")
            starts[f"{label} (fine-tuned)"] = net.guess(p_test)
        nets[label] = net
    stats = measure(problem, p_test, starts, tol)
    best = torch.stack([s.costs for s in stats.values()]).amin(0)
    print(f"A learned warm start: {args.benchmark}, {args.robot}, T={args.T}, float64, one thread, compiled engine")
    print(f"training set: {p_train.shape[0]} of {args.train} tasks solved from the straight line ({data_s:.1f} s)")
    for line in log:
        print(line)
    guess_cost = {n: float(problem.cost(s, p_test).median()) for n, s in starts.items()}
    head = ["start", "Newton iters (median)", "mean", "max", "converged %", "B=1 ms (median of the least of 3)",
            f"B={args.held_out} ms", "same optimum %"]
    print(f"\n{args.held_out} held-out tasks, each start solved to convergence:")
    print(table(head, [_row(n, s, best) for n, s in stats.items()]))
    print("\nmedian cost of the start itself: " + ", ".join(f"{n} {c:.3g}" for n, c in guess_cost.items()))
    line_it = statistics.mean(stats["straight line"].iters)
    for name in [n for n in stats if n.startswith("network") or n == "nearest prior"]:
        it = statistics.mean(stats[name].iters)
        ratio = statistics.median(stats["straight line"].seconds) / statistics.median(stats[name].seconds)
        print(f"{name}: {it:.1f} Newton iterations a task on average against the straight line's {line_it:.1f} "
              f"({line_it - it:+.1f} saved); median B=1 time {ratio:.2f}x faster than from the straight line")
    if args.stream:
        goal = goal_columns(args.benchmark, robot.dof)
        p_to = p_test[:1].clone()
        p_to[:, goal] = p_test[1:2, goal]
        line_to = problem.initial_guess(p_to) if args.benchmark == "final-configuration" else line_test[1:2]
        rows = jump_stream(problem, nets, p_test[:1], p_to, line_to, goal, args.stream, tol)
        print(f"\nA re-planning stream: {args.stream} updates of the goal (2 mrad per joint or 2 mm per axis), then "
              f"the goal jumps to another held-out task's (a restart: the solve and a new Replanner):")
        print(table(["at the jump", "ms", "status", "cost - a re-solve's from the straight line"], rows))
    path = figure(stats, args.figure, f"{args.benchmark}, {args.robot}, T={args.T}")
    print(f"\nfigure: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
