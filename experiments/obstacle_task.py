"""The fourth benchmark, ``via-point-obstacle``: the via-point task (B) around a sphere obstacle.

The problem (:class:`ViaPointObstacle`) is the ``ViaPoint`` preset's terms plus one
``SphereObstacles`` term (the arm's link spheres kept ``MARGIN`` clear of a sphere of ``RADIUS``),
``p = (obstacle centre (3), via point (3))``: the task's target (what the paper's metrics measure)
is still the via point, the last block of ``p``; the obstacle's centre is a continuation column
(no trajectory achieves it). Its priors (:func:`place`) are the via-point priors with the obstacle
set beside each: near the end-effector path between the start and the via knot, pushed until the
prior clears it by ``CLEARANCE`` beyond the margin (so the prior is optimal for the obstacle problem
too, and a perturbation that moves the obstacle by the band's distance can make it overlap). A
perturbation moves the via point as in (B) and the obstacle by the same distance in a direction of
its own (:func:`experiments.sampling.perturbations`).
"""
from __future__ import annotations

import torch

from torch_argmin.trajectory import PAPER_T, PositionTarget, SphereObstacles, ViaPoint
from torch_argmin.trajectory import presets as _presets

RADIUS = 0.05  # the obstacle's radius (m)
MARGIN = 0.03  # the distance the link spheres keep from its surface (the hinge acts within it)
CLEARANCE = 0.02  # how far beyond the margin the prior clears the obstacle (m)
RHO_C = 1e4  # the obstacle term's weight
PLACE_ROUNDS = 40  # pushes of the obstacle (at most 5 cm each) until the clearance is what it should be


class ViaPointObstacle(ViaPoint):
    """(B) around one sphere obstacle: the ``ViaPoint`` terms plus ``obstacle``
    (``SphereObstacles(rho_c, radius, margin)`` bound to ``p[:, 0:3]``); the via point is
    ``p[:, 3:6]``. Weights: the via-point problem's and ``rho_c`` (default ``RHO_C``)."""

    param_dim = 6
    WEIGHTS = dict(ViaPoint.WEIGHTS, rho_c=RHO_C)

    def __init__(self, robot, q_start: torch.Tensor, x_goal: torch.Tensor, mid: int | None = None,
                 T: int = PAPER_T, preset: str = "paper", bounds="urdf", roll=_presets.PAPER_ROLL,
                 pitch=_presets.PAPER_PITCH, wrap_roll: bool = False, radius: float = RADIUS, margin: float = MARGIN,
                 **weights):
        self.radius, self.margin = float(radius), float(margin)  # (read by _terms; fixed once built)
        super().__init__(robot, q_start, x_goal, mid, T, preset, bounds, roll, pitch, wrap_roll, **weights)

    def _terms(self):
        terms = super()._terms()
        w = self.weights
        terms["via"] = PositionTarget(self.mid, w["rho_x"], p=slice(3, 6))
        terms["obstacle"] = SphereObstacles(weight=w["rho_c"], radius=self.radius, margin=self.margin, p=slice(0, 3))
        return terms

    def _assign(self, name, value):
        if name in ("radius", "margin"):
            raise AttributeError(f"{name}: fixed at construction; build a new {type(self).__name__}")
        super()._assign(name, value)


def across(problem, xi: torch.Tensor, gen: torch.Generator | None = None) -> tuple:
    """Where an obstacle is put beside the trajectories ``xi (B, T, d)``: the end-effector position at
    the knot halfway to the via point ``(B, 3)`` and a unit direction perpendicular to the path there
    ``(B, 3)``, drawn from ``gen`` or, where None, the path's tangent crossed with the vertical
    (another horizontal direction where the path is vertical)."""
    robot = problem.robot
    k = max(1, problem.mid // 2)
    x = robot.fk(xi[:, k]).position
    tangent = robot.fk(xi[:, k + 1]).position - robot.fk(xi[:, k - 1]).position
    tangent = tangent / tangent.norm(dim=1, keepdim=True).clamp_min(1e-12)
    if gen is None:
        raw = torch.linalg.cross(tangent, torch.tensor([[0.0, 0.0, 1.0]], dtype=xi.dtype).expand_as(tangent))
        raw = torch.where(raw.norm(dim=1, keepdim=True) > 1e-6, raw, torch.tensor([[1.0, 0.0, 0.0]], dtype=xi.dtype))
    else:
        raw = torch.randn(xi.shape[0], 3, generator=gen, dtype=torch.float64).to(xi.dtype)
    side = raw - (raw * tangent).sum(1, keepdim=True) * tangent
    return x, side / side.norm(dim=1, keepdim=True).clamp_min(1e-12)


PLACE_TRIES = 4  # directions tried for a trajectory whose obstacle cannot be pushed to the clearance asked


def _pushed(problem, xi, p_via, x, side, radius, want, sphere_radius):
    """Centres pushed along ``side`` from ``x`` until the clearance is ``want``; and which rows got there."""
    centre = x + (radius + want + sphere_radius) * side
    for _ in range(PLACE_ROUNDS):  # clearance is 1-Lipschitz in the centre: a push by the gap each round
        gap = want - problem.clearance(xi, torch.cat((centre, p_via), 1))
        if bool((gap.abs() < 1e-4).all()):
            break
        centre = centre + gap.clamp(-0.05, 0.05)[:, None] * side
    gap = want - problem.clearance(xi, torch.cat((centre, p_via), 1))
    return centre, gap.abs() < 1e-3


def beside(problem: ViaPointObstacle, xi: torch.Tensor, p_via: torch.Tensor, gen: torch.Generator | None = None,
           clearance: float = CLEARANCE) -> torch.Tensor:
    """Obstacle centres ``(B, 3)`` beside the trajectories ``xi (B, T, d)``: each starts off the
    end-effector path (:func:`across`), then is pushed along that direction until the trajectory's
    clearance (the smallest surface distance of the link spheres) is the obstacle term's margin plus
    ``clearance``; where that cannot be reached, other (random) directions are tried, up to
    :data:`PLACE_TRIES`, then a RuntimeError names the trajectories."""
    term = problem.terms["obstacle"]
    radius, margin = float(term.radius.detach().reshape(-1)[0]), float(term.margin.detach())
    want = margin + clearance
    x, side = across(problem, xi, gen)
    centre, ok = _pushed(problem, xi, p_via, x, side, radius, want, term.sphere_radius)
    retry = torch.Generator().manual_seed(0) if gen is None else gen
    for _ in range(PLACE_TRIES - 1):
        if bool(ok.all()):
            break
        rows = torch.nonzero(~ok).flatten()
        sub = problem.take(rows)
        _, side = across(sub, xi[rows], retry)
        c, good = _pushed(sub, xi[rows], p_via[rows], x[rows], side, radius, want, term.sphere_radius)
        centre[rows], ok[rows] = torch.where(good[:, None], c, centre[rows]), good
    if not bool(ok.all()):
        raise RuntimeError(f"via-point-obstacle: the obstacle could not be placed {1e3 * want:.0f} mm clear of "
                           f"trajectories {torch.nonzero(~ok).flatten().tolist()} in {PLACE_TRIES} directions")
    return centre


def place(robot, priors: dict, gen: torch.Generator, T: int, bounds, clearance: float = CLEARANCE) -> dict:
    """The via-point priors (what :func:`experiments.sampling.draw_priors` kept for ``via-point``)
    with an obstacle beside each (:func:`beside`, a direction drawn from ``gen``), re-solved with it
    (the hinge does not act: they stay optimal). Returns the same dict with ``p = (centre, via)``."""
    from torch_argmin import solve

    from . import registry

    xi, p_via = priors["xi"], priors["p"]
    problem = registry.context_problem("via-point-obstacle", robot, T, bounds, priors["context"])
    p = torch.cat((beside(problem, xi, p_via, gen, clearance), p_via), 1)
    res = solve(problem, p, xi, tol=1e-10)
    if not bool(res.converged.all()):
        raise RuntimeError(f"via-point-obstacle: priors {torch.nonzero(~res.converged).flatten().tolist()} did not "
                           f"converge with their obstacle ({res.status})")
    return dict(priors, xi=res.xi, p=p)
