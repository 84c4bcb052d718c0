"""``python -m experiments bench-hessian``: dense vs structured Hessian + solve, side by side."""
from __future__ import annotations

import argparse
import time

import torch

import robots
from torch_argmin import derivatives

from . import _cli
from ._problems import BENCHMARKS, make_problem
from ._timing import median_time, table


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments bench-hessian``."""
    ap = argparse.ArgumentParser(prog="python -m experiments bench-hessian", description=__doc__)
    ap.add_argument("--batch", type=_cli.positive_int, default=180, help="problems per benchmark, >= 1 (default 180)")
    ap.add_argument("--dense-chunk", type=_cli.positive_int, default=12,
                    help="problems per dense Hessian call, >= 1 (default 12)")
    ap.add_argument("--repeats", type=_cli.positive_int, default=3,
                    help="timed calls of the structured path (the median is reported), >= 1 (default 3)")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    robot = robots.load("panda")
    rows = []
    for name in BENCHMARKS:
        prob, p, xi = make_problem(name, robot, args.batch)
        rhs = torch.randn(args.batch, xi[0].numel(), dtype=xi.dtype)

        def structured():
            h = derivatives.hessian(prob, xi, p, method="structured")
            return h, h.factor().solve(rhs)

        t_s = median_time(structured, args.repeats)
        t_h = median_time(lambda: derivatives.hessian(prob, xi, p, method="structured"), args.repeats)
        h_s, x_s = structured()
        f_s = h_s.factor()

        t0 = time.perf_counter()  # the dense path, once (it is slow), in chunks of problems
        xs = []
        for i in range(0, args.batch, args.dense_chunk):
            sl = slice(i, i + args.dense_chunk)
            idx = torch.arange(args.batch)[sl]
            h_d = derivatives.hessian(prob.take(idx), xi[sl], p[sl], method="dense")
            # the same damping as the structured factor, so that the two solves are comparable
            xs.append(h_d.factor(damping=f_s.damping[sl]).solve(rhs[sl]))
        t_d = time.perf_counter() - t0
        x_d = torch.cat(xs)
        agree = ((x_s - x_d).abs().max() / x_d.abs().max()).item()
        damped = int(f_s.damped.sum())
        rows.append([name, args.batch, f"{t_d:.2f}", f"{t_h * 1e3:.0f}", f"{t_s * 1e3:.0f}",
                     f"{t_d / t_s:.0f}x", f"{agree:.1e}", damped])
    print(f"Hessian + Cholesky solve, Panda, T=50 (n=350), float64; structured: median of {args.repeats} "
          "after a warm-up; dense: one run")
    print(table(["benchmark", "B", "dense total s", "structured H ms", "structured H+solve ms",
                 "speed-up", "max rel diff", "damped"], rows))
    return 0
