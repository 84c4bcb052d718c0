"""``python -m experiments sweep``: a grid of (robot, benchmark, band, seed) cells, resumable.

Each cell draws its own data set (the reproduction's task generator, that band only), runs every
method of :data:`experiments.registry.METHODS` beside the Newton and IPOPT re-solves on it, and
writes its arrays and a small JSON summary atomically into ``STORE/cells/<cell>/``; a cell whose
summary is there (same settings) is not run again, so a killed sweep continues where it stopped.
Executors: ``local`` (a process pool, one torch thread per worker) and ``ray`` (each cell a Ray
task on a local or remote cluster, ``--address``; the optional ``ray`` extra). Cells are gathered
as they finish; a cell that fails is retried (``--retries``) and then reported, never dropped.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import _cli, datasets, registry
from ._files import atomic_write, remove_stale_temporaries
from ._runs import RUN_VERSION

ROBOTS = registry.ARMS
SUMMARY_METHODS = (registry.FAITHFUL, registry.EXACT)


@dataclass(frozen=True)
class Cell:
    """One cell of the grid and the sizes it runs with."""

    robot: str
    benchmark: str
    band: str
    seed: int
    priors: int = 6
    per_band: int = 60
    T: int = 50
    latency_samples: int = 5

    @property
    def name(self) -> str:
        return f"{self.robot}-{self.benchmark}-{self.band}-s{self.seed}"

    @property
    def folder(self) -> str:
        """The cell's folder in the store: its name and its settings' key (other sizes, another
        folder)."""
        return f"{self.name}-{self.key()[:8]}"

    def key(self) -> str:
        """A digest of every setting and of the versions of the task generator and of the run's
        methods: a stored result of other settings, or made by an older generator or older
        methods, is not reused."""
        versions = {"data_format": datasets.FORMAT_VERSION, "run_version": RUN_VERSION}
        return hashlib.sha256(json.dumps({**asdict(self), **versions}, sort_keys=True).encode()).hexdigest()[:16]


def grid(robots, benchmarks, bands, seeds, **sizes) -> list:
    """Every combination, in a fixed order."""
    return [Cell(r, b, band, s, **sizes) for r in robots for b in benchmarks for band in bands for s in seeds]


def _set_threads() -> None:
    import torch

    torch.set_num_threads(int(os.environ.get("TORCH_ARGMIN_THREADS", "1")))


def run_cell(cell: Cell, store: str) -> dict:
    """Compute one cell (in whatever process runs it) and write its files; returns its summary."""
    _set_threads()
    import torch

    import robots

    from . import metrics
    from .reproduce import run_band

    t0 = time.perf_counter()
    robot = robots.load(cell.robot)
    folder = Path(store) / "cells" / cell.folder
    ds = datasets.load_or_generate(folder / "data.npz", cell.benchmark, robot, cell.seed, cell.priors,
                                   cell.per_band, (cell.band,), cell.T, registry.bounds(robot))
    arrays = run_band(ds, cell.band, robot, cell.latency_samples)
    atomic_write(folder / "run.npz", lambda fh: np.savez(fh, **arrays))
    problem, _, _, p_target = ds.inputs(cell.band, robot)
    ref = torch.as_tensor(arrays["newton/xi"])
    methods = {}
    for m in SUMMARY_METHODS:
        shares = metrics.shares(metrics.compare(problem, torch.as_tensor(arrays[f"{m}/xi"]), ref, p_target))
        lat = arrays[f"{m}/latency"]
        methods[m] = {"orientation_gap": shares["orientation_gap"], "residual_ratio": shares["residual_ratio"],
                      "smoothness_gap": shares["smoothness_gap"],
                      "latency_s": float(np.median(lat)) if lat.size else None,
                      "batched_s_per_adaptation": float(arrays[f"{m}/seconds"]) / int(arrays["n"])}
    summary = {"cell": asdict(cell), "key": cell.key(), "n": int(arrays["n"]), "methods": methods,
               "newton_converged": int(sum(s == "converged" for s in arrays["newton/status"])),
               "ipopt_s_median": float(np.median(arrays["ipopt/seconds_each"])) if "ipopt/seconds_each" in arrays
               else None, "seconds": time.perf_counter() - t0}
    atomic_write(folder / "summary.json", lambda fh: fh.write(json.dumps(summary, indent=1).encode()))
    return summary


def _stored(cell: Cell, store: Path):
    path = store / "cells" / cell.folder / "summary.json"
    try:
        s = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return s if s.get("key") == cell.key() else None


def _attempt(cell: Cell, store: str):
    """``run_cell`` that returns ``(summary, None)`` or ``(None, error text)``: a failure is data."""
    try:
        return run_cell(cell, store), None
    except Exception as err:  # noqa: BLE001 - any failure of a cell is reported, not raised
        return None, f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=3)}"


def _gather(todo, submit, finished, retries, log):
    """Submit every cell, then take each as it finishes: keep it, run it again (up to ``retries``
    times) or report it. ``submit(cell) -> handle``; ``finished(handles)`` yields ``(handle,
    (summary, error))`` for handles that are done."""
    results, failed = {}, {}
    tries = {c: 0 for c in todo}
    pending = {submit(c): c for c in todo}
    while pending:
        for handle, (summary, error) in finished(list(pending)):
            cell = pending.pop(handle)
            tries[cell] += 1
            if summary is not None:
                results[cell] = summary
                log(f"done   {cell.name} ({summary['seconds']:.1f} s)")
            elif tries[cell] <= retries:
                log(f"retry  {cell.name}: {error.splitlines()[0]}")
                pending[submit(cell)] = cell
            else:
                failed[cell] = error
                log(f"FAILED {cell.name}: {error.splitlines()[0]}")
    return results, failed


def _lost(err) -> tuple:
    """A worker or task that died: the cell failed with this error."""
    return None, f"{type(err).__name__}: {err}"


def _local(todo, store, workers, retries, log):
    import concurrent.futures as cf
    import multiprocessing as mp

    def finished(futures):
        done, _ = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
        for fut in done:
            try:
                yield fut, fut.result()
            except Exception as err:  # noqa: BLE001 - a worker that died
                yield fut, _lost(err)

    pools = []  # the current pool; a new one replaces a pool broken by a worker that died

    def submit(cell):
        if not pools:
            pools.append(cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")))
        try:
            return pools[-1].submit(_attempt, cell, str(store))
        except cf.process.BrokenProcessPool:
            pools.pop().shutdown(wait=False, cancel_futures=True)
            return submit(cell)

    try:
        return _gather(todo, submit, finished, retries, log)
    finally:
        for pool in pools:
            pool.shutdown()


def _ray(todo, store, address, retries, log):
    try:
        import ray
    except ImportError:
        raise SystemExit("--executor ray needs Ray: pip install -e '.[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False) if address else \
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(_attempt)

    def finished(refs):
        ready, _ = ray.wait(refs, num_returns=1)
        for ref in ready:
            try:
                yield ref, ray.get(ref)
            except Exception as err:  # noqa: BLE001 - a task or worker lost
                yield ref, _lost(err)

    try:
        return _gather(todo, lambda c: remote.remote(c, str(store)), finished, retries, log)
    finally:
        if started:
            ray.shutdown()


def run(cells, store, executor: str = "local", workers: int | None = None, address: str | None = None,
        retries: int = 1, log=print):
    """Run the cells not yet in ``store``; returns ``(summaries by cell, errors by cell)`` for the
    whole grid (stored cells included) and writes the grid's summary."""
    store = Path(store)
    for folder in (store, *sorted((store / "cells").glob("*/"))):  # a killed run's temporary files, every cell's
        remove_stale_temporaries(folder)
    results = {c: s for c in cells if (s := _stored(c, store)) is not None}
    todo = [c for c in cells if c not in results]
    log(f"{len(cells)} cells: {len(results)} stored, {len(todo)} to run ({executor})")
    failed = {}
    if todo:
        if executor == "local":
            new, failed = _local(todo, store, workers or max(1, os.cpu_count() or 1), retries, log)
        elif executor == "ray":
            new, failed = _ray(todo, store, address, retries, log)
        else:
            raise ValueError(f"executor: expected 'local' or 'ray', got {executor!r}")
        results.update(new)
    write_summary(cells, results, failed, store)
    return results, failed


def write_summary(cells, results: dict, failed: dict, store: Path) -> Path:
    """``STORE/sweep.md`` and ``sweep.json``: one row per cell (the faithful and the exact
    adaptation), the failed cells with their errors."""
    rows = []
    for c in cells:
        s = results.get(c)
        if s is None:
            continue
        for m in SUMMARY_METHODS:
            r = s["methods"][m]
            rows.append([c.robot, c.benchmark, c.band, c.seed, m, s["n"],
                         "-" if r["latency_s"] is None else f"{r['latency_s'] * 1e3:.1f}",
                         f"{r['batched_s_per_adaptation'] * 1e3:.2f}",
                         "-" if s["ipopt_s_median"] is None else f"{s['ipopt_s_median'] * 1e3:.1f}",
                         f"{r['orientation_gap']:.1f}", f"{r['residual_ratio']:.1f}", f"{r['smoothness_gap']:.1f}"])
    from ._timing import table

    md = ["# Sweep", "", f"{len(results)} of {len(cells)} cells done, {len(failed)} failed.", "",
          table(["robot", "benchmark", "band", "seed", "method", "n", "B=1 ms", "batched ms each", "IPOPT ms",
                 "orientation %", "residual %", "smoothness %"], rows), ""]
    if failed:
        md += ["## Failed cells", ""] + [f"- `{c.name}`: {e.splitlines()[0]}" for c, e in failed.items()] + [""]
    atomic_write(store / "sweep.md", lambda fh: fh.write("\n".join(md).encode()))
    data = {"cells": [results[c] for c in cells if c in results],
            "failed": [{"cell": asdict(c), "error": e} for c, e in failed.items()]}
    atomic_write(store / "sweep.json", lambda fh: fh.write(json.dumps(data, indent=1).encode()))
    return store / "sweep.md"


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments sweep``."""
    ap = argparse.ArgumentParser(prog="python -m experiments sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", action=_cli.Extend, type=_cli.names(ROBOTS, "robot"), default=["panda"],
                    help=f"comma-separated arms, of {', '.join(ROBOTS)} (default panda)")
    ap.add_argument("--benchmark", action=_cli.Extend, type=_cli.names(datasets.BENCHMARKS, "benchmark"),
                    default=list(datasets.BENCHMARKS), help="comma-separated benchmarks (default: all)")
    ap.add_argument("--bands", action=_cli.Extend, type=_cli.names(datasets.BANDS, "band"), default=["medium"],
                    help="comma-separated bands (default medium)")
    ap.add_argument("--seeds", action=_cli.Extend, type=_cli.int_list(0), default=[0], help="comma-separated seeds (default 0)")
    ap.add_argument("--priors", type=_cli.positive_int, default=6, help="priors per cell, >= 1 (default 6)")
    ap.add_argument("--per-band", type=_cli.positive_int, default=60,
                    help="perturbations per cell, >= 1 (default 60)")
    ap.add_argument("--T", type=_cli.int_range(4), default=50, help="way-points per trajectory, >= 4 (default 50)")
    ap.add_argument("--latency-samples", type=_cli.nonnegative_int, default=5,
                    help="adaptations timed one at a time per method and cell, >= 0 (default 5)")
    ap.add_argument("--store", type=_cli.path, default=Path("results/sweep"),
                    help="the results store; a store that holds cells is continued (default results/sweep)")
    ap.add_argument("--executor", default="local", choices=["local", "ray"],
                    help="local: a process pool on this machine (default); ray: each cell a Ray task")
    ap.add_argument("--workers", type=_cli.positive_int, default=None,
                    help="processes of the local executor, >= 1 (default: the machine's cores)")
    ap.add_argument("--address", type=_cli.ray_address, default=None,
                    help="the Ray cluster to join (e.g. ray://head:10001 or auto; default: start Ray on this machine)")
    ap.add_argument("--retries", type=_cli.nonnegative_int, default=1,
                    help="times a failed cell is run again before it is reported, >= 0 (default 1)")
    return ap


OUTPUT_FLAG = "--store"


def outputs(args, cells=None) -> list:
    """Every file the sweep of ``cells`` (default: the grid ``args`` asks for) may write."""
    store = args.store
    if cells is None:
        cells = grid(args.robots, args.benchmark, args.bands, args.seeds, priors=args.priors, per_band=args.per_band,
                     T=args.T, latency_samples=args.latency_samples)
    per_cell = [store / "cells" / c.folder / name for c in cells for name in ("run.npz", "summary.json")]
    return [store / "sweep.md", store / "sweep.json", *per_cell]


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.address and args.executor != "ray":
        ap.error("--address: only with --executor ray")
    _cli.check_output_folder(ap, args.store, "--store")
    cells = grid(args.robots, args.benchmark, args.bands, args.seeds, priors=args.priors, per_band=args.per_band,
                 T=args.T, latency_samples=args.latency_samples)
    _cli.check_output_files(ap, OUTPUT_FLAG, outputs(args, cells))
    t0 = time.perf_counter()
    results, failed = run(cells, args.store, args.executor, args.workers, args.address, args.retries)
    print(f"{len(results)}/{len(cells)} cells in {time.perf_counter() - t0:.0f} s; summary: {args.store / 'sweep.md'}")
    return 1 if failed else 0
