"""The reproduction's task sampling: planner-like start and goal configurations, the priors drawn
on them, and the perturbations of each band (:mod:`experiments.datasets` keeps them in a data set
and saves it).

The tasks are made to look like a planner's (as the paper's do):

- a goal is a random configuration from the middle half (:data:`SPREAD`) of the problem's bounds
  after a :data:`MARGIN` of 15 degrees, moved onto the target roll/pitch by an IK that moves the
  joints least, its end effector 35-80 % of the arm's reach from the shoulder (:data:`REACH`),
  and in the arm's dexterous region: the least joint motion that moves its end effector at the
  target roll/pitch (:func:`goal_motion`, rad per metre) is among the lowest
  :data:`GOAL_QUANTILE` of such configurations (for the Panda about 2.8 rad/m, against 3.2 at the
  median);
- its start is reached from it by continuation (straight end-effector steps of :data:`STEP`,
  3 cm, each an IK solve from the previous configuration, the joints moving least), so start and
  goal share an IK branch; the end effectors are 50-120 cm apart (:data:`SEPARATION`), the start
  inside the same margin box and its end effector also 35-80 % of the reach from the shoulder.
  (The goal is drawn first because its conditioning is what the (A) perturbations feel; a path
  followed back is the same path.)
- the prior is the Newton solution from the joint-space line; it is kept only if its worst
  roll/pitch error is <= :data:`MAX_ORIENTATION_ERROR` (0.1 rad) and at most
  :data:`MAX_AT_BOUND` (2) way-points touch a bound (rejections are counted and reported);
- the perturbations of a band (:data:`BANDS`, :func:`perturbations`): where the task's target is
  a configuration ((A)), the goal's end effector displaced by a vector in the band, reached from
  ``q_m`` by continuation at the target orientation (least joint motion); where it is a point
  ((B), (C)), the point moves by a vector of the band's length in a random direction, or, with
  ``direction="authors"``, each coordinate by a uniform amount in the band (always towards
  +x+y+z, as the authors' data).

Every draw takes its random numbers from one generator (:func:`stream`), in a fixed order, so a
seed gives the same tasks bit for bit (with the same torch build).
"""
from __future__ import annotations

import math

import torch

from torch_argmin import solve, tasks
from torch_argmin.trajectory import FinalConfiguration
from torch_argmin.trajectory.terms import radians_from_degrees

from . import registry

# -- the perturbation bands ----------------------------------------------------------------------
# band -> (least, largest) end-effector displacement of its perturbations (m)
BANDS = {"small": (0.0, 0.10), "medium": (0.10, 0.20), "large": (0.20, 0.30), "xlarge": (0.30, 0.40)}
DIRECTIONS = ("random", "authors")  # how a point target moves: see perturbations()

# -- the random streams --------------------------------------------------------------------------
SEED_STRIDE = 1000  # streams per seed: a data set's is seed * SEED_STRIDE + its benchmark's index
COLD_STREAM = 777  # offset of the cold-start endpoints' random stream (the data sets use 0, 1, 2)

# -- where starts and goals lie --------------------------------------------------------------------
MARGIN = radians_from_degrees(15.0)  # goals and starts this far inside the problem's bounds (rad)
SPREAD = 0.5  # goals are drawn from the middle half of the (margin) box, where planners work
REACH = (0.35, 0.80)  # end effector's distance from the shoulder, as fractions of the arm's reach
MIN_HEIGHT = 0.1  # m: end effectors above the base's plane by at least this much
# The distance (m) between the end effectors of a prior's start and goal: at least, at most (the
# start is drawn this far from the goal in a random direction)
SEPARATION = (0.50, 1.20)
GOAL_QUANTILE = 0.03  # goals are kept within this lowest fraction of joint motion per metre
STEP = 0.03  # metres per continuation step (start from goal)
MAX_MISS = 5e-3  # m: a continuation that ends farther from its target failed
START_ORIENTATION_ERROR = 1e-2  # rad: a start reached by continuation must be this close to the target roll/pitch

# -- the priors' filters ---------------------------------------------------------------------------
MAX_ORIENTATION_ERROR = 0.1  # rad: a prior must satisfy the orientation task
MAX_AT_BOUND = 2  # way-points of a prior that may touch a bound
AT_BOUND = 1e-6  # rad: a joint this close to its bound touches it

# -- the draws' sizes and the solvers' settings ----------------------------------------------------
REACH_DRAWS, REACH_SEED = 4000, 12345  # random configurations (and their seed) that measure the arm's reach
ORIENT_ROUNDS = 50  # rounds of oriented draws before giving up
ORIENT_OVERSAMPLING = 4  # configurations drawn per round, per configuration wanted
ORIENT_TOL, ORIENT_ITERS = 1e-9, 60  # the IK onto the target roll/pitch: tolerance and iterations
ORIENTED = 1e-3  # rad: a drawn configuration within this of the target roll/pitch is kept
SPHERE_POINTS = 256  # directions of motion over which goal_motion takes its median
MOTION_MET = 1e-8  # the least-norm velocity meets the constraints within this (else the motion is inf)
LIMIT_DRAWS, LIMIT_SEED = 2000, 2024  # configurations (and their seed) of the dexterity limit's quantile
START_TRIES = 32  # random directions tried per goal for a start point in reach
GOAL_OVERSAMPLING = 16  # goals drawn per round, per start/goal pair wanted
_ENDPOINT_ROUNDS = 30  # rounds of goal draws before the generator gives up
PRIOR_ROUNDS = 30  # rounds of prior draws before the generator gives up
PRIOR_SPARE = 2  # tasks drawn per round beyond those still needed (some priors are rejected)
PRIOR_TOL, PRIOR_ITERS = 1e-8, 150  # the Newton solve of a prior from the joint-space line
TARGET_ROUNDS = 40  # rounds of (A) target draws before the generator gives up
TARGET_STEP = 0.02  # metres per continuation step of an (A) target from its goal
TARGET_W_R = 0.1  # weight of the least joint motion in an (A) target's continuation


def stream(seed: int, offset: int) -> torch.Generator:
    """The random stream ``offset`` of ``seed`` (:data:`SEED_STRIDE` of them per seed)."""
    return torch.Generator().manual_seed(seed * SEED_STRIDE + offset)


def _unit_vectors(n, gen, dtype):
    v = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return (v / v.norm(dim=1, keepdim=True)).to(dtype)


def problem_box(robot, T, bounds):
    """The joint box ``(lower, upper)`` (each ``(d,)``) that the benchmark's problems use."""
    prob = FinalConfiguration(robot, T=4, bounds=bounds)  # (the box is the same at every T and way-point)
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
    """The largest end-effector distance from the shoulder over :data:`REACH_DRAWS` random
    configurations (m)."""
    g = torch.Generator().manual_seed(REACH_SEED)
    u = torch.rand(REACH_DRAWS, robot.dof, generator=g, dtype=torch.float64).to(robot.dtype)
    q = robot.lower + (robot.upper - robot.lower) * u
    return float((robot.fk(q).position - _shoulder(robot, q)).norm(dim=1).max())


def _in_reach(robot, q, x, r_max):
    r = (x - _shoulder(robot, q)).norm(dim=1)
    return (r >= REACH[0] * r_max) & (r <= REACH[1] * r_max) & (x[:, 2] > MIN_HEIGHT)


def _draw_oriented(robot, n, gen, lo, hi, r_max):
    """``n`` configurations inside ``[lo, hi]`` shrunk by the margin, on the target roll/pitch,
    their end effectors within the comfortable part of the reach (:data:`REACH`)."""
    inner_lo, inner_hi = lo + MARGIN, hi - MARGIN
    out = []
    for _ in range(ORIENT_ROUNDS):
        u = torch.rand(ORIENT_OVERSAMPLING * n, robot.dof, generator=gen, dtype=torch.float64).to(robot.dtype) - 0.5
        q = 0.5 * (inner_lo + inner_hi) + SPREAD * (inner_hi - inner_lo) * u
        q, res = tasks.orient(robot, q, tol=ORIENT_TOL, max_iters=ORIENT_ITERS, lower=inner_lo, upper=inner_hi)
        x = robot.fk(q).position
        keep = res.converged & (orientation_error(robot, q) < ORIENTED) & _in_reach(robot, q, x, r_max)
        out.append(q[keep])
        if sum(o.shape[0] for o in out) >= n:
            break
    q = torch.cat(out)
    if q.shape[0] < n:
        raise RuntimeError(f"could only draw {q.shape[0]} of {n} oriented configurations")
    return q[:n]


def _sphere(k: int = SPHERE_POINTS) -> torch.Tensor:
    """``k`` unit vectors spread evenly over the sphere (a Fibonacci lattice): ``(k, 3)``."""
    i = torch.arange(k, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = i * (3.0 - 5.0 ** 0.5) * math.pi  # steps of the golden angle, (3 - sqrt 5) pi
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
    met = ((jac @ v) - want).abs().amax(dim=(-2, -1)) <= MOTION_MET
    motion = v.norm(dim=-2).median(dim=-1).values
    return torch.where(met, motion, torch.full_like(motion, float("inf"))).to(q.dtype)


_MOTION_LIMITS = {}


def goal_motion_limit(robot, lo, hi) -> float:
    """The :data:`GOAL_QUANTILE` quantile of :func:`goal_motion` over :data:`LIMIT_DRAWS`
    configurations drawn as goals are (a fixed seed and its own generator, so the same for every
    data set of the arm and bounds; computed once per process and settings)."""
    key = (robot.name, str(robot.dtype), str(robot.device), tuple(lo.tolist()), tuple(hi.tolist()),
           GOAL_QUANTILE, REACH, SPREAD, MARGIN)
    if key not in _MOTION_LIMITS:
        g = torch.Generator().manual_seed(LIMIT_SEED)
        q = _draw_oriented(robot, LIMIT_DRAWS, g, lo, hi, max_reach(robot))
        _MOTION_LIMITS[key] = float(torch.quantile(goal_motion(robot, q).double(), GOAL_QUANTILE))
    return _MOTION_LIMITS[key]


def _start_points(robot, qg, gen, r_max, tries: int = START_TRIES):
    """For goals ``qg (N, d)``: start points 50-120 cm (:data:`SEPARATION`) from each goal's end
    effector in a random direction, the first of ``tries`` draws that lies in the comfortable
    reach (goals without one are dropped). Returns ``(qg (M, d), x_start (M, 3))``."""
    n = qg.shape[0]
    xg = robot.fk(qg).position
    length = SEPARATION[0] + (SEPARATION[1] - SEPARATION[0]) * torch.rand(n, tries, generator=gen,
                                                                          dtype=torch.float64)
    x = xg[:, None] + _unit_vectors(n * tries, gen, robot.dtype).reshape(n, tries, 3) * length[..., None].to(robot.dtype)
    fits = _in_reach(robot, qg.repeat_interleave(tries, 0), x.reshape(-1, 3), r_max).reshape(n, tries)
    first = fits.to(torch.int8).argmax(1)
    found = fits.any(1)
    return qg[found], x[torch.arange(n, device=x.device), first][found]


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
        qg = _draw_oriented(robot, GOAL_OVERSAMPLING * n, gen, lo, hi, r_max)
        dexterous = goal_motion(robot, qg) <= limit
        rejected += int((~dexterous).sum())
        qg = qg[dexterous]
        qg, xs = _start_points(robot, qg, gen, r_max)
        qs, ok = tasks.reach(robot, qg, xs, STEP, lower=inner_lo, upper=inner_hi)
        reached = (robot.fk(qs).position - xs).norm(dim=1) < MAX_MISS
        oriented = orientation_error(robot, qs) < START_ORIENTATION_ERROR
        keep = ok & reached & oriented & _in_reach(robot, qs, xs, r_max)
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


def endpoints(robot, n: int, seed: int = 0, bounds: str = "paper"):
    """``n`` start / goal pairs ``(n, d)`` each, drawn as the data sets' priors are (dexterous goal,
    start by continuation, the same limits), from a random stream of their own: tasks to solve
    from the straight line between them (the solver's cold starts). Deterministic for a seed."""
    gen = stream(seed, COLD_STREAM)
    lo, hi = problem_box(robot, 2, bounds)
    qs, qg, _ = _draw_endpoints(robot, n, gen, lo, hi)
    return qs, qg


def prior_quality(robot, xi: torch.Tensor, lo, hi):
    """Worst orientation error ``(P,)`` (rad) and way-points touching a bound ``(P,)`` of priors."""
    worst = orientation_error(robot, xi).amax(1)
    touch = ((xi <= lo + AT_BOUND) | (xi >= hi - AT_BOUND)).any(-1).sum(1)
    return worst, touch


def draw_priors(benchmark: str, robot, priors: int, gen, lo, hi, T: int, bounds, progress=None):
    """``priors`` planner-like tasks of ``benchmark`` and their priors (the Newton solutions from
    the joint-space line that pass the filters), drawn from ``gen``: ``(kept, rejected)``, ``kept``
    the tensors ``xi (P, T, d)``, ``p (P, m)``, ``q_start``, ``q_goal`` ``(P, d)`` and ``context``
    (name -> ``(P, k)``), ``rejected`` the draws rejected, by reason."""
    kept = {"xi": [], "p": [], "qs": [], "qg": [], "ctx": []}
    rejected = {"goal dexterity": 0, "not converged": 0, "orientation": 0, "at bound": 0}
    for _ in range(PRIOR_ROUNDS):
        need = priors - len(kept["xi"])
        if need <= 0:
            break
        qs, qg, clumsy = _draw_endpoints(robot, need + PRIOR_SPARE, gen, lo, hi)
        rejected["goal dexterity"] += clumsy
        prob, p, line, ctx = registry.task_problem(benchmark, robot, qs, qg, T, bounds)
        res = solve(prob, p, line, tol=PRIOR_TOL, max_iters=PRIOR_ITERS)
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
    context = {k: torch.stack([c[k] for c in kept["ctx"]]) for k in (kept["ctx"][0] if kept["ctx"] else {})}
    return {"xi": torch.stack(kept["xi"]), "p": torch.stack(kept["p"]), "q_start": torch.stack(kept["qs"]),
            "q_goal": torch.stack(kept["qg"]), "context": context}, rejected


def perturbations(robot, band: str, per_band: int, priors: dict, gen, lo, hi, configuration: bool,
                  direction: str = "random"):
    """The ``per_band`` perturbations of ``band`` on ``priors`` (what :func:`draw_priors` kept),
    spread evenly over them, drawn from ``gen``: ``(prior (N,), p_target (N, m), displacement (N,)
    metres)``. ``configuration``: the task's target is a configuration ((A): the goal moved by IK,
    :func:`_configuration_targets`), else a point ((B), (C): moved by ``direction``, "random" or
    "authors"; with an obstacle, its centre also moves as far, in a random direction)."""
    b_lo, b_hi = BANDS[band]
    n_priors = priors["xi"].shape[0]
    prior = torch.arange(per_band) % n_priors
    length = b_lo + (b_hi - b_lo) * torch.rand(per_band, generator=gen, dtype=torch.float64)
    if direction == "authors":  # each coordinate by a uniform amount in the band, towards +x+y+z
        shift = (b_lo + (b_hi - b_lo) * torch.rand(per_band, 3, generator=gen, dtype=torch.float64)).to(robot.dtype)
    else:
        shift = _unit_vectors(per_band, gen, robot.dtype) * length[:, None].to(robot.dtype)
    if configuration:
        p_target, length = _configuration_targets(robot, priors["q_start"], priors["q_goal"], prior, length, gen,
                                                  b_lo, b_hi, lo, hi, shift if direction == "authors" else None)
    else:
        p_target = priors["p"][prior].clone()
        p_target[:, -3:] += shift  # the task's target (the last block: the via point or the goal)
        if p_target.shape[1] > 3:  # the obstacle benchmark: its centre moves as far, in a direction of its own
            p_target[:, :-3] += _unit_vectors(per_band, gen, robot.dtype) * shift.norm(dim=1, keepdim=True)
        length = shift.norm(dim=1).double()
    return prior, p_target, length


def _configuration_targets(robot, q_start, q_goal, prior, length, gen, lo, hi, box_lo, box_hi,
                           fixed_shift=None, rounds: int = TARGET_ROUNDS):
    """(A): goal configurations whose end effector moved by ``length`` at the target orientation.

    Reached from q_m by continuation (steps of :data:`TARGET_STEP`, 2 cm, least joint motion)
    within the problem's box; perturbations that fail (IK, a miss of more than :data:`MAX_MISS`,
    5 mm, an orientation error above :data:`MAX_ORIENTATION_ERROR`, a displacement outside the
    band) are drawn again in a new direction; after half the rounds, a perturbation that still
    fails moves on to the next prior (``prior`` is updated in place, so the data set records the
    prior actually used)."""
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
        qm_new, ok = tasks.reach(robot, qm, target, TARGET_STEP, lower=box_lo, upper=box_hi, w_r=TARGET_W_R)
        moved = (robot.fk(qm_new).position - robot.fk(qm).position).norm(dim=1).double()
        miss = (robot.fk(qm_new).position - target).norm(dim=1)
        in_band = (moved >= lo) & (moved <= hi) if fixed_shift is None else torch.ones_like(ok)
        good = ok & (miss < MAX_MISS) & (orientation_error(robot, qm_new) <= MAX_ORIENTATION_ERROR) & in_band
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
