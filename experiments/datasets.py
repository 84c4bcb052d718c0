"""The reproduction's data sets (DESIGN section 4): priors and perturbations, from a seed, saved.

Per benchmark: ``priors`` prior trajectories, each optimal for its own problem, and for each band
of end-effector displacement ``per_band`` perturbations (spread evenly over the priors).
Start and goal configurations are random configurations inside the joint limits moved onto the
target roll/pitch by a small IK solve, their end effectors 25-50 cm apart; each prior is the
Newton solution of its problem from the linear interpolation (priors that do not converge are
drawn again). (B), (C): the target point moves by a vector of the band's length in a uniformly
random direction; (A): the new goal configuration solves a small IK problem for the displaced
end-effector position at the target orientation, started from q_m.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torch_argmin import solve
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

from . import ik

FORMAT_VERSION = 1
BENCHMARKS = ("final-configuration", "via-point", "final-position")
BANDS = {"small": (0.0, 0.10), "medium": (0.10, 0.20), "large": (0.20, 0.30), "xlarge": (0.30, 0.40)}
_SEPARATION = (0.25, 0.50)  # metres between the start and goal end effectors of a prior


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

    def key(self) -> str:
        """A digest of the content: results computed on other data are never mixed in."""
        h = hashlib.sha256()
        for a in (self.xi_prior, self.p_prior, *self.context.values()):
            h.update(np.ascontiguousarray(a).tobytes())
        for name in sorted(self.bands):
            h.update(name.encode())
            h.update(np.ascontiguousarray(self.bands[name]["p_target"]).tobytes())
        return h.hexdigest()[:16]

    def problem(self, robot, index=None):
        """The benchmark's problem for priors ``index`` (default: all) with batched context."""
        ctx = {k: torch.as_tensor(v if index is None else v[index], dtype=robot.dtype, device=robot.device)
               for k, v in self.context.items()}
        return build_problem(self.benchmark, robot, self.T, self.bounds, ctx)


def build_problem(benchmark, robot, T, bounds, ctx):
    if benchmark == "final-configuration":
        return FinalConfiguration(robot, T=T, bounds=bounds)
    if benchmark == "via-point":
        return ViaPoint(robot, q_start=ctx["q_start"], x_goal=ctx["x_goal"], mid=T // 2, T=T, bounds=bounds)
    if benchmark == "final-position":
        return FinalPosition(robot, x_start=ctx["x_start"], T=T, bounds=bounds)
    raise ValueError(f"benchmark: expected one of {list(BENCHMARKS)}, got {benchmark!r}")


def _unit_vectors(n, gen, dtype):
    v = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return (v / v.norm(dim=1, keepdim=True)).to(dtype)


def _random_configs(robot, n, gen):
    u = torch.rand(n, robot.dof, generator=gen, dtype=torch.float64).to(robot.dtype)
    return robot.lower + (robot.upper - robot.lower) * u


def _clear_of_wrap(robot, a, b, T: int = 50, limit: float = 2.6):
    """Whether the linear interpolation from ``a`` to ``b`` keeps |roll| below ``limit`` (rad).

    The paper's orientation error ``roll - roll_d`` jumps by 2 pi where roll crosses +-pi; a
    start that crosses it is far from any sensible prior, so such pairs are drawn again."""
    s = torch.linspace(0, 1, T, dtype=a.dtype)[None, :, None]
    from torch_argmin.orientation import roll_pitch_yaw

    roll = roll_pitch_yaw(robot.fk(a[:, None] + s * (b - a)[:, None]).rotation)[..., 0]
    return roll.abs().amax(1) < limit


def _draw_endpoints(robot, n, gen, max_rounds=50):
    """``n`` pairs (q_start, q_goal) on the target orientation, end effectors 25-50 cm apart."""
    starts, goals = [], []
    for _ in range(max_rounds):
        q = _random_configs(robot, 8 * n, gen)
        q, res = ik.orient(robot, q, tol=1e-7, max_iters=50)
        q = q[res.converged]
        half = q.shape[0] // 2
        a, b = q[:half], q[half:2 * half]
        dist = (robot.fk(a).position - robot.fk(b).position).norm(dim=1)
        keep = (dist >= _SEPARATION[0]) & (dist <= _SEPARATION[1]) & _clear_of_wrap(robot, a, b)
        starts.append(a[keep])
        goals.append(b[keep])
        if sum(s.shape[0] for s in starts) >= n:
            break
    qs, qg = torch.cat(starts), torch.cat(goals)
    if qs.shape[0] < n:
        raise RuntimeError(f"could only draw {qs.shape[0]} of {n} start/goal pairs")
    return qs, qg


def _prior_problem(benchmark, robot, T, bounds, qs, qg):
    s = torch.linspace(0, 1, T, dtype=qs.dtype)[None, :, None]
    line = qs[:, None] + s * (qg - qs)[:, None]
    if benchmark == "final-configuration":
        ctx = {}
        p = torch.cat((qs, qg), 1)
    elif benchmark == "via-point":
        ctx = {"q_start": qs, "x_goal": robot.fk(qg).position}
        p = robot.fk(line[:, T // 2]).position
    else:
        ctx = {"x_start": robot.fk(qs).position}
        p = robot.fk(qg).position
    return build_problem(benchmark, robot, T, bounds, ctx), p, line, ctx


def generate(benchmark: str, robot, seed: int = 0, priors: int = 6, per_band: int = 180,
             bands=tuple(BANDS), T: int = 50, bounds: str = "paper", progress=None) -> Dataset:
    """Draw a data set; deterministic for a seed (and the same torch build)."""
    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark: expected one of {list(BENCHMARKS)}, got {benchmark!r}")
    gen = torch.Generator().manual_seed(seed * 1000 + BENCHMARKS.index(benchmark))
    kept = {"xi": [], "p": [], "qs": [], "qg": [], "ctx": []}
    for _ in range(20):
        need = priors - len(kept["xi"])
        if need <= 0:
            break
        qs, qg = _draw_endpoints(robot, need + 2, gen)
        prob, p, line, ctx = _prior_problem(benchmark, robot, T, bounds, qs, qg)
        res = solve(prob, p, line, tol=1e-8, max_iters=80)
        ok = torch.nonzero(res.converged).flatten()[:need]
        for i in ok.tolist():
            kept["xi"].append(res.xi[i])
            kept["p"].append(p[i])
            kept["qs"].append(qs[i])
            kept["qg"].append(qg[i])
            kept["ctx"].append({k: v[i] for k, v in ctx.items()})
        if progress:
            progress(f"{benchmark}: {len(kept['xi'])}/{priors} priors")
    if len(kept["xi"]) < priors:
        raise RuntimeError(f"{benchmark}: only {len(kept['xi'])} of {priors} priors converged")
    xi_prior = torch.stack(kept["xi"])
    p_prior = torch.stack(kept["p"])
    q_start, q_goal = torch.stack(kept["qs"]), torch.stack(kept["qg"])
    context = {k: torch.stack([c[k] for c in kept["ctx"]]).numpy() for k in (kept["ctx"][0] if kept["ctx"] else {})}
    out_bands = {}
    for band in bands:
        lo, hi = BANDS[band]
        prior = torch.arange(per_band) % priors
        length = lo + (hi - lo) * torch.rand(per_band, generator=gen, dtype=torch.float64)
        shift = _unit_vectors(per_band, gen, robot.dtype) * length[:, None].to(robot.dtype)
        if benchmark == "final-configuration":
            p_target, length = _configuration_targets(robot, q_start, q_goal, prior, length, gen, lo, hi)
        else:
            p_target = p_prior[prior] + shift
        out_bands[band] = {"prior": prior.numpy(), "p_target": p_target.numpy(),
                           "displacement": length.numpy()}
    return Dataset(benchmark, seed, T, bounds, xi_prior.numpy(), p_prior.numpy(), q_start.numpy(),
                   q_goal.numpy(), context, out_bands)


def _configuration_targets(robot, q_start, q_goal, prior, length, gen, lo, hi, rounds: int = 40):
    """(A): goal configurations whose end effector moved by ``length`` at the target orientation.

    Solved by IK from q_m; perturbations whose IK does not converge, or whose achieved
    displacement falls outside the band, are drawn again (in a new direction); after half the
    rounds, a perturbation that still fails moves on to the next prior (``prior`` is updated in
    place, so the data set records the prior actually used)."""
    n_priors = q_goal.shape[0]
    n = prior.shape[0]
    p_target = torch.zeros(n, 2 * robot.dof, dtype=robot.dtype)
    achieved = torch.zeros(n, dtype=torch.float64)
    todo = torch.arange(n)
    for _ in range(rounds):
        qm = q_goal[prior[todo]]
        shift = _unit_vectors(todo.numel(), gen, robot.dtype) * length[todo, None].to(robot.dtype)
        target = robot.fk(qm).position + shift
        qm_new, res = ik.orient(robot, qm, x_target=target, w_x=100.0, tol=1e-9, max_iters=100)
        moved = (robot.fk(qm_new).position - robot.fk(qm).position).norm(dim=1).double()
        miss = (robot.fk(qm_new).position - target).norm(dim=1)
        good = res.converged & (miss < 5e-3) & (moved >= lo) & (moved <= max(hi, lo + 1e-9))
        rows = todo[good]
        p_target[rows] = torch.cat((q_start[prior[rows]], qm_new[good]), 1)
        achieved[rows] = moved[good]
        todo = todo[~good]
        if todo.numel() == 0:
            break
        if _ >= rounds // 2:
            prior[todo] = (prior[todo] + 1) % n_priors
    if todo.numel():
        raise RuntimeError(f"final-configuration: {todo.numel()} goal configurations could not be "
                           f"placed {lo:.2f}-{hi:.2f} m away at the target orientation")
    return p_target, achieved


def save(ds: Dataset, path: Path) -> None:
    """Write ``ds`` as a versioned ``.npz`` atomically."""
    arrays = {"format_version": np.array(FORMAT_VERSION), "seed": np.array(ds.seed), "T": np.array(ds.T),
              "benchmark": np.array(ds.benchmark), "bounds": np.array(ds.bounds),
              "xi_prior": ds.xi_prior, "p_prior": ds.p_prior, "q_start": ds.q_start, "q_goal": ds.q_goal,
              "bands": np.array(json.dumps(sorted(ds.bands)))}
    for k, v in ds.context.items():
        arrays[f"context/{k}"] = v
    for band, d in ds.bands.items():
        for k, v in d.items():
            arrays[f"band/{band}/{k}"] = v
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def load(path: Path) -> Dataset:
    with np.load(path, allow_pickle=False) as z:
        version = int(z["format_version"])
        if version != FORMAT_VERSION:
            raise ValueError(f"{path}: data set format version {version}, expected {FORMAT_VERSION}")
        bands = json.loads(str(z["bands"]))
        ctx = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("context/")}
        out_bands = {b: {k: z[f"band/{b}/{k}"] for k in ("prior", "p_target", "displacement")} for b in bands}
        return Dataset(str(z["benchmark"]), int(z["seed"]), int(z["T"]), str(z["bounds"]), z["xi_prior"],
                       z["p_prior"], z["q_start"], z["q_goal"], ctx, out_bands)


def load_or_generate(path: Path, benchmark, robot, seed, priors, per_band, bands, T, bounds,
                     progress=None) -> Dataset:
    """Reuse the saved data set when it has this version, seed and size; else refuse to mix.

    A file that exists but was made with other settings raises, naming the difference: delete it
    or choose another output folder.
    """
    path = Path(path)
    if path.exists():
        ds = load(path)
        want = dict(benchmark=benchmark, seed=seed, T=T, bounds=bounds, priors=priors)
        got = dict(benchmark=ds.benchmark, seed=ds.seed, T=ds.T, bounds=ds.bounds, priors=ds.xi_prior.shape[0])
        sizes = {b: int(d["prior"].shape[0]) for b, d in ds.bands.items()}
        wrong = {b: n for b, n in sizes.items() if b in bands and n != per_band}
        if want != got or wrong:
            diff = {k: (got[k], want[k]) for k in want if got[k] != want[k]}
            diff.update({f"per_band[{b}]": (n, per_band) for b, n in wrong.items()})
            raise ValueError(f"{path} holds a data set made with other settings (saved, asked): {diff}. "
                             "Use another --out folder or delete the file.")
        missing = [b for b in bands if b not in ds.bands]
        if not missing:
            return ds
        # More bands than were saved: draw the whole set again with all bands in their canonical
        # order (a seed gives the same draws), and use it only if the saved bands come out equal.
        union = tuple(b for b in BANDS if b in ds.bands or b in bands)
        full = generate(benchmark, robot, seed, priors, per_band, union, T, bounds, progress)
        same = np.array_equal(full.xi_prior, ds.xi_prior) and all(
            np.array_equal(full.bands[b]["p_target"], ds.bands[b]["p_target"]) for b in ds.bands)
        if not same:
            raise ValueError(f"{path} holds bands {sorted(ds.bands)}; adding {missing} with seed {seed} would "
                             "not reproduce the saved ones (they were drawn in another band order). "
                             "Use another --out folder.")
        save(full, path)
        return full
    ds = generate(benchmark, robot, seed, priors, per_band, bands, T, bounds, progress)
    save(ds, path)
    return ds
