"""``python -m experiments bench-adapt``: adaptation against exact re-solves, in one run.

On the reproduction's data sets (``--data``, one ``.npz`` per benchmark), every band: IPOPT
(CasADi, exact Hessian, warm from the prior, one problem at a time; interpreted and JIT-compiled
CasADi functions), our Newton re-solve, the faithful Algorithm 1 and each variant of ours
(``registry.METHODS``), each on both engines (compiled and torch), at B=1 (each of a sample of
perturbations alone) and as one batch of the whole band. The reference of the cost gap and of the
paper's three shares is the best re-solve (the lower cost of Newton and IPOPT). Prints the table,
the targets side by side, and draws one figure per benchmark: time against cost gap.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import robots
import torch_argmin as ta

from torch_argmin import ipopt as ipopt_module

from . import _cli, datasets, metrics
from ._timing import table
from .registry import EXACT, FAITHFUL, METHODS, ipopt_available

SHARES = ("orientation_gap", "residual_ratio", "smoothness_gap")


def _b1_times(fn, n: int, sample: int) -> list[float]:
    """Seconds of ``fn(i)`` for each of the first ``sample`` problems alone, after one warm-up."""
    fn(0)
    out = []
    for i in range(min(sample, n)):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def _warm_batch(fn, n: int) -> None:
    """One untimed call of ``fn(index)`` on a small batch (16 problems: the compiled engine's
    threaded batch loop), so that no timed batch pays a first call's loading or compilation."""
    fn(torch.arange(min(n, ta.engine.THREADED_FROM)))


def _row(name, b1, batch_s, n, cost, best, shares, candidates=None, per_ms=None):
    gap = ((cost - best) / best.abs()).clamp(min=0.0).numpy()
    return dict(method=name, b1_ms=1e3 * statistics.median(b1), batch_s=batch_s,
                per_ms=1e3 * batch_s / n if per_ms is None else per_ms, gap_median=float(np.median(gap)),
                within_1e6=float(np.mean(gap <= 1e-6)),
                candidates=float("nan") if candidates is None else candidates / n, **shares)


ENGINES = ("compiled", "torch")
TORCH_TAG = " [torch]"  # the methods' rows on the torch engine (the unmarked rows: the compiled one)


def bench_band(bench: str, ds, band: str, robot, sample: int, jit: bool = True) -> list[dict]:
    """One row per method on one band (see the module docstring)."""
    prob, xi_prior, p_prior, p_target = ds.inputs(band, robot)
    n = xi_prior.shape[0]
    one = lambda i: torch.tensor([i])
    rows = []
    _warm_batch(lambda idx: ta.solve(prob.take(idx), p_target[idx], xi_prior[idx], engine="compiled"), n)
    t0 = time.perf_counter()
    newton = ta.solve(prob, p_target, xi_prior, engine="compiled")
    newton_s = time.perf_counter() - t0
    best, ref = newton.cost.clone(), newton.xi.clone()
    ipopts = {}
    if ipopt_available():
        variants = {"IPOPT re-solve": None}
        if jit and ipopt_module.jit_available():
            variants["IPOPT-JIT re-solve"] = ipopt_module.JIT
        for name, opts in variants.items():
            ta.solve(prob.take(one(0)), p_target[:1], xi_prior[:1], method="ipopt", options=opts)  # build once
            ipopts[name] = r = ta.solve(prob, p_target, xi_prior, method="ipopt", options=opts)
            better = r.cost < best
            best = torch.where(better, r.cost, best)
            ref[better] = r.xi[better]

    def shares(xi):
        m = metrics.shares(metrics.compare(prob, xi, ref, p_target), percent=False)
        return {k: m[k] for k in SHARES}

    for name, r in ipopts.items():
        # one problem at a time (no batched form): its B=1 time over the same problems as the
        # others' B=1 timings, its time per problem over the whole band
        secs = r.info["solver_seconds"]
        rows.append(_row(name, secs[:sample], float("nan"), n, r.cost, best, shares(r.xi),
                         per_ms=1e3 * statistics.median(secs)))
    for engine in ENGINES:
        tag = "" if engine == "compiled" else TORCH_TAG
        b1 = _b1_times(lambda i: ta.solve(prob.take(one(i)), p_target[one(i)], xi_prior[one(i)], engine=engine),
                       n, sample)
        if engine == "compiled":
            nb = newton
        else:
            _warm_batch(lambda idx: ta.solve(prob.take(idx), p_target[idx], xi_prior[idx], engine=engine), n)
            t0 = time.perf_counter()
            nb = ta.solve(prob, p_target, xi_prior, engine=engine)
            newton_s = time.perf_counter() - t0
        rows.append(_row("Newton re-solve" + tag, b1, newton_s, n, nb.cost, best, shares(nb.xi)))
        for name, opts in METHODS.items():
            b1 = _b1_times(lambda i: ta.adapt(prob.take(one(i)), xi_prior[one(i)], p_prior[one(i)],
                                              p_target[one(i)], engine=engine, **opts), n, sample)
            _warm_batch(lambda idx: ta.adapt(prob.take(idx), xi_prior[idx], p_prior[idx], p_target[idx],
                                             engine=engine, **opts), n)
            a = ta.adapt(prob, xi_prior, p_prior, p_target, engine=engine, **opts)
            rows.append(_row(name + tag, b1, a.seconds, n, a.cost, best, shares(a.xi), a.info["candidates"]))
    for r in rows:
        r.update(benchmark=bench, band=band, n=n)
    return rows


def targets(rows: list[dict]) -> list[list]:
    """Our speed and accuracy targets (printed with the table) per (benchmark, band), measured in
    this run."""
    out = []
    cells = sorted({(r["benchmark"], r["band"]) for r in rows}, key=lambda c: (list(datasets.BENCHMARKS).index(c[0]), list(datasets.BANDS).index(c[1])))
    for bench, band in cells:
        by = {r["method"]: r for r in rows if r["benchmark"] == bench and r["band"] == band}
        ips = [by[k] for k in ("IPOPT re-solve", "IPOPT-JIT re-solve") if k in by]
        ip = min(ips, key=lambda r: r["per_ms"]) if ips else None  # the faster IPOPT
        ip_ms = ip["per_ms"] if ip else float("nan")  # the whole band's median: the batched ratios
        ip_1 = ip["b1_ms"] if ip else float("nan")  # the B=1 sample's: the B=1 ratios
        f, e = by[FAITHFUL], by[EXACT]
        out.append([bench, band, f"{ip_1:.2f} / {ip_ms:.2f}",
                    f"{f['b1_ms']:.2f} ({f['b1_ms'] / ip_1 * 3:.2f})", f"{f['batch_s']:.3f}",
                    f"{100 * e['within_1e6']:.1f}", f"{e['b1_ms']:.2f} ({e['b1_ms'] / ip_1 * 3:.2f})",
                    f"{e['per_ms']:.2f} ({e['per_ms'] / ip_ms * 5:.2f})"])
    return out


def fastest_passing(rows: list[dict], band: str = "medium") -> list[list]:
    """Our variants (not the faithful one) by B=1 time, with whether they keep orientation gap
    < 0.1 rad in >= 99 % and residual ratio < 1.2 in >= 97 % on every benchmark of ``band``."""
    out = []
    for name in METHODS:
        if name == FAITHFUL:
            continue
        rs = [r for r in rows if r["method"] == name and r["band"] == band]  # (the compiled engine's)
        if not rs:
            continue
        ok = all(r["orientation_gap"] >= 0.99 and r["residual_ratio"] >= 0.97 for r in rs)
        out.append([name, " / ".join(f"{r['b1_ms']:.2f}" for r in rs), " / ".join(f"{r['per_ms']:.2f}" for r in rs),
                    " / ".join(f"{100 * r['orientation_gap']:.1f}" for r in rs),
                    " / ".join(f"{100 * r['residual_ratio']:.1f}" for r in rs), "yes" if ok else "no",
                    max(r["b1_ms"] for r in rs)])
    out.sort(key=lambda r: (r[5] != "yes", r[6]))
    return [r[:6] for r in out]


def _nice_limits(lo: float, hi: float) -> tuple[float, float]:
    """The widest of 1, 2, 5 x 10^k at or below ``lo`` and the least at or above ``hi`` (> 0)."""
    def steps(v):
        k = np.floor(np.log10(v))
        return [m * 10.0 ** e for e in (k - 1, k, k + 1) for m in (1.0, 2.0, 5.0)]
    return max(s for s in steps(lo) if s <= lo * (1 + 1e-9)), min(s for s in steps(hi) if s >= hi * (1 - 1e-9))


def figure(rows: list[dict], bench: str, band: str, path: Path) -> Path:
    """Time per problem against the median cost gap, one point per method (B=1 filled, batched
    per problem hollow), log axes: the compiled engine's methods, the torch engine's Newton and
    faithful Algorithm 1 beside them."""
    from . import figures  # (headless matplotlib)

    plt = figures.plt
    from matplotlib import ticker as mticker

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    floor = 1e-12
    keep_torch = ("Newton re-solve" + TORCH_TAG, FAITHFUL + TORCH_TAG)  # the torch engine's reference rows
    rs = [r for r in rows if r["benchmark"] == bench and r["band"] == band
          and (not r["method"].endswith(TORCH_TAG) or r["method"] in keep_torch)]
    cmap = plt.get_cmap("tab20")
    for k, r in enumerate(rs):
        color = cmap(k % 20)
        g = max(r["gap_median"], floor)
        ax.scatter([r["b1_ms"]], [g], color=color, marker="o", label=r["method"], zorder=3)
        if np.isfinite(r["batch_s"]):
            ax.scatter([r["per_ms"]], [g], facecolors="none", edgecolors=color, marker="s", zorder=3)
            ax.plot([r["per_ms"], r["b1_ms"]], [g, g], color=color, lw=0.8, alpha=0.5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    # plain labels at 1, 2, 5 x 10^k (matplotlib's minor labels "3 x 10^0 4 x 10^0" run together)
    ax.xaxis.set_major_locator(mticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(mticker.NullFormatter())
    ax.set_xlim(*_nice_limits(*ax.get_xlim()))  # a labelled tick at each end
    ax.set_xlabel("ms per problem (filled: one at a time; hollow: the band as one batch)")
    ax.set_ylabel(f"median relative cost gap to the best re-solve (floor {floor:g})")
    ax.set_title(f"{bench}, {band} band: time vs cost gap")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return figures.save(fig, path)


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments bench-adapt``."""
    ap = argparse.ArgumentParser(prog="python -m experiments bench-adapt", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=_cli.path, default=Path("results/full/data"),
                    help="folder with the reproduction's data sets, one <benchmark>.npz per benchmark "
                         "(default results/full/data)")
    ap.add_argument("--bands", action=_cli.Extend, type=_cli.names(datasets.BANDS, "band"), default=list(datasets.BANDS),
                    help="comma-separated bands to run (default: all)")
    ap.add_argument("--benchmark", action=_cli.Extend, type=_cli.names(datasets.BENCHMARKS, "benchmark"),
                    default=list(datasets.BENCHMARKS), help="comma-separated benchmarks to run (default: all)")
    ap.add_argument("--sample", type=_cli.positive_int, default=20,
                    help="perturbations timed one at a time per band, >= 1 (default 20)")
    ap.add_argument("--no-jit", dest="jit", action="store_false",
                    help="skip IPOPT with CasADi's compiled functions (about 45 s of C compilation per benchmark)")
    ap.add_argument("--figures", type=_cli.path, default=Path("results/full/figures"),
                    help="folder for the figures time-vs-gap-<benchmark>.png (default results/full/figures)")
    ap.add_argument("--figure-band", default="medium", choices=list(datasets.BANDS),
                    help="band the figures show (default medium; drawn only when it is among --bands)")
    return ap


OUTPUT_FLAG = "--figures"


def outputs(args) -> list:
    """Every file the command writes: a figure per benchmark when ``--figure-band`` is among ``--bands``."""
    if args.figure_band not in args.bands:
        return []
    return [figure_path(args.figures, b) for b in args.benchmark]


def figure_path(folder: Path, bench: str) -> Path:
    return folder / f"time-vs-gap-{bench}.png"


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    args.bands = [b for b in datasets.BANDS if b in args.bands]  # the standard order
    args.benchmark = [b for b in datasets.BENCHMARKS if b in args.benchmark]
    _cli.check_output_files(ap, OUTPUT_FLAG, outputs(args))
    found = _cli.data_sets(ap, args.data, args.benchmark, args.bands)
    rows = []
    for bench in args.benchmark:
        ds = found[bench]
        robot = robots.load(ds.robot)  # the arm the data set was drawn for
        for band in args.bands:
            rows += bench_band(bench, ds, band, robot, args.sample, args.jit)
    print(f"Adaptation vs exact re-solves, {robot.name}, T={ds.T}, float64, {torch.get_num_threads()} torch thread(s). "
          f"Methods on the compiled engine, and on the torch engine where marked{TORCH_TAG}; IPOPT with interpreted "
          "and with JIT-compiled CasADi functions (the targets use the faster). "
          f"B=1: median over the first {args.sample} perturbations of a band, each alone (IPOPT: its own call "
          "time, median over the same perturbations; its ms/problem: median over the band); batched: the whole "
          "band in one call. Gap: relative cost above the best "
          "re-solve (Newton or IPOPT), which is also the reference of the paper's shares (orientation gap < 0.1 rad, "
          "residual ratio < 1.2, smoothness gap < 0.05). Line-search candidates/problem: trajectories whose costs "
          "Algorithm 1's line searches computed per adaptation in the batched run (each one kinematics pass over T "
          "way-points; the polishing Newton steps come on top).")
    print(table(["benchmark", "band", "method", "B=1 ms", "batched s", "batched ms/problem", "median gap",
                 "gap <= 1e-6 %", "orient. %", "residual %", "smooth. %", "line-search candidates/problem"],
                [[r["benchmark"], r["band"], r["method"], f"{r['b1_ms']:.2f}",
                  "-" if not np.isfinite(r["batch_s"]) else f"{r['batch_s']:.3f}", f"{r['per_ms']:.2f}",
                  f"{r['gap_median']:.1e}", f"{100 * r['within_1e6']:.1f}", f"{100 * r['orientation_gap']:.1f}",
                  f"{100 * r['residual_ratio']:.1f}", f"{100 * r['smoothness_gap']:.1f}",
                  "-" if not np.isfinite(r["candidates"]) else f"{r['candidates']:.1f}"] for r in rows]))
    print()
    print("Targets (ratio to the target in brackets: <= 1 meets it): faithful B=1 <= IPOPT median / 3, "
          "faithful batch <= 0.25 s; exact (alg1-exact): gap <= 1e-6 in >= 99 %, B=1 <= IPOPT median / 3, "
          "batched per problem <= IPOPT median / 5. The B=1 ratios use IPOPT's median over the same "
          f"perturbations (the first {args.sample} of the band), the batched ones its median over the band.")
    print(table(["benchmark", "band", "IPOPT median ms (B=1 sample / band)", "faithful B=1 ms", "faithful batch s",
                 "exact gap <= 1e-6 %", "exact B=1 ms", "exact batched ms/problem"], targets(rows)))
    if "medium" in args.bands:
        print()
        print("Our variants on the medium band (values per benchmark, " + " / ".join(args.benchmark)
              + "): the fastest that keeps orientation >= 99 % and residual >= 97 % on every benchmark first.")
        print(table(["variant", "B=1 ms", "batched ms/problem", "orient. %", "residual %", "passes"],
                    fastest_passing(rows)))
    if args.figure_band in args.bands:
        for bench in args.benchmark:
            print(f"figure: {figure(rows, bench, args.figure_band, figure_path(args.figures, bench))}")
    return 0
