"""The paper's metrics (docs/design.md, section 4) of adapted trajectories against a reference re-solve."""
from __future__ import annotations

import numpy as np
import torch

from torch_argmin.orientation import roll_pitch_yaw

from . import registry

THRESHOLDS = {"orientation_gap": 0.1, "residual_ratio": 1.2, "smoothness_gap": 0.05,
              "residual_ratio_authors": 1.2, "smoothness_gap_squared": 0.05}
# ours: the end-effector distance and the norm of the velocities; the authors' code: the largest
# joint (A) or coordinate (B) difference, and the squared norm (see residual_authors, smoothness_gap)
AUTHORS = {"residual_ratio": "residual_ratio_authors", "smoothness_gap": "smoothness_gap_squared"}


def residual(problem, xi: torch.Tensor, p_target: torch.Tensor) -> torch.Tensor:
    """End-effector distance (m) between the task's target that ``xi (N, T, d)`` achieves
    (``problem.achieved``, :func:`~experiments.registry.target_position`) and ``p_target``'s:
    ``(N,)``.

    final-configuration: FK of q_T against FK of the target q_m; via-point: the via way-point
    (``problem.mid``) against x_via; final-position: q_T against x_goal.
    """
    x = registry.target_position(problem, problem.achieved(xi))
    return (x - registry.target_position(problem, p_target)).norm(dim=-1)


def residual_authors(problem, xi: torch.Tensor, p_target: torch.Tensor) -> torch.Tensor:
    """The task residual as the authors' code computed it
    (:data:`~experiments.registry.AUTHORS_RESIDUAL`): ``(N,)``.

    final-configuration: the largest joint difference ``max_j |q_T - q_m|`` (rad); via-point: the
    largest coordinate difference ``max_k |x(q_mid) - x_via|`` (m); final-position (no other form
    in their code): the end-effector distance, as :func:`residual`.
    """
    if registry.AUTHORS_RESIDUAL[registry.benchmark_of(problem)] == "distance":
        return residual(problem, xi, p_target)
    return (registry.target(problem, problem.achieved(xi)) - registry.target(problem, p_target)).abs().amax(-1)


def orientation_gap(robot, xi_a: torch.Tensor, xi_r: torch.Tensor) -> torch.Tensor:
    """``max_t max(|roll_a - roll_r|, |pitch_a - pitch_r|)`` (rad): ``(N,)``."""
    a = roll_pitch_yaw(robot.fk(xi_a).rotation)[..., :2]
    r = roll_pitch_yaw(robot.fk(xi_r).rotation)[..., :2]
    return (a - r).abs().amax(dim=(-1, -2))


def smoothness_gap(xi_a: torch.Tensor, xi_r: torch.Tensor, squared: bool = False) -> torch.Tensor:
    """``| |D1 q_a|_2 - |D1 q_r|_2 |`` with first differences along time, all joints: ``(N,)``;
    ``squared=True``: the difference of the squared norms (the authors' code)."""
    na = (xi_a[:, 1:] - xi_a[:, :-1]).flatten(1).norm(dim=1)
    nr = (xi_r[:, 1:] - xi_r[:, :-1]).flatten(1).norm(dim=1)
    return (na.square() - nr.square()).abs() if squared else (na - nr).abs()


def compare(problem, xi_a, xi_r, p_target) -> dict:
    """All metrics of ``xi_a`` against the reference ``xi_r`` on ``problem`` (a benchmark's, see
    :mod:`experiments.registry`), as float64 numpy arrays ``(N,)``; with obstacles also the
    clearance of each (``clearance``, ``clearance_ref``: the smallest surface distance between the
    link spheres and the obstacle along the trajectory, negative where they overlap)."""
    robot = problem.robot
    with torch.no_grad():
        res_a = residual(problem, xi_a, p_target)
        res_r = residual(problem, xi_r, p_target)
        auth_a = residual_authors(problem, xi_a, p_target)
        auth_r = residual_authors(problem, xi_r, p_target)
        out = {"orientation_gap": orientation_gap(robot, xi_a, xi_r),
               "residual": res_a, "residual_ref": res_r,
               "residual_ratio": res_a / res_r.clamp(min=1e-12),
               "smoothness_gap": smoothness_gap(xi_a, xi_r),
               "residual_authors": auth_a, "residual_ref_authors": auth_r,
               "residual_ratio_authors": auth_a / auth_r.clamp(min=1e-12),
               "smoothness_gap_squared": smoothness_gap(xi_a, xi_r, squared=True)}
        if registry.benchmark_of(problem) in registry.OBSTACLES:  # the smallest surface distance (m)
            out["clearance"] = problem.clearance(xi_a, p_target)
            out["clearance_ref"] = problem.clearance(xi_r, p_target)
    return {k: v.double().cpu().numpy() for k, v in out.items()}


def within(metrics: dict) -> dict:
    """Booleans: each metric under the paper's threshold."""
    return {k: metrics[k] < t for k, t in THRESHOLDS.items()}


def shares(metrics: dict, percent: bool = True) -> dict:
    """The share of the perturbations under each threshold (:func:`within`), metric -> float: a
    percentage (``percent``) or a fraction; nan where there are no perturbations."""
    scale = 100.0 if percent else 1.0
    return {k: float(scale * np.mean(w)) if len(w) else float("nan") for k, w in within(metrics).items()}
