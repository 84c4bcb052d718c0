"""``python -m experiments reproduce``: the paper's three benchmarks and ours with an obstacle
(``via-point-obstacle``), end to end (docs/design.md, section 4).

Data sets are generated from a seed and saved; every (benchmark, band) batch is run once and its
results written atomically, so a rerun after a kill continues where it stopped. Results are keyed
by their band's data, so a band added to a folder later leaves the finished bands valid. SLSQP
samples are appended one line at a time (a sample written twice counts once). The summary, the
per-perturbation CSV and the figures are rebuilt from what is on disk at the end of every run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import robots
import torch_argmin as ta

from . import _cli, datasets, registry
from ._files import atomic_write, fault_point, remove_stale_temporaries
from ._runs import RUN_VERSION, append_sample, load_run, read_samples
from .registry import METHODS, ipopt_available



def run_band(ds, band, robot, latency_samples: int) -> dict:
    """Every method on one band as one batch; returns arrays for the run file."""
    problem, xi_prior, p_prior, p_target = ds.inputs(band, robot)
    n = xi_prior.shape[0]
    out = {"key": np.array(ds.key()), "band_key": np.array(ds.band_key(band)), "run_version": np.array(RUN_VERSION),
           "n": np.array(n)}
    res = ta.solve(problem, p_target, xi_prior)  # the exact reference: warm-started Newton
    out.update({"newton/xi": res.xi.numpy(), "newton/seconds": np.array(res.seconds),
                "newton/iterations": res.iterations.numpy(), "newton/status": np.array(res.status),
                "newton/cost": res.cost.numpy()})
    if ipopt_available():  # the peer a user would pick: IPOPT, warm, one problem at a time
        r = ta.solve(problem, p_target, xi_prior, method="ipopt")
        out.update({"ipopt/cost": r.cost.numpy(), "ipopt/iterations": r.iterations.numpy(),
                    "ipopt/seconds_each": np.array(r.info["solver_seconds"]), "ipopt/status": np.array(r.status)})
    for name, opts in METHODS.items():
        a = ta.adapt(problem, xi_prior, p_prior, p_target, **opts)
        out.update({f"{name}/xi": a.xi.numpy(), f"{name}/seconds": np.array(a.seconds),
                    f"{name}/iterations": a.iterations.numpy(), f"{name}/stop": np.array(a.stop_reason),
                    f"{name}/cost": a.cost.numpy()})
        lat = []
        for i in range(min(latency_samples, n)):  # one adaptation at a time, as the paper timed it
            idx = torch.tensor([i])
            t0 = time.perf_counter()
            ta.adapt(problem.take(idx), xi_prior[idx], p_prior[idx], p_target[idx], **opts)
            lat.append(time.perf_counter() - t0)
        out[f"{name}/latency"] = np.array(lat)
    return out


def run_slsqp(ds, band, robot, index: int) -> dict:
    problem, xi_prior, _, p_target = ds.inputs(band, robot)
    idx = torch.tensor([index])
    r = ta.solve(problem.take(idx), p_target[idx], xi_prior[idx], method="slsqp", max_iters=600)
    return {"index": index, "seconds": r.seconds, "iterations": int(r.iterations[0]), "status": r.status[0],
            "cost": float(r.cost[0]), "xi": r.xi[0].reshape(-1).tolist(), "key": ds.key(),
            "band_key": ds.band_key(band)}


# sizes a run uses unless a flag gives them: a full run, and --quick (flags given explicitly win)
FULL = dict(priors=6, per_band=180, slsqp_sample=2, latency_samples=5)
QUICK = dict(priors=2, per_band=6, slsqp_sample=1, latency_samples=3)


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments reproduce``."""
    ap = argparse.ArgumentParser(prog="python -m experiments reproduce", description=__doc__)
    ap.add_argument("--benchmark", action=_cli.Extend, type=_cli.names(datasets.BENCHMARKS, "benchmark"),
                    default=list(datasets.BENCHMARKS),
                    help=f"comma-separated benchmarks to run (default: all of {', '.join(datasets.BENCHMARKS)})")
    ap.add_argument("--bands", action=_cli.Extend, type=_cli.names(datasets.BANDS, "band"), default=list(datasets.BANDS),
                    help="comma-separated bands of end-effector displacement (default: all of "
                         f"{', '.join(datasets.BANDS)}); they are drawn in this order whatever the order given, so "
                         "bands can be added to an output folder later")
    ap.add_argument("--priors", type=_cli.positive_int, default=None,
                    help=f"prior trajectories per benchmark, >= 1 (default {FULL['priors']}; {QUICK['priors']} "
                         "with --quick)")
    ap.add_argument("--per-band", type=_cli.positive_int, default=None,
                    help=f"perturbations per band, >= 1 (default {FULL['per_band']}; {QUICK['per_band']} with --quick)")
    ap.add_argument("--slsqp-sample", type=_cli.nonnegative_int, default=None,
                    help=f"SLSQP re-solves per band, >= 0 (default {FULL['slsqp_sample']}; {QUICK['slsqp_sample']} "
                         "with --quick)")
    ap.add_argument("--slsqp-bands", action=_cli.Extend, type=_cli.names(datasets.BANDS, "band"), default=None,
                    help="comma-separated bands, among --bands, that get SLSQP samples (default: all of --bands; "
                         "with --quick: medium, or the first of --bands without it)")
    ap.add_argument("--latency-samples", type=_cli.nonnegative_int, default=None,
                    help=f"adaptations timed one at a time (B=1) per band and method, >= 0 (default "
                         f"{FULL['latency_samples']}; {QUICK['latency_samples']} with --quick)")
    ap.add_argument("--robot", default="panda", choices=list(registry.ARMS),
                    help="the arm (default panda, the paper's: its bounds and target orientation; another arm "
                         "gets its URDF's limits and the orientation of its reference configuration, see "
                         "experiments/registry.py)")
    ap.add_argument("--T", type=_cli.int_range(4), default=50,
                    help="way-points per trajectory, >= 4 (default 50)")
    ap.add_argument("--direction", default="random", choices=list(datasets.DIRECTIONS),
                    help="how the via point / final position targets move: a random direction (ours) or "
                         "each coordinate by a uniform amount in the band, towards +x+y+z (the authors')")
    ap.add_argument("--seed", type=_cli.seed, default=0,
                    help=f"seed of the data sets, in [0, {_cli.SEED_MAX}] (default 0)")
    ap.add_argument("--out", type=_cli.path, default=None,
                    help="output folder (default results/full; results/quick with --quick; for another arm "
                         "than the Panda results/full-<robot>, results/quick-<robot>); a folder that already "
                         "holds results is continued")
    ap.add_argument("--quick", action="store_true",
                    help=f"a small run: {QUICK['priors']} priors x {QUICK['per_band']} perturbations per band, "
                         f"{QUICK['latency_samples']} timed adaptations, SLSQP on {QUICK['slsqp_sample']} "
                         "perturbation of the medium band, into results/quick; the sizes given explicitly "
                         "(--priors, --per-band, --slsqp-sample, --slsqp-bands, --latency-samples, --out) "
                         "win over these")
    ap.add_argument("--no-figures", action="store_true", help="write the summaries and the CSV, but no figures")
    return ap


def parse(argv):
    """The parsed command line, with the sizes filled in; an unusable value ends it (exit 2)."""
    ap = parser()
    args = ap.parse_args(argv)
    for name, value in (QUICK if args.quick else FULL).items():
        if getattr(args, name) is None:  # not given: the default of the run's size
            setattr(args, name, value)
    args.bands = [b for b in datasets.BANDS if b in args.bands]  # the order the data are drawn in
    if args.slsqp_bands is None:
        args.slsqp_bands = (["medium"] if "medium" in args.bands else args.bands[:1]) if args.quick else args.bands
    extra = [b for b in args.slsqp_bands if b not in args.bands]
    if extra:
        ap.error(f"--slsqp-bands: expected bands among --bands {args.bands}, got {extra[0]!r}")
    arm = "" if args.robot == "panda" else f"-{args.robot}"
    args.out = args.out or Path(("results/quick" if args.quick else "results/full") + arm)
    _cli.check_output_folder(ap, args.out, "--out")
    _cli.check_output_files(ap, OUTPUT_FLAG, outputs(args))
    return args


OUTPUT_FLAG = "--out"


def outputs(args) -> list:
    """Every file the reproduction writes: data sets, run files, SLSQP samples, the report's files
    and figures."""
    from . import report

    out = args.out
    files = [out / "data" / f"{b}.npz" for b in args.benchmark]
    files += [out / "runs" / f"{b}-{band}.npz" for b in args.benchmark for band in args.bands]
    if args.slsqp_sample > 0:
        files += [out / "runs" / f"{b}-{band}-slsqp.jsonl" for b in args.benchmark for band in args.slsqp_bands]
    files += report.summary_files(out)
    if not args.no_figures:
        band = report.shown_band(args.bands)
        files += [f for b in args.benchmark for f in report.figure_files(out / "figures", b, band)]
    return files


def _run_band(out: Path, ds, bench: str, band: str, robot, args) -> None:
    """One band of one benchmark: its run file (kept if valid) and its missing SLSQP samples."""
    key = ds.band_key(band)
    path = out / "runs" / f"{bench}-{band}.npz"
    if load_run(path, key) is None:
        arrays = run_band(ds, band, robot, args.latency_samples)
        fault_point("band")
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
    if band in args.slsqp_bands and args.slsqp_sample > 0:
        jl = out / "runs" / f"{bench}-{band}-slsqp.jsonl"
        done = {r["index"] for r in read_samples(jl, key)}
        want = [i for i in range(min(args.slsqp_sample, args.per_band)) if i not in done]
        for i in tqdm(want, desc=f"{bench}/{band} SLSQP", unit="solve", leave=False):
            append_sample(jl, run_slsqp(ds, band, robot, i))
            fault_point("slsqp")


def _compute(args, robot) -> None:
    """Every data set, band and SLSQP sample that is not yet on disk."""
    out = args.out
    for folder in (out, out / "data", out / "runs"):
        remove_stale_temporaries(folder)  # left by a run that was killed while it wrote
    for bench in args.benchmark:
        ds = datasets.load_or_generate(out / "data" / f"{bench}.npz", bench, robot, args.seed,
                                       args.priors, args.per_band, args.bands, args.T, registry.bounds(robot),
                                       progress=lambda m: tqdm.write(m), direction=args.direction)
        for band in tqdm(args.bands, desc=f"{bench}", unit="band"):
            _run_band(out, ds, bench, band, robot, args)


def main(argv=None) -> int:
    args = parse(argv)
    out = args.out
    robot = robots.load(args.robot)
    t_start = time.perf_counter()
    print(f"torch_argmin reproduction ({args.robot}) -> {out.resolve()}")
    if not ipopt_available():
        print("note: CasADi is not installed, so there are no IPOPT re-solves in this run "
              "(pip install -e '.[baselines]')")
    try:
        _compute(args, robot)
    except KeyboardInterrupt:
        print("\ninterrupted: every finished batch is saved; run the same command again to continue",
              file=sys.stderr)
        return 130
    from . import report

    try:
        written, found = report.build(out, robot, args.benchmark, args.bands)
        if not args.no_figures and found:
            from . import figures

            written += figures.draw(out / "figures", robot, found, report.FIG_METHODS)
    except KeyboardInterrupt:
        print("interrupted while writing the report: every result is saved; run the same command again "
              "to write it", file=sys.stderr)
        return 130
    print(f"done in {time.perf_counter() - t_start:.0f} s")
    for p in written:
        print(f"  {p}")
    return 0
