"""``python -m experiments dataset-stats --out DIR``: how planner-like the saved data sets are.

Per benchmark (``DIR/data/<benchmark>.npz``): of the priors, the worst roll/pitch error over all
way-points, the way-points touching a bound, the joint path length (sum over way-points of the
joint-space step length), the start-goal joint distance and end-effector distance, the goals' least
joint motion per metre (``sampling.goal_motion``, their dexterity); per band, the
displacements and, for the final-configuration benchmark, the joint motion of the perturbed goal
per metre of end-effector displacement. Printed as tables and saved as ``dataset_stats.json`` and
``dataset_stats.md`` in ``DIR``, beside the limits the generator enforces.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

import robots

from . import _cli, datasets, registry, sampling
from ._files import atomic_write
from ._timing import table


def stats(ds: datasets.Dataset, robot) -> dict:
    xi = torch.as_tensor(ds.xi_prior, dtype=robot.dtype)
    lo, hi = sampling.problem_box(robot, ds.T, ds.bounds)
    worst, touch = sampling.prior_quality(robot, xi, lo, hi)
    qs, qg = torch.as_tensor(ds.q_start), torch.as_tensor(ds.q_goal)
    path = (xi[:, 1:] - xi[:, :-1]).norm(dim=-1).sum(1)
    out = {"priors": int(xi.shape[0]), "rejected": ds.rejected or {},
           "worst_orientation_error_max": float(worst.max()), "at_bound_max": int(touch.max()),
           "path_length_median": float(path.median()),
           "joint_distance_range": [float((qg - qs).norm(dim=1).min()), float((qg - qs).norm(dim=1).max())],
           "ee_distance_range": [float(v) for v in (robot.fk(qg).position - robot.fk(qs).position).norm(dim=1).aminmax()],
           "goal_motion_range": [float(v) for v in sampling.goal_motion(robot, qg.to(robot.dtype)).aminmax()],
           "goal_motion_limit": sampling.goal_motion_limit(robot, lo, hi),
           "bands": {}}
    problem = ds.problem(robot)
    for band, b in ds.bands.items():
        disp = np.asarray(b["displacement"])
        row = {"n": int(disp.size), "displacement_range": [float(disp.min()), float(disp.max())]}
        if registry.target_is_configuration(problem):  # (A): the perturbed goal is a configuration
            qm_new = registry.target(problem, torch.as_tensor(b["p_target"]))
            moved = (qm_new - qg[torch.as_tensor(b["prior"])]).norm(dim=1).numpy()
            row["joint_motion_per_metre_median"] = float(np.median(moved / np.maximum(disp, 1e-12)))
            row["goal_orientation_error_max"] = float(sampling.orientation_error(robot, qm_new).max())
        out["bands"][band] = row
    return out


def markdown(all_stats: dict) -> str:
    lines = ["# Data set statistics", "",
             f"Limits enforced by the generator: worst orientation error of a prior <= "
             f"{sampling.MAX_ORIENTATION_ERROR} rad, at most {sampling.MAX_AT_BOUND} way-points at a bound, "
             f"start-goal end effectors {sampling.SEPARATION[0]}-{sampling.SEPARATION[1]} m apart, goals "
             f"among the {100 * sampling.GOAL_QUANTILE:g} % most dexterous of the arm's oriented configurations "
             "(least joint motion per metre of end-effector motion at the target roll/pitch, median over "
             "directions, within the limit shown; 'goal dexterity' counts the goals drawn and rejected).", "",
             table(["benchmark", "priors", "rejected", "worst orientation error (rad)", "way-points at a bound (max)",
                    "joint path length, median (rad)", "start-goal joint distance (rad)", "start-goal EE distance (m)",
                    "goal's least joint motion (rad/m), limit"],
                   [[b, s["priors"], s["rejected"], f"{s['worst_orientation_error_max']:.3f}", s["at_bound_max"],
                     f"{s['path_length_median']:.2f}", "%.2f-%.2f" % tuple(s["joint_distance_range"]),
                     "%.2f-%.2f" % tuple(s["ee_distance_range"]),
                     "%.2f-%.2f, %.2f" % (*s["goal_motion_range"], s["goal_motion_limit"])]
                    for b, s in all_stats.items()]), "",
             table(["benchmark", "band", "n", "displacement (m)", "(A) joint motion per metre, median (rad/m)",
                    "(A) perturbed goal's orientation error, max (rad)"],
                   [[b, band, r["n"], "%.3f-%.3f" % tuple(r["displacement_range"]),
                     f"{r['joint_motion_per_metre_median']:.2f}" if "joint_motion_per_metre_median" in r else "-",
                     f"{r['goal_orientation_error_max']:.3f}" if "goal_orientation_error_max" in r else "-"]
                    for b, s in all_stats.items() for band, r in s["bands"].items()])]
    return "\n".join(lines) + "\n"


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments dataset-stats``."""
    ap = argparse.ArgumentParser(prog="python -m experiments dataset-stats", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=_cli.path, default=Path("results/full"),
                    help="a reproduction's output folder: its data sets are read from OUT/data, the "
                         "statistics written to OUT (default results/full)")
    return ap


OUTPUT_FLAG = "--out"


def outputs(args) -> list:
    """Every file the command writes."""
    return [args.out / "dataset_stats.md", args.out / "dataset_stats.json"]


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    _cli.check_output_folder(ap, args.out, "--out")
    _cli.check_output_files(ap, OUTPUT_FLAG, outputs(args))
    files = [args.out / "data" / f"{b}.npz" for b in datasets.BENCHMARKS]
    found = [f for f in files if f.is_file()]
    if not found:
        ap.error(f"--out: no data sets in {args.out / 'data'} (run `python -m experiments reproduce` first)")
    sets = {f.stem: datasets.load(f) for f in found}
    all_stats = {name: stats(ds, robots.load(ds.robot)) for name, ds in sets.items()}
    text = markdown(all_stats)
    print(text)
    md, js = outputs(args)
    atomic_write(md, lambda fh: fh.write(text.encode()))
    atomic_write(js, lambda fh: fh.write(json.dumps(all_stats, indent=1).encode()))
    print(f"written: {md}, {js}")
    return 0
