"""``python -m experiments bench-solve``: warm re-solves by Newton, IPOPT and SLSQP, in one run.

On the reproduction's data sets (``--data``, one ``.npz`` per benchmark): every perturbation of a
band is re-solved warm from its prior by IPOPT (CasADi, exact Hessian; one problem at a time;
with interpreted and with JIT-compiled CasADi functions), by our Newton on each engine (compiled
and torch) one problem at a time (B=1) and as one batch, and by SciPy SLSQP on a small sample.
"Best" is the lower of the Newton and IPOPT costs; a solve has converged when its projected
gradient is <= 1e-8 and its cost within 1e-8 (relative) of the best.

Cold solves (``--cold N``): N fresh start / goal pairs drawn as the priors are
(:func:`experiments.sampling.endpoints`), each benchmark's problem solved from the straight
line between them by Newton (B=1 and batched, at most 100 iterations) and by IPOPT from the
same line with its own cold-start settings (:data:`torch_argmin.ipopt.COLD_START`).
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

import robots
import torch_argmin as ta

from torch_argmin import ipopt
from torch_argmin.ipopt import COLD_START

from . import _cli, datasets, registry, sampling
from ._files import FileError
from ._timing import table


def _one_at_a_time(problem, p, xi, **kw):
    """Each problem solved alone (after one untimed warm-up call); returns (results, seconds per
    problem)."""
    ta.solve(problem.take(torch.tensor([0])), p[:1], xi[:1], **kw)
    out, secs = [], []
    for i in range(xi.shape[0]):
        idx = torch.tensor([i])
        r = ta.solve(problem.take(idx), p[idx], xi[idx], **kw)
        out.append(r)
        secs.append(r.seconds)
    return out, secs


def _cat(results, field):
    return torch.cat([getattr(r, field) for r in results])


def _good(res_cost, res_pg, best):
    return (res_pg <= 1e-8) & ((res_cost - best) <= 1e-8 * best.abs())


def _share(k: int, n: int) -> str:
    return f"{100 * k / n:.1f} %"


def _within(ok, iterations, cap: int) -> str:
    """The share of ``ok (n,)`` reached within ``cap`` iterations, with the limit said."""
    return f"{_share(int((ok & (iterations <= cap)).sum()), ok.numel())} (within {cap})"


def _ipopt_runs(prob, p, xi0, ipopt_options, jit: bool) -> dict:
    """IPOPT one problem at a time: interpreted CasADi functions and, with ``jit`` (and a C
    compiler), CasADi's compiled ones (built once, before the timed calls)."""
    one = torch.tensor([0])
    variants = {"interpreted": dict(ipopt_options or {})}
    if jit and ipopt.jit_available():
        variants["jit"] = dict(ipopt_options or {}, **ipopt.JIT)
    out = {}
    for name, opts in variants.items():
        ta.solve(prob.take(one), p[:1], xi0[:1], method="ipopt", options=opts)  # build the NLP once
        out[name] = ta.solve(prob, p, xi0, method="ipopt", options=opts)
    return out


def _compare(prob, p, xi0, ipopt_options=None, jit: bool = True):
    """IPOPT (one problem at a time; interpreted and JIT), Newton B=1 and Newton batched on each
    engine from ``xi0``, with what the tables need: the results, the seconds per problem and of
    the batch, the best cost, and which solves reached it. ``ip`` is the faster IPOPT (by its
    median), which the ratios use."""
    ips = _ipopt_runs(prob, p, xi0, ipopt_options, jit)
    ip = min(ips.values(), key=lambda r: statistics.median(r.info["solver_seconds"]))
    nw1, nw1_s, nwb, tb = {}, {}, {}, {}
    for engine in ta.modes.ENGINES[1:]:  # compiled, torch
        nw1[engine], nw1_s[engine] = _one_at_a_time(prob, p, xi0, engine=engine)
        t0 = time.perf_counter()
        nwb[engine] = ta.solve(prob, p, xi0, engine=engine)
        tb[engine] = time.perf_counter() - t0
    best = ip.cost
    for r in ips.values():
        best = torch.minimum(best, r.cost)
    for engine in nw1:
        best = torch.minimum(best, torch.minimum(nwb[engine].cost, _cat(nw1[engine], "cost")))
    c = dict(ips=ips, ip=ip, ip_s=ip.info["solver_seconds"], nw1=nw1["compiled"], nw1_s=nw1_s["compiled"],
             nwb=nwb["compiled"], tb=tb["compiled"], best=best, engines=(nw1, nw1_s, nwb, tb),
             ip_ok=(ip.cost - best) <= 1e-8 * best.abs(),  # an interior point: judged on its cost
             nw1_ok=_good(_cat(nw1["compiled"], "cost"), _cat(nw1["compiled"], "projected_gradient"), best),
             nwb_ok=_good(nwb["compiled"].cost, nwb["compiled"].projected_gradient, best),
             worse=int((nwb["compiled"].cost > ip.cost * (1 + 1e-8) + 1e-12).sum()),
             nw1_iters=_cat(nw1["compiled"], "iterations"))
    return c


def _per_iteration_ms(seconds, iterations) -> float:
    """Median over problems of seconds per iteration, in ms (problems with no iteration left out)."""
    vals = [1e3 * s / int(i) for s, i in zip(seconds, iterations) if int(i) > 0]
    return statistics.median(vals) if vals else float("nan")


def engine_rows(bench: str, band: str, prob, p, xi0, c: dict) -> list:
    """Both Newton engines and both IPOPTs side by side on one band: per problem at B=1, per
    iteration, per problem batched; whether the engines took the same iterations, and how far
    apart their converged solutions are; the compiled evaluation alone."""
    nw1, nw1_s, nwb, tb = c["engines"]
    n = xi0.shape[0]
    it_c, it_t = _cat(nw1["compiled"], "iterations"), _cat(nw1["torch"], "iterations")
    conv = _cat(nw1["torch"], "converged") & _cat(nw1["compiled"], "converged")
    dx = (_cat(nw1["compiled"], "xi") - _cat(nw1["torch"], "xi"))[conv].abs()
    ips = c["ips"]
    ip_cells = []
    for name in ("interpreted", "jit"):
        r = ips.get(name)
        ip_cells += ["-", "-"] if r is None else [
            f"{1e3 * statistics.median(r.info['solver_seconds']):.2f}",
            f"{_per_iteration_ms(r.info['solver_seconds'], r.iterations):.3f}"]
    form = prob.take(torch.tensor([0])).kernel_form(p[:1])
    eval_us = 1e6 * ta.engine.evaluation_seconds(form, xi0[:1])
    return [bench, band, n, *ip_cells,
            f"{1e3 * statistics.median(nw1_s['compiled']):.2f}", f"{_per_iteration_ms(nw1_s['compiled'], it_c):.3f}",
            f"{1e3 * statistics.median(nw1_s['torch']):.2f}", f"{_per_iteration_ms(nw1_s['torch'], it_t):.3f}",
            f"{1e3 * tb['compiled'] / n:.2f}", f"{1e3 * tb['torch'] / n:.2f}",
            f"{int((it_c == it_t).sum())}/{n}", f"{float(dx.max()) if dx.numel() else 0.0:.1e}", f"{eval_us:.0f}"]


ENGINE_HEADERS = ["benchmark", "band", "n", "IPOPT ms", "IPOPT ms/iter", "IPOPT-JIT ms", "IPOPT-JIT ms/iter",
                  "compiled B=1 ms", "compiled ms/iter", "torch B=1 ms", "torch ms/iter",
                  "compiled batched ms/problem", "torch batched ms/problem", "same iterations",
                  "max |xi diff| (converged)", "compiled evaluation us"]


def run_cold(robot, n: int, seed: int = 0, T: int = 50, bounds: str = "paper") -> tuple[list, list]:
    """Cold solves of ``n`` fresh tasks per benchmark from the straight line (see the module
    docstring): a table row and a target row per benchmark."""
    qs, qg = sampling.endpoints(robot, n, seed, bounds)
    rows, ratio_rows = [], []
    for bench in datasets.BENCHMARKS:
        prob, p, line, _ = registry.task_problem(bench, robot, qs, qg, T, bounds)
        c = _compare(prob, p, line, COLD_START, jit=False)
        ip_med, nw1_med = statistics.median(c["ip_s"]), statistics.median(c["nw1_s"])
        ok = int(c["nw1_ok"].sum())  # Newton stops at 100 iterations: converged means within 100
        rows.append([bench, n, f"{ip_med * 1e3:.1f}", f"{float(c['ip'].iterations.double().median()):.0f}",
                     f"{int(c['ip_ok'].sum())}/{n}", f"{nw1_med * 1e3:.1f}",
                     f"{float(c['nw1_iters'].double().median()):.0f}", int(c["nw1_iters"].max()), f"{ok}/{n}",
                     f"{c['tb']:.2f}", f"{c['tb'] / n * 1e3:.1f}", f"{int(c['nwb_ok'].sum())}/{n}", c["worse"]])
        ratio_rows.append([bench, "cold", f"{nw1_med / ip_med:.2f}", f"{ip_med / (c['tb'] / n):.1f}",
                           f"{_share(ok, n)} (within 100)", _share(c["worse"], n),
                           _within(c["ip_ok"], c["ip"].iterations, 100)])
    return rows, ratio_rows


def run(data: Path, bands, slsqp: int, limit: int | None = None, jit: bool = True,
        found: dict | None = None) -> tuple[list, list, list]:
    """The tables' rows; ``found``: the data sets by benchmark where the caller has loaded them."""
    rows, ratio_rows, eng_rows = [], [], []
    for bench in datasets.BENCHMARKS:
        path = Path(data) / f"{bench}.npz"
        ds = datasets.load(path) if found is None else found[bench]
        robot = robots.load(ds.robot)  # the arm the data set was drawn for
        for band in bands:
            if band not in ds.bands:
                raise FileError(f"{path}: has no {band!r} band (it has {sorted(ds.bands)}); choose --bands "
                                "among those, or add the band with `python -m experiments reproduce`")
            prob, xi_prior, _, p_target = ds.inputs(band, robot)
            if limit:
                idx = torch.arange(min(limit, xi_prior.shape[0]))
                prob, xi_prior, p_target = prob.take(idx), xi_prior[idx], p_target[idx]
            n = xi_prior.shape[0]
            c = _compare(prob, p_target, xi_prior, jit=jit)
            eng_rows.append(engine_rows(bench, band, prob, p_target, xi_prior, c))
            ip, ip_s, nw1, nw1_s, tb, best = c["ip"], c["ip_s"], c["nw1"], c["nw1_s"], c["tb"], c["best"]
            ip_ok, nw1_ok, nwb_ok, worse = c["ip_ok"], c["nw1_ok"], c["nwb_ok"], c["worse"]
            sl = [ta.solve(prob.take(torch.tensor([i])), p_target[i:i + 1], xi_prior[i:i + 1], method="slsqp")
                  for i in range(min(slsqp, n))]
            sl_s = statistics.median([r.seconds for r in sl]) if sl else float("nan")
            sl_gap = max(float((r.cost[0] - best[i]) / best[i].abs()) for i, r in enumerate(sl)) if sl else float("nan")
            sl_it = statistics.median(int(r.iterations[0]) for r in sl) if sl else float("nan")
            # judged on its cost, as IPOPT is (SLSQP stops on its own criterion, not on the projected gradient)
            sl_ok = sum(bool(r.cost[0] - best[i] <= 1e-8 * best[i].abs()) for i, r in enumerate(sl))
            ip_med, nw1_med = statistics.median(ip_s), statistics.median(nw1_s)
            it30 = int((c["nw1_iters"] <= 30).sum())
            rows.append([bench, band, n,
                         f"{ip_med * 1e3:.1f}", f"{float(ip.iterations.double().median()):.0f}",
                         f"{int(ip_ok.sum())}/{n}",
                         f"{nw1_med * 1e3:.1f}", f"{statistics.median(r.iterations.item() for r in nw1):.0f}",
                         f"{int(nw1_ok.sum())}/{n}", f"{it30}/{n}",
                         f"{tb:.2f}", f"{tb / n * 1e3:.1f}", f"{int(nwb_ok.sum())}/{n}", worse,
                         f"{sl_s:.1f}" if sl else "-", f"{sl_it:.0f}" if sl else "-", f"{sl_ok}/{len(sl)}" if sl else "-",
                         f"{sl_gap:+.1e}" if sl else "-"])
            ratio_rows.append([bench, band, f"{nw1_med / ip_med:.2f}", f"{ip_med / (tb / n):.1f}",
                               _within(nw1_ok, c["nw1_iters"], 30), _share(worse, n),
                               _within(ip_ok, ip.iterations, 30)])
    return rows, ratio_rows, eng_rows


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments bench-solve``."""
    ap = argparse.ArgumentParser(prog="python -m experiments bench-solve",
                                 description="Warm re-solves: IPOPT vs Newton (B=1 and batched) vs SLSQP.")
    ap.add_argument("--data", type=_cli.path, default=Path("results/full/data"),
                    help="folder with the reproduction's data sets, one <benchmark>.npz per benchmark "
                         "(default results/full/data)")
    ap.add_argument("--bands", action=_cli.Extend, type=_cli.names(datasets.BANDS, "band"), default=["medium", "xlarge"],
                    help="comma-separated (or repeated) bands to re-solve (default: medium,xlarge)")
    ap.add_argument("--slsqp", type=_cli.nonnegative_int, default=2,
                    help="SLSQP re-solves per band (one problem each), >= 0 (default 2)")
    ap.add_argument("--limit", type=_cli.positive_int, default=None,
                    help="use only the first N perturbations of a band, >= 1 (default: all)")
    ap.add_argument("--no-jit", dest="jit", action="store_false",
                    help="skip IPOPT with CasADi's compiled functions (about 45 s of C compilation per benchmark)")
    ap.add_argument("--cold", type=_cli.nonnegative_int, default=60,
                    help="fresh tasks per benchmark solved cold from the straight line, >= 0 (default 60; "
                         "0 skips them)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    args.bands = list(dict.fromkeys(args.bands))  # a band given twice is re-solved once
    found = _cli.data_sets(ap, args.data, datasets.BENCHMARKS, args.bands)
    rows, ratios, eng_rows = run(args.data, args.bands, args.slsqp, args.limit, args.jit, found)
    print(f"Warm re-solves from the prior (the data sets' arm and T), float64, {torch.get_num_threads()} torch thread(s). "
          "IPOPT: its own call time, median over the band, the faster of interpreted and JIT CasADi functions; "
          "Newton (the compiled engine) B=1: median over the band; batched: one call "
          "for the whole band. ok = projected gradient <= 1e-8 and cost within 1e-8 of the best found (IPOPT, an "
          "interior-point method that stays off the bounds: its cost only; SLSQP, on a sample of the band: its "
          "cost only, its median iterations and its worst cost above the best).")
    print(table(["benchmark", "band", "n", "IPOPT ms", "IPOPT iters", "IPOPT ok", "Newton B=1 ms",
                 "Newton iters", "Newton ok", "<= 30 iters", "batched s", "batched ms/problem", "batched ok",
                 "Newton worse than IPOPT", "SLSQP s", "SLSQP iters", "SLSQP at best", "SLSQP worst cost vs best"],
                rows))
    print()
    print("Engines side by side (medians over the band; per iteration: each problem's time over its iterations). "
          "IPOPT-JIT: CasADi's functions compiled to C. Same iterations: problems where the compiled and the torch "
          "engine took as many Newton iterations; the compiled evaluation (cost, gradient, Hessian blocks) of one "
          "prior, timed inside compiled code.")
    print(table(ENGINE_HEADERS, eng_rows))
    if args.cold:
        robot = robots.load(found[datasets.BENCHMARKS[0]].robot)
        cold_rows, cold_ratios = run_cold(robot, args.cold)
        ratios += cold_ratios
        print()
        print(f"Cold solves from the straight line: {args.cold} fresh tasks per benchmark ({robot.name}, T=50, drawn "
              "as the priors are), IPOPT with its cold-start settings (mu_init 0.1, no warm start), Newton "
              "at most 100 iterations.")
        print(table(["benchmark", "n", "IPOPT ms", "IPOPT iters", "IPOPT ok", "Newton B=1 ms", "Newton iters",
                     "Newton max iters", "Newton ok", "batched s", "batched ms/problem", "batched ok",
                     "Newton worse than IPOPT"], cold_rows))
    print()
    print("Targets: Newton B=1 <= 0.5x IPOPT's median; batched per problem <= IPOPT's median / 8 (the ratio >= 8); "
          "converged >= 99.5 % (warm: within 30 iterations, cold: within 100); a worse optimum than IPOPT's <= 1 %. "
          "The last column: IPOPT's share at the best cost within the same number of its own iterations (judged on "
          "its cost only, as in the first table; context for the convergence target, not a target).")
    print(table(["benchmark", "band", "Newton B=1 / IPOPT", "IPOPT / batched per problem", "Newton converged",
                 "Newton worse than IPOPT", "IPOPT converged"], ratios))
    return 0
