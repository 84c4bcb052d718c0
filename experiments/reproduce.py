"""``python -m experiments reproduce``: the paper's three benchmarks end to end (docs/design.md, section 4).

Data sets are generated from a seed and saved; every (benchmark, band) batch is run once and its
results written atomically, so a rerun after a kill continues where it stopped. SLSQP samples are
appended one line at a time. The summary, the per-perturbation CSV and the figures are rebuilt
from what is on disk at the end of every run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import robots
import torch_argmin as ta

from . import datasets

METHODS = {  # name -> adapt() options; "alg1-paper" is the paper's algorithm as the authors ran it
    "alg1-paper": dict(select="min-cost", bounds="ignore", polish=0, linear_solver="lu"),
    "alg1-damped": dict(select="min-cost", bounds="ignore", polish=0, linear_solver="damped"),
    "alg1-active": dict(select="min-cost", bounds="active", polish=0, linear_solver="damped"),
    "alg1-active-polish1": dict(select="min-cost", bounds="active", polish=1, linear_solver="damped"),
}
PAPER = {  # Table I of the paper (JAX on an RTX 2080, one perturbation at a time)
    "final-configuration": dict(slsqp_s=43.91, alg1_s=0.039, orientation=100.0, residual=97.05),
    "via-point": dict(slsqp_s=53.05, alg1_s=0.09, orientation=100.0, residual=62.50),
    "final-position": dict(slsqp_s=35.91, alg1_s=0.18, orientation=69.41, residual=82.94),
}
RUN_VERSION = 2  # 2: Newton with box-QP steps as the reference, IPOPT re-solves


def ipopt_available() -> bool:
    """Whether CasADi (the ``baselines`` extra) is installed for the IPOPT re-solves."""
    import importlib.util

    return importlib.util.find_spec("casadi") is not None


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise



def run_band(ds, band, robot, latency_samples: int) -> dict:
    """Every method on one band as one batch; returns arrays for the run file."""
    problem, xi_prior, p_prior, p_target = ds.inputs(band, robot)
    n = xi_prior.shape[0]
    out = {"key": np.array(ds.key()), "run_version": np.array(RUN_VERSION), "n": np.array(n)}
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
            "cost": float(r.cost[0]), "xi": r.xi[0].reshape(-1).tolist(), "key": ds.key()}


def _read_jsonl(path: Path, key: str) -> list:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill: ignore it, it is redone
            continue
        if row.get("key") == key:
            rows.append(row)
    return rows


def _append_jsonl(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cut = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
    with open(path, "a") as fh:
        # a kill may have cut the last line: end it, so that this row stands on a line of its own
        fh.write(("\n" if cut else "") + json.dumps(row) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _load_run(path: Path, key: str):
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["key"]) != key or int(z["run_version"]) != RUN_VERSION:
            return None
        return {k: z[k] for k in z.files}


def parse(argv):
    ap = argparse.ArgumentParser(prog="python -m experiments reproduce", description=__doc__)
    ap.add_argument("--benchmark", default=",".join(datasets.BENCHMARKS))
    ap.add_argument("--bands", default=",".join(datasets.BANDS))
    ap.add_argument("--priors", type=int, default=6)
    ap.add_argument("--per-band", type=int, default=180)
    ap.add_argument("--slsqp-sample", type=int, default=2, help="SLSQP re-solves per band")
    ap.add_argument("--slsqp-bands", default=None, help="bands that get SLSQP samples (default: all)")
    ap.add_argument("--latency-samples", type=int, default=5, help="B=1 adaptations timed per band")
    ap.add_argument("--T", type=int, default=50)
    ap.add_argument("--direction", default="random", choices=list(datasets.DIRECTIONS),
                    help="how the via point / final position targets move: a random direction (ours) or "
                         "each coordinate by a uniform amount in the band, towards +x+y+z (the authors')")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output folder (default results/full, results/quick)")
    ap.add_argument("--quick", action="store_true",
                    help="2 priors x 6 perturbations per band, SLSQP on 1 per benchmark")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.priors, args.per_band, args.slsqp_sample = 2, 6, 1
        args.latency_samples = min(args.latency_samples, 3)
        args.slsqp_bands = args.slsqp_bands or "medium"
    args.out = Path(args.out or ("results/quick" if args.quick else "results/full"))
    args.benchmark = [b for b in args.benchmark.split(",") if b]
    args.bands = [b for b in args.bands.split(",") if b]
    for b in args.benchmark:
        if b not in datasets.BENCHMARKS:
            ap.error(f"--benchmark: expected some of {list(datasets.BENCHMARKS)}, got {b!r}")
    for b in args.bands:
        if b not in datasets.BANDS:
            ap.error(f"--bands: expected some of {list(datasets.BANDS)}, got {b!r}")
    args.slsqp_bands = args.bands if args.slsqp_bands is None else args.slsqp_bands.split(",")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    out = args.out
    robot = robots.load("panda")
    t_start = time.perf_counter()
    print(f"torch_argmin reproduction -> {out.resolve()}")
    if not ipopt_available():
        print("note: CasADi is not installed, so there are no IPOPT re-solves in this run "
              "(pip install -e '.[baselines]')")
    try:
        for bench in args.benchmark:
            ds = datasets.load_or_generate(out / "data" / f"{bench}.npz", bench, robot, args.seed,
                                           args.priors, args.per_band, args.bands, args.T, "paper",
                                           progress=lambda m: tqdm.write(m), direction=args.direction)
            key = ds.key()
            for band in tqdm(args.bands, desc=f"{bench}", unit="band"):
                path = out / "runs" / f"{bench}-{band}.npz"
                if _load_run(path, key) is None:
                    arrays = run_band(ds, band, robot, args.latency_samples)
                    _atomic_write(path, lambda fh: np.savez(fh, **arrays))
                if band in args.slsqp_bands and args.slsqp_sample > 0:
                    jl = out / "runs" / f"{bench}-{band}-slsqp.jsonl"
                    done = {r["index"] for r in _read_jsonl(jl, key)}
                    want = [i for i in range(min(args.slsqp_sample, args.per_band)) if i not in done]
                    for i in tqdm(want, desc=f"{bench}/{band} SLSQP", unit="solve", leave=False):
                        _append_jsonl(jl, run_slsqp(ds, band, robot, i))
    except KeyboardInterrupt:
        print("\ninterrupted: every finished batch is saved; run the same command again to continue",
              file=sys.stderr)
        return 130
    from . import report

    written = report.build(out, robot, args.benchmark, args.bands, figures=not args.no_figures)
    print(f"done in {time.perf_counter() - t_start:.0f} s")
    for p in written:
        print(f"  {p}")
    return 0
