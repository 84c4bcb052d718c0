"""Summaries of a reproduction run: per-perturbation CSV, Markdown and JSON summary, and the figures'
file names and methods (``experiments.figures`` draws them from what :func:`build` found)."""
from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np
import torch

from . import datasets, metrics
from ._files import atomic_write, fault_point
from ._runs import load_run, read_samples
from .registry import EXACT, FAITHFUL, METHODS, PAPER

REFERENCE = "newton"
FIG_METHODS = ("alg1-paper", "alg1-active-polish1")
TABLE1_METHODS = (FAITHFUL, EXACT)  # the faithful algorithm, and our exact adaptation beside it


def _collect(out: Path, robot, benchmarks, bands):
    """Everything on disk, with metrics computed: {bench: {band: {...}}}."""
    found = {}
    for bench in benchmarks:
        dpath = out / "data" / f"{bench}.npz"
        if not dpath.exists():
            continue
        ds = datasets.load(dpath)
        for band in bands:
            if band not in ds.bands:
                continue
            key = ds.band_key(band)  # run files and SLSQP samples are keyed per band
            run = load_run(out / "runs" / f"{bench}-{band}.npz", key)
            if run is None:
                continue
            as_t = lambda a: torch.as_tensor(a, dtype=robot.dtype)
            problem = ds.problem(robot, ds.bands[band]["prior"])  # the band's, one per perturbation
            p_target = as_t(ds.bands[band]["p_target"])
            ref = as_t(run["newton/xi"])
            entry = {"ds": ds, "run": run, "n": int(run["n"]), "metrics": {}, "slsqp": {}}
            for m in METHODS:
                entry["metrics"][m] = metrics.compare(problem, as_t(run[f"{m}/xi"]), ref, p_target)
            rows = read_samples(out / "runs" / f"{bench}-{band}-slsqp.jsonl", key)
            if rows:
                idx = torch.tensor([r["index"] for r in rows])
                xs = as_t(np.array([r["xi"] for r in rows])).reshape(len(rows), *ref.shape[1:])
                entry["slsqp_rows"] = rows
                for m in (*METHODS, REFERENCE):
                    xa = ref[idx] if m == REFERENCE else as_t(run[f"{m}/xi"])[idx]
                    entry["slsqp"][m] = metrics.compare(problem.take(idx), xa, xs, p_target[idx])
            found.setdefault(bench, {})[band] = entry
    return found


def _quartiles(m: dict) -> dict:
    return {k: [float(np.percentile(m[k], q)) for q in (25, 50, 75)]
            for k in ("orientation_gap", "residual_ratio", "smoothness_gap", "residual", "residual_ref")}


def summarize(found: dict) -> dict:
    summary = {"table1": {}, "bands": {}, "vs_slsqp": {}, "newton": {}}
    for bench, per_band in found.items():
        slsqp_times = [r["seconds"] for e in per_band.values() for r in e.get("slsqp_rows", [])]
        slsqp_iters = [r["iterations"] for e in per_band.values() for r in e.get("slsqp_rows", [])]
        n_total = sum(e["n"] for e in per_band.values())
        newton_s = sum(float(e["run"]["newton/seconds"]) for e in per_band.values()) / max(n_total, 1)
        ip = [e["run"] for e in per_band.values() if "ipopt/seconds_each" in e["run"]]
        ip_s = np.concatenate([r["ipopt/seconds_each"] for r in ip]) if ip else np.array([])
        t1 = {"ipopt_s_median": float(np.median(ip_s)) if ip_s.size else None, "ipopt_n": int(ip_s.size),
              "slsqp_s": float(np.mean(slsqp_times)) if slsqp_times else None, "slsqp_n": len(slsqp_times),
              "slsqp_iterations": float(np.mean(slsqp_iters)) if slsqp_iters else None,
              "newton_s_per_problem": newton_s, "n": n_total, "paper": PAPER[bench], "methods": {}}
        # the paper's shares are of its medium band (its histograms): so are the Table's
        share_bands = ["medium"] if "medium" in per_band else list(per_band)
        t1["shares_of"] = share_bands
        for m in METHODS:
            allm = {k: np.concatenate([per_band[b]["metrics"][m][k] for b in share_bands])
                    for k in metrics.THRESHOLDS}
            batched = sum(float(e["run"][f"{m}/seconds"]) for e in per_band.values()) / max(n_total, 1)
            lat = np.concatenate([e["run"][f"{m}/latency"] for e in per_band.values()])
            lat_med = float(np.median(lat)) if lat.size else None
            res_mm = 1e3 * np.concatenate([per_band[b]["metrics"][m]["residual"] for b in share_bands])
            row = {"batched_s_per_adaptation": batched, "latency_s": lat_med, **metrics.shares(allm),
                   "residual_mm_median": float(np.median(res_mm)) if res_mm.size else None}
            if t1["slsqp_s"]:
                row["speedup_latency"] = t1["slsqp_s"] / lat_med if lat_med else None
                row["speedup_batched"] = t1["slsqp_s"] / batched
            t1["methods"][m] = row
        # what a residual ratio is a ratio of: the exact re-solve's own miss of the task (mm)
        ref_mm = 1e3 * np.concatenate([per_band[b]["metrics"][FAITHFUL]["residual_ref"] for b in share_bands])
        t1["resolve_residual_mm"] = [float(np.percentile(ref_mm, q)) for q in (25, 50, 75)] if ref_mm.size else None
        summary["table1"][bench] = t1
        summary["bands"][bench] = {
            band: {m: {"n": e["n"], **metrics.shares(e["metrics"][m]), "quartiles": _quartiles(e["metrics"][m]),
                       "seconds": float(e["run"][f"{m}/seconds"]),
                       "stop": {str(s): int(c) for s, c in zip(*np.unique(e["run"][f"{m}/stop"], return_counts=True))}}
                   for m in METHODS}
            for band, e in per_band.items()}
        summary["newton"][bench] = {band: _reference_row(e) for band, e in per_band.items()}
        if "clearance" in next(iter(per_band.values()))["metrics"][FAITHFUL]:
            summary.setdefault("obstacles", {})[bench] = {band: _obstacle_row(e) for band, e in per_band.items()}
        vs = {}
        for m in (*METHODS, REFERENCE):
            parts = [e["slsqp"][m] for e in per_band.values() if e["slsqp"]]
            if parts:
                allm = {k: np.concatenate([p[k] for p in parts]) for k in metrics.THRESHOLDS}
                vs[m] = {"n": int(len(allm["orientation_gap"])), **metrics.shares(allm)}
        summary["vs_slsqp"][bench] = vs
    return summary


def _both(m: dict, key: str) -> str:
    """Our share and the authors' definition's share of one metric."""
    return f"{_f(m.get(key), '{:.1f}')} % / {_f(m.get(metrics.AUTHORS[key]), '{:.1f}')} %"


def _mm(q) -> str:
    """A residual's median (quartiles) in mm."""
    return "-" if not q else f"{q[1]:.1f} ({q[0]:.1f}-{q[2]:.1f})"


def _ratio(a, b) -> str:
    return "-" if not a or not b else f"{a / b:.1f}x"


def _reference_row(e) -> dict:
    """Newton (the reference) and, where it ran, IPOPT on one band."""
    run = e["run"]
    row = {"converged": int(np.sum(run["newton/status"] == "converged")), "n": e["n"],
           "seconds": float(run["newton/seconds"]), "iterations_median": float(np.median(run["newton/iterations"]))}
    if "ipopt/cost" in run:
        nc, ic = run["newton/cost"], run["ipopt/cost"]
        best = np.minimum(nc, ic)
        row.update(ipopt_ms_median=1e3 * float(np.median(run["ipopt/seconds_each"])),
                   ipopt_iterations_median=float(np.median(run["ipopt/iterations"])),
                   newton_at_best=int(np.sum(nc - best <= 1e-8 * np.abs(best))),
                   ipopt_at_best=int(np.sum(ic - best <= 1e-8 * np.abs(best))),
                   newton_worse=int(np.sum(nc > ic * (1 + 1e-8) + 1e-12)))
    return row


CLEARANCE_TOL = 0.002  # a clearance above -2 mm counts as clear (the hinge's round-off and the link spheres' size)
COST_TOL = 1e-6  # an adaptation "at the re-solve's optimum": cost within this (relative) of the re-solve's


def _obstacle_row(e) -> dict:
    """With obstacles, per method and the re-solve: the clearance's median (mm), the share below zero,
    the share of the tasks the re-solve clears (above -2 mm) that the method does not, and the share
    of the adaptations at the re-solve's cost (within 1e-6, relative)."""
    run, out = e["run"], {}
    ref_clear = e["metrics"][FAITHFUL]["clearance_ref"]
    clears = ref_clear >= -CLEARANCE_TOL
    ref_cost = np.asarray(run["newton/cost"], dtype=np.float64)
    out["newton"] = {"clearance_mm_median": 1e3 * float(np.median(ref_clear)),
                     "below_zero": float(100 * np.mean(ref_clear < 0)), "cleared": int(clears.sum()), "n": e["n"]}
    for m in METHODS:
        c = e["metrics"][m]["clearance"]
        cost = np.asarray(run[f"{m}/cost"], dtype=np.float64)
        out[m] = {"clearance_mm_median": 1e3 * float(np.median(c)), "below_zero": float(100 * np.mean(c < 0)),
                  "lost": float(100 * np.mean(c[clears] < -CLEARANCE_TOL)) if clears.any() else float("nan"),
                  "at_resolve_cost": float(100 * np.mean(cost - ref_cost <= COST_TOL * np.abs(ref_cost)))}
    return out


def _obstacles(summary: dict) -> list:
    """The obstacle benchmarks' clearance, per band and method."""
    if not summary.get("obstacles"):
        return []
    lines = ["## Obstacles: clearance and optimality", "",
             "Clearance: the smallest surface distance between the arm's link spheres and the obstacle along the "
             "trajectory (negative: they overlap). 'lost': the share of the tasks the Newton re-solve clears "
             f"(clearance above -{1e3 * CLEARANCE_TOL:g} mm) where the method's trajectory does not; 'at the "
             f"re-solve's cost': cost within {COST_TOL:g} (relative) of the re-solve's.", "",
             "| benchmark | band | method | clearance mm, median | below zero | lost | at the re-solve's cost |",
             "|---|---|---|---|---|---|---|"]
    for bench, per_band in summary["obstacles"].items():
        for band, rows in per_band.items():
            r = rows["newton"]
            lines.append(f"| {bench} | {band} | Newton re-solve | {r['clearance_mm_median']:.1f} | "
                         f"{r['below_zero']:.1f} % | - | - |")
            for m in METHODS:
                r = rows[m]
                lines.append(f"| {bench} | {band} | {m} | {r['clearance_mm_median']:.1f} | {r['below_zero']:.1f} % | "
                             f"{_f(r['lost'], '{:.1f}')} % | {r['at_resolve_cost']:.1f} % |")
    return lines


def _f(x, fmt="{:.3g}"):
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else fmt.format(x)


def describe_machine(dtype=torch.float64) -> str:
    """This machine as the report prints it: its logical CPUs, torch's threads and the runs' dtype
    (the report is written by the run that measured the times)."""
    dtype = str(dtype).replace("torch.", "")
    return f"{os.cpu_count()} logical CPUs, {torch.get_num_threads()} torch thread(s), {dtype}"


def _under(key: str, both: bool = False) -> str:
    """A column's header: the share of metric ``key`` under its threshold (:data:`metrics.THRESHOLDS`);
    ``both``: beside it the authors' definition (:data:`metrics.AUTHORS`)."""
    label, limit = key.replace("_", " "), f"{metrics.THRESHOLDS[key]:g}"
    if not both:
        return f"{label} < {limit}"
    authors = f"{metrics.THRESHOLDS[metrics.AUTHORS[key]]:g}"
    return f"{label} < {limit if authors == limit else limit + ' / ' + authors}, ours / authors'"


def _band(band: str) -> str:
    """A band's displacements in cm, as ``10-20 cm``."""
    lo, hi = datasets.BANDS[band]
    return f"{100 * lo:g}-{100 * hi:g} cm"


def _table1(summary: dict, machine: str) -> list:
    """The Table I analog: the faithful algorithm and the exact adaptation per benchmark."""
    lines = ["## Table I analog", "",
             f"Times on this machine ({machine}; times over all bands). Alg. 1 = the paper's "
             "algorithm as the authors ran it (min-cost selection, bounds ignored, the full undamped Hessian "
             "system solved exactly: banded Cholesky where it is positive definite, banded LU where not; no "
             f"polish). Shares are of the medium band ({_band('medium')}), as the paper's "
             "histograms, against the warm-started Newton re-solve (the exact reference); all bands are in "
             "the per-band table. Two definitions each: residual ratio ours (end-effector distance) / the "
             "authors' code ((A) largest joint difference, (B) largest coordinate difference, (C) as ours); "
             "smoothness gap ours (difference of the velocity norms) / the authors' code (of the squared "
             "norms). Paper: JAX on an RTX 2080 GPU, one perturbation at a time, against SLSQP.", "",
             "Each benchmark has two rows: the paper's algorithm, and our exact adaptation (alg1-exact: one "
             "bound-aware Algorithm 1 step as the predictor, then Newton steps until each problem converges) beside it.", "",
             "| benchmark | method | SLSQP re-solve s (n) | IPOPT re-solve s, median (n) | Newton re-solve s/problem (batched) | "
             "adaptation s, B=1 | adaptation s each, batched | speed-up vs SLSQP, B=1 / batched | "
             f"speed-up vs IPOPT, B=1 / batched | {_under('orientation_gap')} | "
             f"{_under('residual_ratio', True)} | residual mm, median: adaptation / re-solve (quartiles) | "
             f"{_under('smoothness_gap', True)} | "
             "paper: SLSQP s / Alg. 1 s / orient. / resid. |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for bench, t in summary["table1"].items():
        p = t["paper"]
        for name in TABLE1_METHODS:
            m = t["methods"].get(name)
            if m is None:
                continue
            lines.append(
                f"| {bench} | {name} | {_f(t['slsqp_s'])} ({t['slsqp_n']}) | "
                f"{_f(t.get('ipopt_s_median'))} ({t.get('ipopt_n', 0)}) | "
                f"{_f(t['newton_s_per_problem'])} | {_f(m['latency_s'])} | {_f(m['batched_s_per_adaptation'])} | "
                f"{_f(m.get('speedup_latency'), '{:.0f}')}x / {_f(m.get('speedup_batched'), '{:.0f}')}x | "
                f"{_ratio(t.get('ipopt_s_median'), m['latency_s'])} / "
                f"{_ratio(t.get('ipopt_s_median'), m['batched_s_per_adaptation'])} | "
                f"{_f(m['orientation_gap'], '{:.1f}')} % | {_both(m, 'residual_ratio')} | "
                f"{_f(m.get('residual_mm_median'), '{:.1f}')} / {_mm(t.get('resolve_residual_mm'))} | "
                f"{_both(m, 'smoothness_gap')} | "
                + (f"{p['slsqp_s']} / {p['alg1_s']} / {p['orientation']} % / {p['residual']} % |"
                   if name == "alg1-paper" and p else "- |"))
    return lines


def _variants(summary: dict) -> list:
    """Our variants beside the paper's algorithm, medium band."""
    lines = ["## Our variants beside the paper's algorithm (medium band)", "",
             "alg1-damped: the paper's algorithm with a damped Cholesky where H is indefinite; "
             "alg1-active: bound-aware directions (active variables held); "
             "alg1-active-polish1: the same plus one Newton step; "
             "alg1-active-maxeta: bound-aware, the largest eta that lowers the cost (tried from the largest "
             "down: fewer candidates scored); alg1-exact: one bound-aware step, then Newton steps until each "
             "problem converges.", "",
             f"| benchmark | method | s, B=1 | s/adaptation, batched | {_under('orientation_gap')} | "
             f"{_under('residual_ratio', True)} | {_under('smoothness_gap', True)} |",
             "|---|---|---|---|---|---|---|"]
    for bench, t in summary["table1"].items():
        for name, m in t["methods"].items():
            lines.append(f"| {bench} | {name} | {_f(m['latency_s'])} | {_f(m['batched_s_per_adaptation'])} | "
                         f"{_f(m['orientation_gap'], '{:.1f}')} % | {_both(m, 'residual_ratio')} | "
                         f"{_both(m, 'smoothness_gap')} |")
    return lines


def _per_band(summary: dict) -> list:
    """Every band and method against the Newton re-solve."""
    lines = ["## Per band (against the Newton re-solve)", "",
             f"| benchmark | band | method | n | {_under('orientation_gap')} | {_under('residual_ratio', True)} | "
             f"{_under('smoothness_gap', True)} | orientation gap quartiles | residual ratio quartiles | "
             "smoothness gap quartiles | stop reasons |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    q = lambda v: " / ".join(f"{x:.3g}" for x in v)
    for bench, per_band in summary["bands"].items():
        for band, per_m in per_band.items():
            for name, m in per_m.items():
                qq = m["quartiles"]
                lines.append(f"| {bench} | {band} | {name} | {m['n']} | {m['orientation_gap']:.1f} % | "
                             f"{_both(m, 'residual_ratio')} | {_both(m, 'smoothness_gap')} | "
                             f"{q(qq['orientation_gap'])} | {q(qq['residual_ratio'])} | "
                             f"{q(qq['smoothness_gap'])} | {m['stop']} |")
    return lines


def _vs_slsqp(summary: dict) -> list:
    """The methods against SLSQP on its sample."""
    lines = ["## Against SLSQP on its sample", "",
             f"| benchmark | method | n | {_under('orientation_gap')} | {_under('residual_ratio')} | "
             f"{_under('smoothness_gap')} |",
             "|---|---|---|---|---|---|"]
    for bench, per_m in summary["vs_slsqp"].items():
        for name, m in per_m.items():
            lines.append(f"| {bench} | {name} | {m['n']} | {m['orientation_gap']:.1f} % | "
                         f"{m['residual_ratio']:.1f} % | {m['smoothness_gap']:.1f} % |")
    return lines


def _newton_vs_ipopt(summary: dict) -> list:
    """The Newton re-solves (the reference) beside IPOPT."""
    lines = ["## Newton re-solves (the reference) beside IPOPT", "",
             "Newton: one batched call per band. IPOPT (CasADi, exact Hessian, warm start): one problem "
             "at a time, its own solver time. 'at best': cost within 1e-8 (relative) of the lower of the "
             "two; 'Newton worse': Newton ended at a higher cost than IPOPT (another local optimum, or "
             "not converged).", "",
             "| benchmark | band | Newton converged | Newton s (batch) | Newton median iterations | "
             "IPOPT ms, median | IPOPT median iterations | Newton at best | IPOPT at best | Newton worse |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for bench, per_band in summary["newton"].items():
        for band, r in per_band.items():
            lines.append(f"| {bench} | {band} | {r['converged']}/{r['n']} | {r['seconds']:.2f} | "
                         f"{r['iterations_median']:.0f} | {_f(r.get('ipopt_ms_median'), '{:.1f}')} | "
                         f"{_f(r.get('ipopt_iterations_median'), '{:.0f}')} | {r.get('newton_at_best', '-')} | "
                         f"{r.get('ipopt_at_best', '-')} | {r.get('newton_worse', '-')} |")
    return lines


def markdown(summary: dict, settings: dict, machine: str | None = None) -> str:
    """The Markdown summary: settings, then each section; ``machine``: what the times were
    measured on (default: this machine, float64, :func:`describe_machine`)."""
    machine = describe_machine() if machine is None else machine
    lines = ["# torch_argmin: reproduction of the paper's benchmarks", "", f"Settings: {json.dumps(settings)}", ""]
    lines += _table1(summary, machine) + [""]
    for section in (_variants, _per_band, _vs_slsqp, _newton_vs_ipopt, _obstacles):
        part = section(summary)
        if part:
            lines += part + [""]
    return "\n".join(lines[:-1]) + "\n"


def per_perturbation_csv(found: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["benchmark", "band", "index", "prior", "displacement_m", "method", "reference",
                "orientation_gap", "residual", "residual_ref", "residual_ratio", "smoothness_gap",
                "iterations", "stop", "batch_seconds_per_item"])
    for bench, per_band in found.items():
        for band, e in per_band.items():
            ds, run, n = e["ds"], e["run"], e["n"]
            prior, disp = ds.bands[band]["prior"], ds.bands[band]["displacement"]
            for m in METHODS:
                mm = e["metrics"][m]
                per = float(run[f"{m}/seconds"]) / n
                for i in range(n):
                    w.writerow([bench, band, i, int(prior[i]), f"{disp[i]:.6f}", m, REFERENCE,
                                *(f"{mm[k][i]:.6g}" for k in ("orientation_gap", "residual", "residual_ref",
                                                              "residual_ratio", "smoothness_gap")),
                                int(run[f"{m}/iterations"][i]), str(run[f"{m}/stop"][i]), f"{per:.6g}"])
            for m, mm in e["slsqp"].items():
                for j, r in enumerate(e["slsqp_rows"]):
                    i = r["index"]
                    it = int(run["newton/iterations"][i]) if m == REFERENCE else int(run[f"{m}/iterations"][i])
                    w.writerow([bench, band, i, int(prior[i]), f"{disp[i]:.6f}", m, "slsqp",
                                *(f"{mm[k][j]:.6g}" for k in ("orientation_gap", "residual", "residual_ref",
                                                              "residual_ratio", "smoothness_gap")),
                                it, "", ""])
    return buf.getvalue()


def summary_files(out: Path) -> list:
    """The report's summary.md, summary.json and per_perturbation.csv in ``out``."""
    return [out / "summary.md", out / "summary.json", out / "per_perturbation.csv"]


def shown_band(bands) -> str:
    """The band a benchmark's histograms and paths show: medium where it is among ``bands``."""
    return "medium" if "medium" in bands else next(iter(bands))


def figure_files(folder: Path, bench: str, band: str) -> list:
    """The figures ``figures.draw`` writes for ``bench``: histograms and paths of ``band``, quartiles
    (path logic only: matplotlib is imported where they are drawn)."""
    folder = Path(folder)
    return [folder / f"{bench}-histograms-{band}.png", folder / f"{bench}-quartiles.png", folder / f"{bench}-paths.png"]


def build(out: Path, robot, benchmarks, bands) -> tuple:
    """Write summary.md, summary.json and per_perturbation.csv; returns their paths and what was
    found of the runs (``figures.draw`` takes it: this module does not import the figures)."""
    out = Path(out)
    found = _collect(out, robot, benchmarks, bands)
    summary = summarize(found)
    settings = {}
    for bench, per_band in found.items():
        e = next(iter(per_band.values()))
        settings[bench] = {"priors": int(e["ds"].xi_prior.shape[0]), "T": e["ds"].T, "seed": e["ds"].seed,
                           "per_band": e["n"], "bands": list(per_band), "direction": e["ds"].direction,
                           "priors_rejected": e["ds"].rejected or {}}
        if e["ds"].robot != "panda":  # (the paper's figures in the tables are the Panda's)
            settings[bench]["robot"] = e["ds"].robot
    summary["settings"] = settings
    md = markdown(summary, settings, describe_machine(robot.dtype))
    paths = summary_files(out)
    atomic_write(paths[0], lambda fh: fh.write(md.encode()))
    fault_point("report")
    atomic_write(paths[1], lambda fh: fh.write(json.dumps(summary, indent=1).encode()))
    atomic_write(paths[2], lambda fh: fh.write(per_perturbation_csv(found).encode()))
    return paths, found
