"""``python -m experiments bench-solve``: Newton warm re-solves vs SciPy SLSQP, measured in one run."""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

import robots
import torch_argmin as ta

from . import datasets
from ._timing import median_time, table


def band_batch(bench: str, band: str, robot, n: int, seed: int = 0, folder="results/bench"):
    """A saved data set of ``n`` perturbations in ``band`` over 6 priors: problem, xi_prior, p_prior, p_target."""
    ds = datasets.load_or_generate(Path(folder) / f"{bench}-{band}-{n}-s{seed}.npz", bench, robot, seed, 6, n,
                                   (band,), 50, "paper", progress=print)
    d = ds.bands[band]
    prior = torch.as_tensor(d["prior"])
    as_t = lambda a: torch.as_tensor(a, dtype=robot.dtype)
    return ds.problem(robot, d["prior"]), as_t(ds.xi_prior)[prior], as_t(ds.p_prior)[prior], as_t(d["p_target"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments bench-solve")
    ap.add_argument("--batch", type=int, default=180)
    ap.add_argument("--band", default="small", choices=list(datasets.BANDS))
    ap.add_argument("--slsqp", type=int, default=1, help="SLSQP re-solves (one problem each)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    robot = robots.load("panda")
    rows = []
    for bench in datasets.BENCHMARKS:
        prob, xi_prior, _, p_target = band_batch(bench, args.band, robot, args.batch)
        one = torch.tensor([0])
        t1 = median_time(lambda: ta.solve(prob.take(one), p_target[one], xi_prior[one]), args.repeats)
        res1 = ta.solve(prob.take(one), p_target[one], xi_prior[one])
        res = ta.solve(prob, p_target, xi_prior)
        tb = res.seconds
        slsqp = [ta.solve(prob.take(torch.tensor([i])), p_target[i:i + 1], xi_prior[i:i + 1], method="slsqp",
                          max_iters=600) for i in range(args.slsqp)]
        ts = sum(r.seconds for r in slsqp) / max(len(slsqp), 1)
        gap = max(float((r.cost - res.cost[i]) / res.cost[i].abs()) for i, r in enumerate(slsqp)) if slsqp else float("nan")
        rows.append([bench, f"{t1 * 1e3:.0f}", int(res1.iterations[0]), f"{tb:.2f}", f"{tb / args.batch * 1e3:.1f}",
                     f"{int(res.converged.sum())}/{args.batch}", f"{int(res.iterations.median())}",
                     f"{ts:.1f}", f"{slsqp[0].iterations[0].item() if slsqp else '-'}",
                     f"{ts / t1:.0f}x", f"{ts / (tb / args.batch):.0f}x", f"{gap:+.1e}"])
    print(f"Warm re-solves of {args.band}-band perturbations, Panda, T=50, float64, {torch.get_num_threads()} "
          "torch threads. Newton B=1: median of {args.repeats} after a warm-up; B={args.batch}: one batched call; "
          "SLSQP: maxiter 600, exact gradient, warm start, one problem at a time".replace("{args.repeats}", str(args.repeats)).replace("{args.batch}", str(args.batch)))
    print(table(["benchmark", "Newton B=1 ms", "iters", f"Newton B={args.batch} s", "ms/problem", "converged",
                 "median iters", "SLSQP s", "SLSQP iters", "SLSQP / Newton B=1", "SLSQP / Newton batched",
                 "SLSQP cost - Newton cost (rel)"], rows))
    return 0
