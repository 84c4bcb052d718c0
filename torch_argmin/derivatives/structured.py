"""Structured derivatives of trajectory problems.

The Hessian is ``kron(Q, I_d)`` (the joint terms' constant band, ``problem.band()``) plus one
``d x d`` block per way-point from the way-point terms, computed with ``d`` vectorised
Hessian-vector products over all way-points of all problems at once. The cross-Hessian is
block-sparse: only the way-points whose terms see ``p`` have non-zero rows.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from .. import _cache
from .. import protocols as P
from .dense import batched_vjp
from .dense import cross_hessian as _dense_cross_hessian
from .banded import BlockBanded, dense_band


def closed_form(problem) -> bool:
    """Whether the problem and its robot give closed-form derivatives (``joint_derivatives``,
    ``pose_derivatives``, ``target_tangents``, ``robot.fk_second_order``): one kinematics pass,
    no autograd."""
    return P.is_closed_form(problem)


def cross_jvp(problem, xi: torch.Tensor, p: torch.Tensor, dp: torch.Tensor, expansion=None) -> torch.Tensor:
    """``C dp`` in closed form, ``(B, T, d)`` (see :func:`closed_form`): the targets of the terms
    that see ``p`` move by ``problem.target_tangents(dp)``; a joint anchor ``rho |q_t - y|^2``
    contributes ``-2 rho dy`` at its way-point, a position term ``rho |x(q_t) - y|^2`` contributes
    ``-2 rho J_x(q_t)^T dy``. ``expansion``: ``robot.fk_second_order(xi)`` where the caller has it."""
    anchors, positions = problem.target_tangents(dp)
    out = _knot_cross_jvp(problem, xi, p, dp) if getattr(problem, "knot_terms", ()) else torch.zeros_like(xi)
    for term, dy in anchors:
        out[:, term.waypoint] -= 2.0 * term.rho * dy
    if positions:
        ways = [term.waypoint % problem.T for term, _ in positions]
        if expansion is None:
            jac = problem.robot.jacobian(xi[:, ways])[..., :3, :]  # (B, k, 3, d)
        else:
            jac = expansion.dposition[:, ways]
        for k, (term, dy) in enumerate(positions):
            out[:, ways[k]] -= 2.0 * term.rho * (jac[:, k] * dy[..., None]).sum(-2)
    return out


def evaluate(problem, xi: torch.Tensor, p: torch.Tensor, expansion=None, gauss_newton: bool = False):
    """Cost ``(B,)``, gradient ``(B, T, d)`` and Hessian (:class:`BlockBanded`) of a trajectory
    problem in one kinematics pass, from closed-form derivatives (see :func:`closed_form`).

    gradient = joint gradient + ``J_x^T g_x + dR^T g_R``; blocks = ``sum_k g_k d2 pose_k``
    (analytic second-order kinematics) + ``c_t J_x^T J_x`` + ``J_u^T H_u J_u`` with ``u`` the
    rotation's last row. ``expansion``: ``robot.fk_second_order(xi)`` where the caller has it.
    ``gauss_newton`` (problems with ``gauss_newton_model``): the Hessian also carries what the
    Gauss-Newton model is made of (built on demand by :meth:`BlockBanded.gauss_newton`: the
    second-order kinematics and the residuals' own curvature left out)."""
    exp = problem.robot.fk_second_order(xi) if expansion is None else expansion
    if gauss_newton:
        pd = problem.pose_derivatives(exp.position, exp.rotation, p, gauss_newton=True)
    else:
        pd = problem.pose_derivatives(exp.position, exp.rotation, p)
    jv, jg = problem.joint_derivatives(xi, p)
    cost = jv + pd.value
    dpos = exp.dposition  # (B, T, 3, d)
    grad = jg + (dpos * pd.grad_position[..., None]).sum(-2)
    if getattr(pd, "grad_row", None) is not None and P.last_row_expansion(exp):
        # the terms see only the rotation's last row: its derivatives, not all nine
        ju = exp.dlast_row  # (B, T, 3, d)
        grad = grad + (ju * pd.grad_row[..., None]).sum(-2)
        blocks = exp.contract(pd.grad_position, weight_last_row=pd.grad_row)
    else:
        drot = exp.drotation  # (B, T, 3, 3, d)
        grad = grad + (drot * pd.grad_rotation[..., None]).sum((-3, -2))
        ju = drot[:, :, 2]
        blocks = exp.contract(pd.grad_position, pd.grad_rotation)
    blocks = blocks + pd.curvature_position[..., None, None] * (dpos.transpose(-1, -2) @ dpos)
    blocks = blocks + ju.transpose(-1, -2) @ (pd.hess_rotation_row @ ju)
    gn = None  # what the Gauss-Newton model is made of, where the problem gives it
    if gauss_newton and getattr(pd, "gauss_newton_row", None) is not None:
        gn = (pd.curvature_position, dpos, ju, pd.gauss_newton_row)
    if getattr(problem, "knot_terms", ()):  # obstacles: by autograd, one block per knot
        kv, kg, kb = knot_part(problem, xi, p)
        cost, grad, blocks = cost + kv, grad + kg, blocks + kb
    band, q = _band(problem)
    return cost, grad, BlockBanded(band, blocks, q, gn)


def knot_part(problem, xi: torch.Tensor, p: torch.Tensor):
    """Value ``(B,)``, gradient ``(B, T, d)`` and per-knot Hessian blocks ``(B, T, d, d)`` of the
    problem's knot terms (``problem.knot_values``: the obstacles) by autograd: each term is a sum
    over knots of a function of one knot's configuration, so ``d`` Hessian-vector products with
    "e_j at every knot" give column j of every block at once."""
    b, T, d = xi.shape
    with torch.inference_mode(False), torch.enable_grad():
        x = xi.detach().clone().requires_grad_(True)
        value = sum(problem.knot_values(x, p.detach().clone()).values())
        (g,) = torch.autograd.grad(value.sum(), x, create_graph=True)
        e = torch.eye(d, dtype=xi.dtype, device=xi.device)[:, None, None, :].expand(d, b, T, d)
        (cols,) = batched_vjp(g, (x,), e)
    blocks = cols.permute(1, 2, 3, 0)
    return value.detach(), g.detach(), 0.5 * (blocks + blocks.transpose(-1, -2)).detach()


def _knot_cross_jvp(problem, xi: torch.Tensor, p: torch.Tensor, dp: torch.Tensor) -> torch.Tensor:
    """``C dp`` of the knot terms, ``(B, T, d)``, by autograd (forward over reverse)."""
    with torch.inference_mode(False), torch.enable_grad():
        x = xi.detach().clone().requires_grad_(True)
        q = p.detach().clone().requires_grad_(True)
        value = sum(problem.knot_values(x, q).values())
        (g,) = torch.autograd.grad(value.sum(), x, create_graph=True)
        if not g.requires_grad:
            return torch.zeros_like(xi)
        w = torch.zeros_like(g, requires_grad=True)
        (gp,) = torch.autograd.grad(g, q, w, create_graph=True, allow_unused=True, materialize_grads=True)
        (out,) = torch.autograd.grad(gp, w, dp.detach(), allow_unused=True, materialize_grads=True)
    return out.detach()


def gauss_newton_model(problem) -> bool:
    """Whether the problem's pose derivatives give a Gauss-Newton model: closed-form derivatives,
    ``gauss_newton_model`` set and a ``pose_derivatives`` that takes ``gauss_newton`` (a subclass
    that overrides it with the plain signature gets none)."""
    if not (bool(getattr(problem, "gauss_newton_model", False)) and closed_form(problem)):
        return False
    if getattr(problem, "knot_terms", ()):  # (its model would leave the obstacles' curvature out)
        return False
    return _takes_gauss_newton(type(problem))


@functools.lru_cache(maxsize=64)
def _takes_gauss_newton(cls) -> bool:
    """Whether ``cls.pose_derivatives`` takes the ``gauss_newton`` keyword (once per class)."""
    return P.accepts_keyword(cls.pose_derivatives, "gauss_newton")


def joints_strongly_convex(problem) -> bool:
    """Whether the joint terms alone make the cost strongly convex: ``Q`` positive definite
    with its least eigenvalue above ``1e-10`` of its largest (an anchored way-point with the
    smoothness, as in the final-configuration and via-point problems; the final-position problem's
    differences alone leave a shift of the whole trajectory free). A Gauss-Newton model is then
    bounded by the joint terms alone, whatever the pose terms' Jacobians."""
    band, q = _band(problem)

    def convex() -> bool:
        ev = torch.linalg.eigvalsh(q.to(torch.float64))
        return bool(ev[0] > 1e-10 * ev[-1].abs())

    return _cache.of(problem).get("strongly convex", _weights_key(problem), convex)  # for the same weights


def _weights_key(problem) -> tuple:
    """The problem's joint terms by value (its ``static_key`` where it has one)."""
    if P.provides(problem, "static_key"):
        return problem.static_key()
    return tuple(float(w.detach()) if isinstance(w, torch.Tensor) else float(w)
                 for w in getattr(problem, "weights", {}).values()) + (problem.T,)


def _band(problem):
    """``problem.band()`` and its dense ``Q``, cached for the problem's current weights in the
    problem's :class:`~torch_argmin._cache.Cache` (``take`` copies share it, so the rows of a
    batch that a solver takes each step reuse it)."""

    def make():
        with torch.inference_mode(False), torch.no_grad():  # ordinary constants, also when a solve fills it
            band = problem.band()
            return band, dense_band(band).to(device=problem.device, dtype=problem.dtype)

    return _cache.of(problem).get("band", _weights_key(problem), make)


def _pose_blocks(problem, xi, p):
    """Blocks by the chain rule through the pose: ``J^T H_pose J + sum_k g_k d2 pose_k``.

    The kinematics come from ``robot.fk_second_order`` (analytic); only the small pose-space
    derivatives of the cost terms (12 numbers per way-point) go through autograd."""
    b, T, d = xi.shape
    exp = problem.robot.fk_second_order(xi.detach())
    with torch.enable_grad():
        pos = exp.position.detach().requires_grad_(True)
        rot = exp.rotation.detach().requires_grad_(True)
        phi = problem.pose_cost(pos, rot, p.detach()).sum()
        gpos, grot = torch.autograd.grad(phi, (pos, rot), create_graph=True, allow_unused=True,
                                         materialize_grads=True)
        g = torch.cat((gpos, grot.reshape(b, T, 9)), dim=-1)  # (B, T, 12)
        h_pose = None
        if g.requires_grad:
            e = torch.eye(12, dtype=xi.dtype, device=xi.device)[:, None, None, :].expand(12, b, T, 12)
            hp, hr = batched_vjp(g, (pos, rot), e)
            h_pose = torch.cat((hp, hr.reshape(12, b, T, 9)), dim=-1).permute(1, 2, 0, 3)  # (B,T,12,12)
    blocks = exp.contract(gpos.detach(), grot.detach())
    if h_pose is not None:
        jac = torch.cat((exp.dposition, exp.drotation.reshape(b, T, 9, d)), dim=-2)  # (B, T, 12, d)
        blocks = blocks + torch.einsum("btki,btkl,btlj->btij", jac, h_pose.detach(), jac)
    return blocks


def waypoint_blocks(problem, xi: torch.Tensor, p: torch.Tensor, kinematics: str = "auto") -> torch.Tensor:
    """Per-way-point Hessian blocks of the way-point terms: ``xi (B, T, d)`` -> ``(B, T, d, d)``.

    ``kinematics="analytic"`` (the default where the robot has ``fk_second_order`` and the problem
    ``pose_cost``) uses analytic FK derivatives; ``"autograd"`` differentiates through FK twice.
    """
    if kinematics not in ("auto", "analytic", "autograd"):
        raise ValueError(f"kinematics: expected 'auto', 'analytic' or 'autograd', got {kinematics!r}")
    # the analytic kinematics see the end effector's pose only: a knot term (obstacles: the link
    # spheres) takes autograd through the kinematics
    analytic_ok = (P.has_second_order_robot(problem) and P.provides(problem, "pose_cost")
                   and not getattr(problem, "knot_terms", ()))
    if kinematics == "analytic" or (kinematics == "auto" and analytic_ok):
        blocks = _pose_blocks(problem, xi, p)
        return 0.5 * (blocks + blocks.transpose(-1, -2))
    b, T, d = xi.shape
    with torch.enable_grad():
        x = xi.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(problem.waypoint_cost(x, p.detach()).sum(), x, create_graph=True)
        if not g.requires_grad:
            return torch.zeros(b, T, d, d, dtype=xi.dtype, device=xi.device)
        # Because each term depends on one way-point, the product with "e_j at every way-point"
        # returns column j of every block at once.
        e = torch.eye(d, dtype=xi.dtype, device=xi.device)[:, None, None, :].expand(d, b, T, d)
        (cols,) = batched_vjp(g, (x,), e)
    blocks = cols.permute(1, 2, 3, 0)  # (B, T, d_row, d_col)
    return 0.5 * (blocks + blocks.transpose(-1, -2))


def hessian(problem, xi: torch.Tensor, p: torch.Tensor, kinematics: str = "auto") -> BlockBanded:
    """Structured Hessian of a trajectory problem at ``xi (B, T, d)``, ``p (B, m)``."""
    return BlockBanded(problem.band(), waypoint_blocks(problem, xi, p, kinematics))


@dataclass
class BlockSparseCross:
    """``C = d2f/(dxi dp)`` with non-zero rows only at way-points ``rows``.

    ``blocks (B, R, d, m)``: ``C[b, t*d + i, j] = blocks[b, r, i, j]`` for ``t = rows[r]``.
    """

    rows: torch.Tensor  # (R,) long
    blocks: torch.Tensor
    T: int

    def matmul(self, dp: torch.Tensor) -> torch.Tensor:
        """``C dp``: ``dp (B, m)`` -> ``(B, T * d)``."""
        b, _, d, _ = self.blocks.shape
        out = torch.zeros(b, self.T, d, dtype=self.blocks.dtype, device=self.blocks.device)
        out[:, self.rows] = torch.einsum("brim,bm->bri", self.blocks, dp)
        return out.reshape(b, self.T * d)

    def rmatmul(self, u: torch.Tensor) -> torch.Tensor:
        """``C^T u``: ``u (B, T * d)`` -> ``(B, m)``."""
        b, _, d, _ = self.blocks.shape
        return torch.einsum("brim,bri->bm", self.blocks, u.reshape(b, self.T, d)[:, self.rows])

    def to_dense(self) -> torch.Tensor:
        b, _, d, m = self.blocks.shape
        out = torch.zeros(b, self.T, d, m, dtype=self.blocks.dtype, device=self.blocks.device)
        out[:, self.rows] = self.blocks
        return out.reshape(b, self.T * d, m)


def cross_hessian(problem, xi: torch.Tensor, p: torch.Tensor) -> BlockSparseCross:
    """Block-sparse cross-Hessian of a trajectory problem: the m products of the dense path
    (cheap: only the terms that see ``p`` are in their graph), kept at the way-points where they
    are non-zero."""
    b, T, d = xi.shape
    full = _dense_cross_hessian(problem, xi, p).reshape(b, T, d, p.shape[1])
    rows = torch.nonzero(full.abs().amax(dim=(0, 2, 3)) > 0).flatten()
    return BlockSparseCross(rows, full[:, rows].contiguous(), T)
