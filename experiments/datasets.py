"""The reproduction's data sets: planner-like priors and their perturbations, from a seed, saved.

Per benchmark: ``priors`` prior trajectories, each optimal for its own problem, and for each band
of end-effector displacement ``per_band`` perturbations (spread evenly over the priors), drawn by
:mod:`experiments.sampling` (how the tasks are made planner-like is written there). This module
holds them (:class:`Dataset`), draws one from a seed (:func:`generate`), saves and loads it
(:func:`save`, :func:`load`) and reuses a saved one (:func:`load_or_generate`).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torch_argmin.trajectory import PAPER_T

from . import registry, sampling
from ._files import FileError, UnreadableFile, atomic_write, fault_point, read_npz, warn
from .sampling import BANDS, DIRECTIONS

FORMAT_VERSION = 3  # the data sets of planner-like tasks with dexterous goals (older versions: CHANGELOG.md)
BENCHMARKS = registry.BENCHMARKS


@dataclass
class Dataset:
    """Priors and perturbations of one benchmark (numpy float64 arrays).

    xi_prior (P, T, d), p_prior (P, m), q_start (P, d), q_goal (P, d), context: name -> (P, k);
    per band: prior index (N,) and p_target (N, m), displacement (N,) metres.
    """

    benchmark: str
    seed: int
    T: int
    bounds: str
    xi_prior: np.ndarray
    p_prior: np.ndarray
    q_start: np.ndarray
    q_goal: np.ndarray
    context: dict
    bands: dict  # band -> {"prior": (N,), "p_target": (N, m), "displacement": (N,)}
    rejected: dict = None  # draws the generator rejected, by reason ("goal dexterity": drawn goals)
    direction: str = "random"  # how (B), (C) targets move: "random" or "authors"
    robot: str = "panda"  # the arm (registry name)

    def key(self) -> str:
        """A digest of the priors and their problems (what every band shares): bands added to the
        data set later leave it unchanged. With :meth:`band_key`, results computed on other data
        are never mixed in."""
        arm = "" if self.robot == "panda" else f"|robot={self.robot}"  # (Panda keys as before)
        h = hashlib.sha256(f"{self.benchmark}|T={self.T}|bounds={self.bounds}{arm}".encode())
        for name in sorted(self.context):
            h.update(name.encode())
            h.update(np.ascontiguousarray(self.context[name]).tobytes())
        for a in (self.xi_prior, self.p_prior):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def band_key(self, band: str) -> str:
        """A digest of one band's perturbations on these priors: what a result of the band (a run
        file, an SLSQP sample) was computed from. Other bands, added or not, leave it unchanged."""
        if band not in self.bands:
            raise KeyError(f"band: expected one of the data set's bands {sorted(self.bands)}, got {band!r}")
        h = hashlib.sha256(f"{self.key()}|{band}".encode())
        for name in ("prior", "p_target"):
            h.update(np.ascontiguousarray(self.bands[band][name]).tobytes())
        return h.hexdigest()[:16]

    def inputs(self, band: str, robot):
        """One band as tensors on the robot's dtype and device: ``(problem, xi_prior (N, T, d),
        p_prior (N, m), p_target (N, m))``, each perturbation beside its prior."""
        if getattr(robot, "name", self.robot) != self.robot:
            raise ValueError(f"robot: this data set was drawn for {self.robot!r}, got {robot.name!r} "
                             f"(load it with robots.load({self.robot!r}))")
        d = self.bands[band]
        prior = torch.as_tensor(d["prior"])
        as_t = lambda a: torch.as_tensor(a, dtype=robot.dtype, device=robot.device)
        return self.problem(robot, d["prior"]), as_t(self.xi_prior)[prior], as_t(self.p_prior)[prior], \
            as_t(d["p_target"])

    def problem(self, robot, index=None):
        """The benchmark's problem for priors ``index`` (default: all) with batched context."""
        ctx = {k: torch.as_tensor(v if index is None else v[index], dtype=robot.dtype, device=robot.device)
               for k, v in self.context.items()}
        return registry.context_problem(self.benchmark, robot, self.T, self.bounds, ctx)


def generate(benchmark: str, robot, seed: int = 0, priors: int = 6, per_band: int = 180,
             bands=tuple(BANDS), T: int = PAPER_T, bounds: str = "paper", progress=None,
             direction: str = "random") -> Dataset:
    """Draw a data set; deterministic for a seed (and the same torch build): the priors, then
    each band's perturbations, from the benchmark's random stream of ``seed``."""
    registry.check_benchmark(benchmark)
    if direction not in DIRECTIONS:
        raise ValueError(f"direction: expected one of {list(DIRECTIONS)}, got {direction!r}")
    gen = sampling.stream(seed, BENCHMARKS.index(benchmark))
    lo, hi = sampling.problem_box(robot, T, bounds)
    if benchmark in registry.OBSTACLES:  # the via-point priors, then an obstacle placed beside each
        from .obstacle_task import place

        kept, rejected = sampling.draw_priors("via-point", robot, priors, gen, lo, hi, T, bounds, progress)
        kept = place(robot, kept, gen, T, bounds)
    else:
        kept, rejected = sampling.draw_priors(benchmark, robot, priors, gen, lo, hi, T, bounds, progress)
    configuration = registry.target_is_configuration(registry.context_problem(benchmark, robot, T, bounds,
                                                                              kept["context"]))
    out_bands = {}
    for band in bands:
        prior, p_target, length = sampling.perturbations(robot, band, per_band, kept, gen, lo, hi, configuration,
                                                         direction)
        out_bands[band] = {"prior": prior.numpy(), "p_target": p_target.numpy(), "displacement": length.numpy()}
    if progress:
        progress(f"{benchmark}: priors rejected by the filters: {rejected}")
    context = {k: v.numpy() for k, v in kept["context"].items()}
    return Dataset(benchmark, seed, T, bounds, kept["xi"].numpy(), kept["p"].numpy(), kept["q_start"].numpy(),
                   kept["q_goal"].numpy(), context, out_bands, rejected, direction, robot.name)


def save(ds: Dataset, path: Path) -> None:
    """Write ``ds`` as a versioned ``.npz`` atomically (fsynced, the mode of a new file)."""
    arrays = {"format_version": np.array(FORMAT_VERSION), "seed": np.array(ds.seed), "T": np.array(ds.T),
              "benchmark": np.array(ds.benchmark), "bounds": np.array(ds.bounds),
              "xi_prior": ds.xi_prior, "p_prior": ds.p_prior, "q_start": ds.q_start, "q_goal": ds.q_goal,
              "bands": np.array(json.dumps(sorted(ds.bands))), "rejected": np.array(json.dumps(ds.rejected or {})),
              "direction": np.array(ds.direction), "robot": np.array(ds.robot)}
    for k, v in ds.context.items():
        arrays[f"context/{k}"] = v
    for band, d in ds.bands.items():
        for k, v in d.items():
            arrays[f"band/{band}/{k}"] = v
    fault_point("dataset")
    atomic_write(Path(path), lambda fh: np.savez(fh, **arrays))


_FIELDS = ("seed", "T", "benchmark", "bounds", "xi_prior", "p_prior", "q_start", "q_goal", "bands", "direction")
_BAND_FIELDS = ("prior", "p_target", "displacement")
_REGENERATE = "delete it to regenerate it (or choose another --out)"


def load(path: Path) -> Dataset:
    """The data set saved at ``path``; a file that is not one (truncated, foreign, of another
    format version) raises a :class:`~experiments._files.FileError` naming it."""
    z = read_npz(path, ("format_version",), advice=_REGENERATE)
    version = int(z["format_version"])
    if version != FORMAT_VERSION:
        raise FileError(f"{path}: data set format version {version}, expected {FORMAT_VERSION}: it was "
                        f"made by an older task generator; {_REGENERATE}")
    try:
        bands = json.loads(str(z["bands"]))
    except (KeyError, ValueError):
        bands = None
    missing = [k for k in _FIELDS if k not in z]
    if isinstance(bands, list):
        missing += [f"band/{b}/{k}" for b in bands for k in _BAND_FIELDS if f"band/{b}/{k}" not in z]
    if missing or not isinstance(bands, list):
        raise UnreadableFile(path, f"not a data set of this version (missing or unreadable: "
                                   f"{missing or ['bands']})", _REGENERATE)
    ctx = {k.split("/", 1)[1]: z[k] for k in z if k.startswith("context/")}
    out_bands = {b: {k: z[f"band/{b}/{k}"] for k in _BAND_FIELDS} for b in bands}
    rejected = json.loads(str(z["rejected"])) if "rejected" in z else {}
    return Dataset(str(z["benchmark"]), int(z["seed"]), int(z["T"]), str(z["bounds"]), z["xi_prior"],
                   z["p_prior"], z["q_start"], z["q_goal"], ctx, out_bands, rejected, str(z["direction"]),
                   str(z["robot"]) if "robot" in z else "panda")


def _load_cache(path: Path):
    """The data set at ``path``, or None (with a warning naming the file) when it cannot be read
    or is of another format version."""
    try:
        return load(path)
    except UnreadableFile as err:
        warn(f"{err.path}: {err.reason}; it is only a cache: drawing it again")
    except FileError as err:
        warn(f"{err}; it is only a cache: drawing it again")
    return None


def load_or_generate(path: Path, benchmark, robot, seed, priors, per_band, bands, T, bounds,
                     progress=None, direction: str = "random", cache: bool = False) -> Dataset:
    """Reuse the saved data set when it has this version, seed and size; else refuse to mix.

    A file that exists but was made with other settings raises, naming the difference: delete it
    or choose another output folder. A file that cannot be read (truncated, foreign) raises too,
    naming it, unless ``cache`` (a benchmark's private copy): then it is drawn again, with a
    warning.
    """
    path = Path(path)
    ds = (_load_cache(path) if cache else load(path)) if path.exists() else None
    if ds is not None:
        want = dict(benchmark=benchmark, seed=seed, T=T, bounds=bounds, priors=priors, direction=direction,
                    robot=robot.name)
        got = dict(benchmark=ds.benchmark, seed=ds.seed, T=ds.T, bounds=ds.bounds, priors=ds.xi_prior.shape[0],
                   direction=ds.direction, robot=ds.robot)
        sizes = {b: int(d["prior"].shape[0]) for b, d in ds.bands.items()}
        wrong = {b: n for b, n in sizes.items() if b in bands and n != per_band}
        if want != got or wrong:
            diff = {k: (got[k], want[k]) for k in want if got[k] != want[k]}
            diff.update({f"per_band[{b}]": (n, per_band) for b, n in wrong.items()})
            raise FileError(f"{path} holds a data set made with other settings (saved, asked): {diff}. "
                            "Use another --out folder or delete the file.")
        missing = [b for b in bands if b not in ds.bands]
        if not missing:
            return ds
        # More bands than were saved: draw the whole set again with all bands in their canonical
        # order (a seed gives the same draws), and use it only if the saved bands come out equal.
        union = tuple(b for b in BANDS if b in ds.bands or b in bands)
        full = generate(benchmark, robot, seed, priors, per_band, union, T, bounds, progress, direction)
        same = all(full.band_key(b) == ds.band_key(b) for b in ds.bands)
        if not same:
            raise FileError(f"{path} holds bands {sorted(ds.bands)}; adding {missing} with seed {seed} would "
                            "not reproduce the saved ones (they were drawn in another band order). "
                            "Use another --out folder.")
        save(full, path)
        return full
    ds = generate(benchmark, robot, seed, priors, per_band, bands, T, bounds, progress, direction)
    save(ds, path)
    return ds
