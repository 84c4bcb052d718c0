"""Problem construction shared by the solver and layer tests."""
from __future__ import annotations

import torch

from experiments import registry
from torch_argmin.tasks import orient
from torch_argmin.orientation import roll_pitch_yaw
from torch_argmin.trajectory import PAPER_PITCH as PITCH_D
from torch_argmin.trajectory import PAPER_ROLL as ROLL_D


def oriented_configurations(robot, n, seed, spread=0.5, pool=4000, window=0.6):
    """``(n, d)`` configurations on the paper's target roll/pitch: random ones in the middle of the
    joint range whose roll/pitch are within ``window`` rad of the targets (rejection from a random
    pool), then moved exactly onto them by a small IK solve."""
    lo, hi = robot.lower, robot.upper
    g = torch.Generator().manual_seed(seed)
    q = 0.5 * (lo + hi) + spread * (hi - lo) * (torch.rand(pool, robot.dof, generator=g, dtype=lo.dtype) - 0.5)
    rpy = roll_pitch_yaw(robot.fk(q).rotation)
    keep = ((rpy[:, 0] - ROLL_D).abs() < window) & ((rpy[:, 1] - PITCH_D).abs() < window)
    assert int(keep.sum()) >= n, "not enough configurations near the target orientation"
    q, res = orient(robot, q[keep][:n])
    assert bool(res.converged.all()), res.status
    return q


def build(name, robot, q0, q1, T, **kwargs):
    """``(problem, p, xi0)`` of benchmark ``name`` between start ``q0 (B, d)`` and goal ``q1 (B, d)``
    (in the robot's dtype), as the experiments' registry builds it; the via point is moved 3 cm
    off the straight line, whose way-points are ``xi0`` (clipped by the solver)."""
    prob, p, line, _ = registry.task_problem(name, robot, q0, q1, T, **kwargs)
    return prob, (p + 0.03 if name == "via-point" else p), line


# Fields of summary.json and of the run files that are wall times: they differ from run to run.
TIMING_KEYS = {"seconds", "batched_s_per_adaptation", "latency_s", "speedup_latency", "speedup_batched",
               "slsqp_s", "newton_s_per_problem", "ipopt_ms_median", "ipopt_s_median"}


def without_timing(obj):
    """A summary (nested dicts and lists) without its wall-time fields, for comparing two runs."""
    if isinstance(obj, dict):
        return {k: without_timing(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [without_timing(v) for v in obj]
    return obj
