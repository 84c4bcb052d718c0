"""``python -m experiments bench-fk``: pytorch-kinematics vs the fast FK path, side by side."""
from __future__ import annotations

import argparse

import torch

import robots

from . import _cli
from ._timing import median_time, table


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments bench-fk``."""
    ap = argparse.ArgumentParser(prog="python -m experiments bench-fk", description=__doc__)
    ap.add_argument("--robot", default="panda", choices=robots.available(), help="robot to time (default panda)")
    ap.add_argument("--sizes", action=_cli.Extend, type=_cli.int_list(1), default=[50, 9000, 180000],
                    help="comma-separated batch sizes, each >= 1 (default 50,9000,180000)")
    ap.add_argument("--repeats", type=_cli.positive_int, default=5,
                    help="timed calls per measurement (the median is reported), >= 1 (default 5)")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    torch.manual_seed(0)
    rows = []
    for dtype in (torch.float64, torch.float32):
        robot = robots.load(args.robot, dtype=dtype)
        robot.pk_chain  # build outside the timings
        for n in args.sizes:
            q = robot.lower + (robot.upper - robot.lower) * torch.rand(n, robot.dof, dtype=dtype)
            t_pk = median_time(lambda: robot.fk(q, backend="pk"), args.repeats)
            t_fast = median_time(lambda: robot.fk(q), args.repeats)
            qg = q.clone().requires_grad_(True)

            def grad_fast():
                pose = robot.fk(qg)
                torch.autograd.grad(pose.position.sum() + pose.rotation.sum(), qg)

            def grad_pk():
                pose = robot.fk(qg, backend="pk")
                torch.autograd.grad(pose.position.sum() + pose.rotation.sum(), qg)

            g_pk = median_time(grad_pk, args.repeats)
            g_fast = median_time(grad_fast, args.repeats)
            rows.append([str(dtype).replace("torch.", ""), n, f"{t_pk * 1e3:.2f}", f"{t_fast * 1e3:.2f}",
                         f"{t_pk / t_fast:.1f}x", f"{g_pk * 1e3:.2f}", f"{g_fast * 1e3:.2f}",
                         f"{g_pk / g_fast:.1f}x"])
    print(f"FK of {args.robot} (median of {args.repeats} after a warm-up, ms; pk = pytorch-kinematics "
          "with exact autograd, analytical_grad=False)")
    print(table(["dtype", "configs", "pk fk", "fast fk", "speed-up", "pk fk+grad", "fast fk+grad",
                 "speed-up"], rows))
    return 0
