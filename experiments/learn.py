"""``python -m experiments learn``: train a network *through* the optimal trajectory.

A small network maps a task description (where the end effector should be at way-point
``probe``) to the via-point parameter ``p = x_via`` of a :class:`ViaPoint` problem whose via term
sits at way-point ``mid``. The loss is the distance of the *optimal* trajectory's end effector at
way-point ``probe`` to the desired point: something the cost alone does not encode. Gradients
reach the network through :class:`torch_argmin.ArgminLayer` (implicit backward).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch
from torch import nn

import robots
import torch_argmin as ta
from torch_argmin.tasks import orient

from . import _cli, registry


@dataclass
class LearnResult:
    losses: list
    first: float
    last: float
    seconds: float

    @property
    def drop(self) -> float:
        return self.first / max(self.last, 1e-300)


def _setup(robot, T: int, mid: int, probe: int, batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    mid_range = 0.5 * (robot.lower + robot.upper)
    q = mid_range + 0.25 * (robot.upper - robot.lower) * (torch.rand(2, robot.dof, generator=g, dtype=robot.dtype) - 0.5)
    q, _ = orient(robot, q, tol=1e-8)
    q_start, q_goal = q[:1], q[1:]
    prob, p_nom, line, _ = registry.task_problem("via-point", robot, q_start, q_goal, T, mid=mid)
    prior = ta.solve(prob, p_nom, line)
    # desired probe points: where the optimal trajectory's probe way-point goes for via points moved
    # by up to 8 cm, so that every task is achievable
    shift = 0.08 * (2 * torch.rand(batch, 3, generator=g, dtype=robot.dtype) - 1)
    sol = ta.solve(prob, p_nom + shift, prior.xi.expand(batch, T, robot.dof).clone())
    desired = robot.fk(sol.xi[:, probe]).position
    x_probe_nom = robot.fk(prior.xi[:, probe]).position
    return prob, prior.xi, p_nom, desired, x_probe_nom


class ViaNet(nn.Module):
    """``desired probe point (B, 3) -> x_via (B, 3)``: the nominal via point plus a small MLP."""

    def __init__(self, p_nominal, x_probe_nominal, hidden=32):
        super().__init__()
        dt = p_nominal.dtype
        self.register_buffer("p0", p_nominal.reshape(1, 3))
        self.register_buffer("x0", x_probe_nominal.reshape(1, 3))
        self.mlp = nn.Sequential(nn.Linear(3, hidden, dtype=dt), nn.Tanh(), nn.Linear(hidden, 3, dtype=dt))
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, desired):
        return self.p0 + self.mlp(10.0 * (desired - self.x0)) * 0.1


def train(T: int = 50, mid: int = 25, probe: int = 40, batch: int = 16, steps: int = 150, lr: float = 2e-2,
          seed: int = 0, log=print, every: int = 10) -> LearnResult:
    torch.manual_seed(seed)
    robot = robots.load("panda")
    prob, xi_prior, p_nom, desired, x_probe_nom = _setup(robot, T, mid, probe, batch, seed)
    net = ViaNet(p_nom, x_probe_nom)
    layer = ta.ArgminLayer(prob, tol=1e-9, max_iters=50)
    model = nn.Sequential(net, layer)  # a network, then the optimal trajectory
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    warm = xi_prior.expand(batch, T, robot.dof).clone()
    losses = []
    t0 = time.perf_counter()
    for step in range(steps):
        layer_xi0 = warm
        p = net(desired)
        xi = layer(p, layer_xi0)
        loss = (robot.fk(xi[:, probe]).position - desired).square().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        warm = xi.detach()
        losses.append(float(loss.detach()))
        if log and (step % every == 0 or step == steps - 1):
            log(f"step {step:4d}  loss {float(loss):.3e} m^2  (rms {float(loss) ** 0.5 * 100:.2f} cm)")
    del model
    return LearnResult(losses, losses[0], min(losses[-5:]), time.perf_counter() - t0)


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments learn``."""
    ap = argparse.ArgumentParser(prog="python -m experiments learn", description=__doc__)
    ap.add_argument("--T", type=_cli.int_range(4), default=50, help="way-points per trajectory, >= 4 (default 50)")
    ap.add_argument("--mid", type=_cli.nonnegative_int, default=25,
                    help="way-point of the via term, in [0, T) (default 25)")
    ap.add_argument("--probe", type=_cli.nonnegative_int, default=40,
                    help="way-point whose end effector the loss measures, in [0, T) (default 40)")
    ap.add_argument("--batch", type=_cli.positive_int, default=16, help="tasks per training step, >= 1 (default 16)")
    ap.add_argument("--steps", type=_cli.positive_int, default=150, help="training steps, >= 1 (default 150)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    for flag, value in (("--mid", args.mid), ("--probe", args.probe)):
        if value >= args.T:
            ap.error(f"{flag}: expected a way-point index in [0, {args.T}) (--T {args.T}), got {value}")
    r = train(args.T, args.mid, args.probe, args.batch, args.steps)
    print(f"loss {r.first:.3e} -> {r.last:.3e} m^2: fell {r.drop:.0f}x in {len(r.losses)} steps, {r.seconds:.0f} s")
    return 0 if r.drop >= 10 else 1
