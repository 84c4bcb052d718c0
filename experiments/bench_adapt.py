"""``python -m experiments bench-adapt``: Algorithm 1 latency and throughput vs re-solves, in one run."""
from __future__ import annotations

import argparse

import torch

import robots
import torch_argmin as ta

from . import datasets
from ._timing import median_time, table
from .bench_solve import band_batch

VARIANTS = {"paper": dict(select="min-cost", bounds="ignore", polish=0),
            "active+polish1": dict(select="min-cost", bounds="active", polish=1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments bench-adapt")
    ap.add_argument("--batch", type=int, default=180)
    ap.add_argument("--band", default="medium", choices=list(datasets.BANDS))
    ap.add_argument("--slsqp", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--profile", action="store_true", help="print where the batched time goes")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    robot = robots.load("panda")
    rows = []
    for bench in datasets.BENCHMARKS:
        prob, xi_prior, p_prior, p_target = band_batch(bench, args.band, robot, args.batch)
        newton = ta.solve(prob, p_target, xi_prior)
        slsqp = [ta.solve(prob.take(torch.tensor([i])), p_target[i:i + 1], xi_prior[i:i + 1], method="slsqp",
                          max_iters=600).seconds for i in range(args.slsqp)]
        t_slsqp = sum(slsqp) / max(len(slsqp), 1)
        for name, opts in VARIANTS.items():
            one = torch.tensor([0])
            t1 = median_time(lambda: ta.adapt(prob.take(one), xi_prior[one], p_prior[one], p_target[one], **opts),
                             args.repeats)
            res = ta.adapt(prob, xi_prior, p_prior, p_target, **opts)
            if args.profile and name == "paper":
                import cProfile
                import pstats

                pr = cProfile.Profile()
                pr.enable()
                ta.adapt(prob, xi_prior, p_prior, p_target, **opts)
                pr.disable()
                print(f"--- {bench}: where the batched adaptation's time goes")
                pstats.Stats(pr).sort_stats("tottime").print_stats(12)
            tb = res.seconds
            per = tb / args.batch
            rows.append([bench, name, f"{t1 * 1e3:.1f}", f"{tb:.2f}", f"{per * 1e3:.2f}",
                         f"{float(res.iterations.double().mean()):.1f}", f"{newton.seconds:.2f}",
                         f"{t_slsqp:.1f}", f"{t_slsqp / t1:.0f}x", f"{t_slsqp / per:.0f}x",
                         f"{newton.seconds / tb:.1f}x"])
    print(f"Algorithm 1 on {args.batch} {args.band}-band perturbations (6 priors), Panda, T=50, float64, "
          f"{torch.get_num_threads()} torch threads. B=1: median of {args.repeats} after a warm-up; "
          f"SLSQP: mean of {args.slsqp} warm re-solves (maxiter 600)")
    print(table(["benchmark", "variant", "B=1 ms", f"B={args.batch} s", "ms/adaptation", "mean iters",
                 f"Newton re-solve B={args.batch} s", "SLSQP s/problem", "SLSQP / B=1", "SLSQP / batched",
                 "Newton / batched adapt"], rows))
    return 0
