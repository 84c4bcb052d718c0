"""The reproduction's data sets: planner-like priors and their perturbations, from a seed, saved.

Per benchmark: ``priors`` prior trajectories, each optimal for its own problem, and for each band
of end-effector displacement ``per_band`` perturbations (spread evenly over the priors). The tasks
are made to look like a planner's (as the paper's do):

- a goal is a random configuration from the middle half of the problem's bounds (after a 15
  degree margin), moved onto the target roll/pitch by an IK that moves the joints least, its
  end effector 35-80 % of the arm's reach from the shoulder, and in the arm's dexterous region:
  the least joint motion that moves its end effector at the target roll/pitch
  (:func:`goal_motion`, rad per metre) is among the lowest :data:`GOAL_QUANTILE` of such
  configurations (for the Panda about 2.8 rad/m, against 3.2 at the median);
- its start is reached from it by continuation (straight end-effector steps of 3 cm, each an IK
  solve from the previous configuration, the joints moving least), so start and goal share an
  IK branch; the end effectors are 50-120 cm apart, the start inside the same margin box and
  its end effector also 35-80 % of the reach from the shoulder. (The
  goal is drawn first because its conditioning is what the (A) perturbations feel; a path
  followed back is the same path.)
- the prior is the Newton solution from the joint-space line; it is kept only if its worst
  roll/pitch error is <= 0.1 rad and at most 2 way-points touch a bound (rejections are counted
  and reported);
- (A) a perturbed goal: the goal's end effector displaced by a vector in the band, reached from
  ``q_m`` by continuation at the target orientation (least joint motion); (B), (C): the target
  point moves by a vector of the band's length in a random direction, or, with
  ``direction="authors"``, each coordinate by a uniform amount in the band (always towards
  +x+y+z, as the authors' data).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torch_argmin import solve, tasks
from torch_argmin.trajectory import FinalConfiguration

from . import registry
from ._files import FileError, UnreadableFile, atomic_write, fault_point, read_npz, warn

FORMAT_VERSION = 3  # 2: planner-like tasks (continuation IK, prior filters); 3: dexterous goals
BENCHMARKS = registry.BENCHMARKS
BANDS = {"small": (0.0, 0.10), "medium": (0.10, 0.20), "large": (0.20, 0.30), "xlarge": (0.30, 0.40)}
# The distance (m) between the end effectors of a prior's start and goal: at least, at most (the
# start is drawn this far from the goal in a random direction)
SEPARATION = (0.50, 1.20)
MARGIN = 15.0 * 3.141592653589793 / 180.0  # goals and starts this far inside the problem's bounds (rad)
MAX_ORIENTATION_ERROR = 0.1  # rad: a prior must satisfy the orientation task
MAX_AT_BOUND = 2  # way-points of a prior that may touch a bound
_STEP = 0.03  # metres per continuation step
SPREAD = 0.5  # goals are drawn from the middle half of the (margin) box, where planners work
REACH = (0.35, 0.80)  # end effector's distance from the shoulder, as fractions of the arm's reach
DIRECTIONS = ("random", "authors")
GOAL_QUANTILE = 0.03  # goals are kept within this lowest fraction of joint motion per metre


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


def _unit_vectors(n, gen, dtype):
    v = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return (v / v.norm(dim=1, keepdim=True)).to(dtype)


def problem_box(robot, T, bounds):
    """The joint box ``(lower, upper)`` (each ``(d,)``) that the benchmark's problems use."""
    prob = FinalConfiguration(robot, T=4, bounds=bounds)
    return prob.lower[0], prob.upper[0]


def orientation_error(robot, q: torch.Tensor) -> torch.Tensor:
    """``max(|roll - roll_d|, |pitch - pitch_d|)`` of ``q (..., d)``: ``(...)`` (rad)."""
    from torch_argmin.orientation import roll_pitch_yaw

    rpy = roll_pitch_yaw(robot.fk(q).rotation)
    roll_d, pitch_d = tasks.task_orientation(robot)
    return torch.maximum((rpy[..., 0] - roll_d).abs(), (rpy[..., 1] - pitch_d).abs())


def _shoulder(robot, q):
    """The shoulder: the origin of the second joint, ``(N, 3)``."""
    return robot.joint_positions(q)[:, 1]


def max_reach(robot) -> float:
    """The largest end-effector distance from the shoulder over 4000 random configurations (m)."""
    g = torch.Generator().manual_seed(12345)
    q = robot.lower + (robot.upper - robot.lower) * torch.rand(4000, robot.dof, generator=g, dtype=torch.float64).to(robot.dtype)
    return float((robot.fk(q).position - _shoulder(robot, q)).norm(dim=1).max())


def _in_reach(robot, q, x, r_max):
    r = (x - _shoulder(robot, q)).norm(dim=1)
    return (r >= REACH[0] * r_max) & (r <= REACH[1] * r_max) & (x[:, 2] > 0.1)


def _draw_oriented(robot, n, gen, lo, hi, r_max):
    """``n`` configurations inside ``[lo, hi]`` shrunk by the margin, on the target roll/pitch,
    their end effectors within the comfortable part of the reach (:data:`REACH`)."""
    inner_lo, inner_hi = lo + MARGIN, hi - MARGIN
    out = []
    for _ in range(50):
        u = torch.rand(4 * n, robot.dof, generator=gen, dtype=torch.float64).to(robot.dtype) - 0.5
        q = 0.5 * (inner_lo + inner_hi) + SPREAD * (inner_hi - inner_lo) * u
        q, res = tasks.orient(robot, q, tol=1e-9, max_iters=60, lower=inner_lo, upper=inner_hi)
        x = robot.fk(q).position
        keep = res.converged & (orientation_error(robot, q) < 1e-3) & _in_reach(robot, q, x, r_max)
        out.append(q[keep])
        if sum(o.shape[0] for o in out) >= n:
            break
    q = torch.cat(out)
    if q.shape[0] < n:
        raise RuntimeError(f"could only draw {q.shape[0]} of {n} oriented configurations")
    return q[:n]


def _sphere(k: int = 256) -> torch.Tensor:
    """``k`` unit vectors spread evenly over the sphere (a Fibonacci lattice): ``(k, 3)``."""
    i = torch.arange(k, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = i * (3.0 - 5.0 ** 0.5) * 3.141592653589793
    r = (1.0 - z * z).sqrt()
    return torch.stack((r * phi.cos(), r * phi.sin(), z), 1)


def goal_motion(robot, q: torch.Tensor) -> torch.Tensor:
    """How far the joints must move per metre of end-effector motion at ``q (N, d)``: ``(N,)``
    (rad/m).

    The least-norm joint velocity that moves the end effector at unit speed while holding roll
    and pitch (the world-frame angular velocity's x and y stay zero: roll and pitch depend only on
    the world z axis seen from the end effector), median over directions of the motion. What an
    (A) perturbation of a goal at ``q`` costs in joint space, to first order. Where the five
    constraints cannot all be met (fewer than 5 joints, or a singular configuration that cannot
    move the end effector in some direction while holding roll and pitch) the motion is ``inf``:
    such a goal is never dexterous. (Joint motion is a norm over all joints, so for arms
    with prismatic joints it mixes metres with radians.)"""
    jac = robot.jacobian(q)[..., :5, :].to(torch.float64)  # linear x y z, angular x y
    u = _sphere().to(jac)  # (k, 3)
    least = torch.linalg.pinv(jac)[..., :3]  # (N, d, 3): joint velocity per end-effector velocity
    v = least @ u.T  # (N, d, k)
    want = torch.cat((u.T, torch.zeros(2, u.shape[0], dtype=jac.dtype, device=jac.device)))  # (5, k)
    met = ((jac @ v) - want).abs().amax(dim=(-2, -1)) <= 1e-8
    motion = v.norm(dim=-2).median(dim=-1).values
    return torch.where(met, motion, torch.full_like(motion, float("inf"))).to(q.dtype)


_MOTION_LIMITS = {}


def goal_motion_limit(robot, lo, hi) -> float:
    """The :data:`GOAL_QUANTILE` quantile of :func:`goal_motion` over 2000 configurations drawn as
    goals are (a fixed seed and its own generator, so the same for every data set of the arm and
    bounds; computed once per process and settings)."""
    key = (robot.name, str(robot.dtype), str(robot.device), tuple(lo.tolist()), tuple(hi.tolist()),
           GOAL_QUANTILE, REACH, SPREAD, MARGIN)
    if key not in _MOTION_LIMITS:
        g = torch.Generator().manual_seed(2024)
        q = _draw_oriented(robot, 2000, g, lo, hi, max_reach(robot))
        _MOTION_LIMITS[key] = float(torch.quantile(goal_motion(robot, q).double(), GOAL_QUANTILE))
    return _MOTION_LIMITS[key]


def _start_points(robot, qg, gen, r_max, tries: int = 32):
    """For goals ``qg (N, d)``: start points 50-120 cm from each goal's end effector in a random
    direction, the first of ``tries`` draws that lies in the comfortable reach (goals without one
    are dropped). Returns ``(qg (M, d), x_start (M, 3))``."""
    n = qg.shape[0]
    xg = robot.fk(qg).position
    length = SEPARATION[0] + (SEPARATION[1] - SEPARATION[0]) * torch.rand(n, tries, generator=gen,
                                                                            dtype=torch.float64)
    x = xg[:, None] + _unit_vectors(n * tries, gen, robot.dtype).reshape(n, tries, 3) * length[..., None].to(robot.dtype)
    fits = _in_reach(robot, qg.repeat_interleave(tries, 0), x.reshape(-1, 3), r_max).reshape(n, tries)
    first = fits.to(torch.int8).argmax(1)
    found = fits.any(1)
    return qg[found], x[torch.arange(n, device=x.device), first][found]


_ENDPOINT_ROUNDS = 30  # rounds of goal draws before the generator gives up


def _draw_endpoints(robot, n, gen, lo, hi):
    """``n`` pairs (q_start, q_goal) on the target orientation, the goal in the dexterous region
    (:func:`goal_motion` within :func:`goal_motion_limit`), the start reached from it by
    continuation, end effectors 50-120 cm apart, both inside the margin box. Also returns how
    many drawn goals the dexterity limit rejected."""
    r_max = max_reach(robot)
    limit = goal_motion_limit(robot, lo, hi)
    inner_lo, inner_hi = lo + MARGIN, hi - MARGIN
    starts, goals, rejected = [], [], 0
    for _ in range(_ENDPOINT_ROUNDS):
        qg = _draw_oriented(robot, 16 * n, gen, lo, hi, r_max)
        dexterous = goal_motion(robot, qg) <= limit
        rejected += int((~dexterous).sum())
        qg = qg[dexterous]
        qg, xs = _start_points(robot, qg, gen, r_max)
        qs, ok = tasks.reach(robot, qg, xs, _STEP, lower=inner_lo, upper=inner_hi)
        reached = (robot.fk(qs).position - xs).norm(dim=1) < 5e-3
        keep = ok & reached & (orientation_error(robot, qs) < 1e-2) & _in_reach(robot, qs, xs, r_max)
        starts.append(qs[keep])
        goals.append(qg[keep])
        if sum(s.shape[0] for s in starts) >= n:
            break
    qs, qg = torch.cat(starts), torch.cat(goals)
    if qs.shape[0] < n:
        raise RuntimeError(f"could only draw {qs.shape[0]} of {n} start/goal pairs: {rejected} drawn goals "
                           f"were outside the dexterous region (joint motion above {limit:.3g} rad/m, the "
                           f"lowest {100 * GOAL_QUANTILE:g} % of the arm's oriented configurations), and the "
                           "continuation to a start failed for the others")
    return qs[:n], qg[:n], rejected


COLD_STREAM = 777  # offset of the cold-start endpoints' random stream (the data sets use 0, 1, 2)


def endpoints(robot, n: int, seed: int = 0, bounds: str = "paper"):
    """``n`` start / goal pairs ``(n, d)`` each, drawn as the data sets' priors are (dexterous goal,
    start by continuation, the same limits), from a random stream of their own: tasks to solve
    from the straight line between them (the solver's cold starts). Deterministic for a seed."""
    gen = torch.Generator().manual_seed(seed * 1000 + COLD_STREAM)
    lo, hi = problem_box(robot, 2, bounds)
    qs, qg, _ = _draw_endpoints(robot, n, gen, lo, hi)
    return qs, qg


def _prior_problem(benchmark, robot, T, bounds, qs, qg):
    return registry.task_problem(benchmark, robot, qs, qg, T, bounds)


def prior_quality(robot, xi: torch.Tensor, lo, hi):
    """Worst orientation error ``(P,)`` (rad) and way-points touching a bound ``(P,)`` of priors."""
    worst = orientation_error(robot, xi).amax(1)
    touch = ((xi <= lo + 1e-6) | (xi >= hi - 1e-6)).any(-1).sum(1)
    return worst, touch


def generate(benchmark: str, robot, seed: int = 0, priors: int = 6, per_band: int = 180,
             bands=tuple(BANDS), T: int = 50, bounds: str = "paper", progress=None,
             direction: str = "random") -> Dataset:
    """Draw a data set; deterministic for a seed (and the same torch build)."""
    registry.check_benchmark(benchmark)
    if direction not in DIRECTIONS:
        raise ValueError(f"direction: expected one of {list(DIRECTIONS)}, got {direction!r}")
    gen = torch.Generator().manual_seed(seed * 1000 + BENCHMARKS.index(benchmark))
    lo, hi = problem_box(robot, T, bounds)
    kept = {"xi": [], "p": [], "qs": [], "qg": [], "ctx": []}
    rejected = {"goal dexterity": 0, "not converged": 0, "orientation": 0, "at bound": 0}
    for _ in range(30):
        need = priors - len(kept["xi"])
        if need <= 0:
            break
        qs, qg, clumsy = _draw_endpoints(robot, need + 2, gen, lo, hi)
        rejected["goal dexterity"] += clumsy
        prob, p, line, ctx = _prior_problem(benchmark, robot, T, bounds, qs, qg)
        res = solve(prob, p, line, tol=1e-8, max_iters=150)
        worst, touch = prior_quality(robot, res.xi, lo, hi)
        rejected["not converged"] += int((~res.converged).sum())
        rejected["orientation"] += int((res.converged & (worst > MAX_ORIENTATION_ERROR)).sum())
        rejected["at bound"] += int((res.converged & (worst <= MAX_ORIENTATION_ERROR) & (touch > MAX_AT_BOUND)).sum())
        good = res.converged & (worst <= MAX_ORIENTATION_ERROR) & (touch <= MAX_AT_BOUND)
        for i in torch.nonzero(good).flatten()[:need].tolist():
            kept["xi"].append(res.xi[i])
            kept["p"].append(p[i])
            kept["qs"].append(qs[i])
            kept["qg"].append(qg[i])
            kept["ctx"].append({k: v[i] for k, v in ctx.items()})
        if progress:
            progress(f"{benchmark}: {len(kept['xi'])}/{priors} priors (rejected so far: {rejected})")
    if len(kept["xi"]) < priors:
        raise RuntimeError(f"{benchmark}: only {len(kept['xi'])} of {priors} priors passed (rejected: {rejected})")
    xi_prior = torch.stack(kept["xi"])
    p_prior = torch.stack(kept["p"])
    q_start, q_goal = torch.stack(kept["qs"]), torch.stack(kept["qg"])
    context = {k: torch.stack([c[k] for c in kept["ctx"]]).numpy() for k in (kept["ctx"][0] if kept["ctx"] else {})}
    out_bands = {}
    for band in bands:
        b_lo, b_hi = BANDS[band]
        prior = torch.arange(per_band) % priors
        length = b_lo + (b_hi - b_lo) * torch.rand(per_band, generator=gen, dtype=torch.float64)
        if direction == "authors":  # each coordinate by a uniform amount in the band, towards +x+y+z
            shift = (b_lo + (b_hi - b_lo) * torch.rand(per_band, 3, generator=gen, dtype=torch.float64)).to(robot.dtype)
        else:
            shift = _unit_vectors(per_band, gen, robot.dtype) * length[:, None].to(robot.dtype)
        if benchmark == "final-configuration":
            p_target, length = _configuration_targets(robot, q_start, q_goal, prior, length, gen, b_lo, b_hi,
                                                      lo, hi, shift if direction == "authors" else None)
        else:
            p_target = p_prior[prior] + shift
            length = shift.norm(dim=1).double()
        out_bands[band] = {"prior": prior.numpy(), "p_target": p_target.numpy(),
                           "displacement": length.numpy()}
    if progress:
        progress(f"{benchmark}: priors rejected by the filters: {rejected}")
    return Dataset(benchmark, seed, T, bounds, xi_prior.numpy(), p_prior.numpy(), q_start.numpy(),
                   q_goal.numpy(), context, out_bands, rejected, direction, robot.name)


def _configuration_targets(robot, q_start, q_goal, prior, length, gen, lo, hi, box_lo, box_hi,
                           fixed_shift=None, rounds: int = 40):
    """(A): goal configurations whose end effector moved by ``length`` at the target orientation.

    Reached from q_m by continuation (steps of 2 cm, least joint motion) within the problem's
    box; perturbations that fail (IK, a miss of more than 5 mm, an orientation error above
    0.1 rad, a displacement outside the band) are drawn again in a new direction; after half the
    rounds, a perturbation that still fails moves on to the next prior (``prior`` is updated in
    place, so the data set records the prior actually used)."""
    n_priors = q_goal.shape[0]
    n = prior.shape[0]
    p_target = torch.zeros(n, 2 * robot.dof, dtype=robot.dtype)
    achieved = torch.zeros(n, dtype=torch.float64)
    todo = torch.arange(n)
    for r in range(rounds):
        qm = q_goal[prior[todo]]
        if fixed_shift is not None and r == 0:
            shift = fixed_shift[todo]
        elif fixed_shift is not None:
            shift = (lo + (hi - lo) * torch.rand(todo.numel(), 3, generator=gen, dtype=torch.float64)).to(robot.dtype)
        else:
            shift = _unit_vectors(todo.numel(), gen, robot.dtype) * length[todo, None].to(robot.dtype)
        target = robot.fk(qm).position + shift
        qm_new, ok = tasks.reach(robot, qm, target, 0.02, lower=box_lo, upper=box_hi, w_r=0.1)
        moved = (robot.fk(qm_new).position - robot.fk(qm).position).norm(dim=1).double()
        miss = (robot.fk(qm_new).position - target).norm(dim=1)
        in_band = (moved >= lo) & (moved <= hi) if fixed_shift is None else torch.ones_like(ok)
        good = ok & (miss < 5e-3) & (orientation_error(robot, qm_new) <= MAX_ORIENTATION_ERROR) & in_band
        rows = todo[good]
        p_target[rows] = torch.cat((q_start[prior[rows]], qm_new[good]), 1)
        achieved[rows] = moved[good]
        todo = todo[~good]
        if todo.numel() == 0:
            break
        if r >= rounds // 2:
            prior[todo] = (prior[todo] + 1) % n_priors
    if todo.numel():
        raise RuntimeError(f"final-configuration: {todo.numel()} goal configurations could not be "
                           f"placed {lo:.2f}-{hi:.2f} m away at the target orientation")
    return p_target, achieved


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
