"""Figures of a reproduction run (matplotlib, headless): the paper's Figs. 2-7 analogs."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from . import datasets, metrics, registry, report  # noqa: E402
from ._files import atomic_write  # noqa: E402

LABELS = {"orientation_gap": "orientation gap (rad)", "residual_ratio": "task residual ratio (-)",
          "smoothness_gap": "smoothness gap (rad)"}
NAMES = {"alg1-paper": "Alg. 1 (paper)", "alg1-damped": "Alg. 1, damped Cholesky", "alg1-active": "Alg. 1, bound-aware",
         "alg1-active-polish1": "Alg. 1, bound-aware + 1 Newton step",
         "alg1-active-maxeta": "Alg. 1, bound-aware, largest lowering eta", "alg1-exact": "exact adaptation"}
COLORS = {"alg1-paper": "tab:blue", "alg1-damped": "tab:purple", "alg1-active": "tab:orange",
          "alg1-active-polish1": "tab:green", "alg1-active-maxeta": "tab:brown", "alg1-exact": "tab:red"}


def save(fig, path: Path, dpi: int = 150) -> Path:
    """Lay out ``fig``, write it to ``path`` (its folder made if needed) and close it."""
    fig.tight_layout()
    path = Path(path)
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))  # whole or not at all
    finally:
        plt.close(fig)
    return path


def _hist(path: Path, bench: str, band: str, entry: dict, methods) -> Path:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, label) in zip(axes, LABELS.items()):
        vals = [entry["metrics"][m][key] for m in methods]
        hi = max(float(np.max(v)) for v in vals)
        hi = max(hi, metrics.THRESHOLDS[key] * 1.5)
        bins = np.linspace(0.0 if key != "residual_ratio" else min(0.0, min(float(np.min(v)) for v in vals)),
                           hi, 30)
        for m, v in zip(methods, vals):
            ax.hist(v, bins=bins, alpha=0.55, label=NAMES.get(m, m), color=COLORS.get(m))
        ax.axvline(metrics.THRESHOLDS[key], color="k", ls="--", lw=1, label=f"threshold {metrics.THRESHOLDS[key]}")
        ax.set_xlabel(label)
        ax.set_ylabel("perturbations")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{bench}: {band} band ({datasets.BANDS[band][0] * 100:.0f}-{datasets.BANDS[band][1] * 100:.0f} cm), "
                 f"n = {entry['n']}, against the Newton re-solve")
    return save(fig, path, dpi=120)


def _quartiles(path: Path, bench: str, per_band: dict, methods) -> Path:
    bands = [b for b in datasets.BANDS if b in per_band]
    x = np.arange(len(bands))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, label) in zip(axes, LABELS.items()):
        for m in methods:
            q = np.array([np.percentile(per_band[b]["metrics"][m][key], [25, 50, 75]) for b in bands])
            ax.plot(x, q[:, 1], "o-", color=COLORS.get(m), label=f"{NAMES.get(m, m)}: median")
            ax.fill_between(x, q[:, 0], q[:, 2], color=COLORS.get(m), alpha=0.2)
        ax.axhline(metrics.THRESHOLDS[key], color="k", ls="--", lw=1, label="paper's threshold")
        ax.set_xticks(x, [f"{b}\n{datasets.BANDS[b][0] * 100:.0f}-{datasets.BANDS[b][1] * 100:.0f} cm" for b in bands])
        ax.set_xlabel("perturbation band")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{bench}: quartiles across bands (line: median, band: 25-75 %)")
    return save(fig, path, dpi=120)


def _sphere(ax, centre, radius, color, label):
    """A wireframe sphere of ``radius`` at ``centre (3,)`` on the 3-D axes."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    ax.plot_wireframe(centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
                      centre[2] + radius * np.cos(v), color=color, lw=0.5, alpha=0.6, label=label)


def _most_obstructed(ds, band: str, robot) -> int:
    """The perturbation whose moved obstacle comes nearest the prior (the smallest clearance of the
    prior at the perturbation's parameter): where the adaptation has to go round it."""
    as_t = lambda a: torch.as_tensor(a, dtype=robot.dtype)  # noqa: E731
    prior = ds.bands[band]["prior"]
    problem = ds.problem(robot, prior)
    with torch.no_grad():
        clear = problem.clearance(as_t(ds.xi_prior)[torch.as_tensor(prior)], as_t(ds.bands[band]["p_target"]))
    return int(clear.argmin())


def _paths3d(path: Path, bench: str, band: str, entry: dict, robot, index: int | None = None) -> Path:
    ds, run = entry["ds"], entry["run"]
    obstacle = bench in registry.OBSTACLES
    if index is None:
        index = _most_obstructed(ds, band, robot) if obstacle else 0
    prior = int(ds.bands[band]["prior"][index])
    as_t = lambda a: torch.as_tensor(a, dtype=robot.dtype)
    curves = {"prior": as_t(ds.xi_prior[prior]), "adapted (Alg. 1, paper)": as_t(run["alg1-paper/xi"][index]),
              "adapted (bound-aware + 1 Newton step)": as_t(run["alg1-active-polish1/xi"][index]),
              "re-solved (Newton, warm start)": as_t(run["newton/xi"][index])}
    styles = {"prior": ("tab:blue", "-"), "adapted (Alg. 1, paper)": ("tab:green", "-"),
              "adapted (bound-aware + 1 Newton step)": ("tab:olive", ":"),
              "re-solved (Newton, warm start)": ("tab:red", "--")}
    fig = plt.figure(figsize=(6.5, 5.5))
    ax = fig.add_subplot(projection="3d")
    with torch.no_grad():
        for name, xi in curves.items():
            x = robot.fk(xi).position.numpy()
            c, ls = styles[name]
            ax.plot(x[:, 0], x[:, 1], x[:, 2], ls, color=c, label=name)
        p = as_t(ds.bands[band]["p_target"][index : index + 1])
        tgt = registry.target_position(ds.problem(robot, [prior]), p)[0].numpy()
        ax.scatter(*tgt, color="k", marker="*", s=80, label="target")
        if obstacle:  # the obstacle where the prior was planned, and where it moved
            from .obstacle_task import RADIUS

            _sphere(ax, ds.p_prior[prior][:3], RADIUS, "tab:gray", "obstacle (prior)")
            _sphere(ax, ds.bands[band]["p_target"][index][:3], RADIUS, "k", "obstacle (moved)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    disp = ds.bands[band]["displacement"][index]
    ax.set_title(f"{bench}: end-effector paths, {band} band ({disp * 100:.1f} cm)")
    ax.legend(fontsize=7, loc="upper left")
    return save(fig, path, dpi=120)


def draw(folder: Path, robot, found: dict, methods) -> list:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for bench, per_band in found.items():
        band = report.shown_band(per_band)
        hist, quartiles, paths = report.figure_files(folder, bench, band)
        written.append(_hist(hist, bench, band, per_band[band], methods))
        written.append(_quartiles(quartiles, bench, per_band, methods))
        written.append(_paths3d(paths, bench, band, per_band[band], robot))
    return written

