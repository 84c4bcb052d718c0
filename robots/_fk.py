"""A fast, generic, batched forward-kinematics kernel for serial chains.

Every movable joint j contributes ``offset_j @ Rot(axis_j, q_j)`` (revolute) or
``offset_j @ Trans(axis_j * q_j)`` (prismatic). Writing ``Rot(a, q) = P Rz(q) P^T`` with a constant
rotation ``P`` that maps z onto ``a``, the ``P`` factors of consecutive joints fold into constants,
so each joint costs one batched product with a constant 3x3 matrix and a two-column mix by
``cos q``, ``sin q``. Only smooth torch operations are used: autograd gives exact derivatives of any
order (no custom backward that drops curvature).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ._chain import SerialChainData


def _z_to(a: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector ``a``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, a)
    x /= np.linalg.norm(x)
    y = np.cross(a, x)
    return np.stack([x, y, a], axis=1)


@dataclass(frozen=True)
class FoldedChain:
    """Folded constants of a serial chain (see :meth:`robots.Robot.folded_chain`): ``k (dof, 3, 3)``,
    ``u (dof, 3)``, ``w (dof, 3)``, ``tail (4, 4)``, ``revolute`` (dof bools)."""

    k: np.ndarray
    u: np.ndarray
    w: np.ndarray
    tail: np.ndarray
    revolute: tuple


class FastKinematics:
    """Folded constants of a serial chain; ``forward`` evaluates it on ``q (N, dof)``."""

    def __init__(self, data: SerialChainData, dtype=torch.float64, device="cpu"):
        ks, us, ws, revolute = [], [], [], []
        p_prev = np.eye(3)
        for j in data.joints:
            p_j = _z_to(j.axis) if j.kind == "revolute" else np.eye(3)
            k = p_prev.T @ j.offset[:3, :3] @ p_j
            ks.append(k)
            us.append(p_prev.T @ j.offset[:3, 3])
            ws.append(k @ j.axis if j.kind == "prismatic" else np.zeros(3))
            revolute.append(j.kind == "revolute")
            p_prev = p_j
        tail = np.eye(4)
        tail[:3, :3], tail[:3, 3] = p_prev.T @ data.tail[:3, :3], p_prev.T @ data.tail[:3, 3]
        # the joint axis in the joint's own frame: z for a revolute joint (after P), the URDF's
        # axis for a prismatic one
        es = [np.array([0.0, 0.0, 1.0]) if r else j.axis for r, j in zip(revolute, data.joints)]
        self._np = dict(k=np.stack(ks), u=np.stack(us), w=np.stack(ws), tail=tail, e=np.stack(es),
                        bottom=np.array([[0.0, 0.0, 0.0, 1.0]]),
                        rev_float=np.array(revolute, dtype=float))
        self.revolute = tuple(revolute)
        self.has_prismatic = not all(revolute)
        self.dof = len(revolute)
        self.to(dtype, device)

    def folded(self) -> FoldedChain:
        n = self._np
        return FoldedChain(n["k"].copy(), n["u"].copy(), n["w"].copy(), n["tail"].copy(), self.revolute)

    def to(self, dtype, device):
        self.dtype, self.device = dtype, torch.device(device)
        for name, value in self._np.items():
            setattr(self, name, torch.as_tensor(value, dtype=dtype, device=device))
        self.rev_bool = torch.tensor(self.revolute, device=device)
        ii = torch.arange(self.dof, device=device)
        self.upper_mask = ((ii[:, None] <= ii[None, :]) & self.rev_bool[:, None]).to(dtype)
        self.offdiag_mask = (ii[:, None] != ii[None, :]).to(dtype)
        return self

    def forward(self, q: torch.Tensor, frames: bool = False):
        """``q (N, dof)`` -> position ``(N, 3)``, rotation ``(N, 3, 3)`` of the end link.

        With ``frames=True`` also returns the world joint axes ``(N, dof, 3)`` and joint origins
        ``(N, dof, 3)`` that the geometric Jacobian needs.

        Every joint's local transform ``[[K_j Rz(q_j), u_j + w_j q_j], [0, 1]]`` is built for all
        joints at once; the chain is then one 4x4 product per joint (few, larger tensor
        operations: at small batches their count is what costs time).
        """
        n = q.shape[0]
        qr = q * self.rev_float if self.has_prismatic else q
        c, s = torch.cos(qr), torch.sin(qr)
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        rz = torch.stack((c, -s, zero, s, c, zero, zero, zero, one), dim=-1).reshape(n, self.dof, 3, 3)
        rot = torch.matmul(self.k, rz)  # (N, dof, 3, 3)
        t = self.u + self.w * q[..., None] if self.has_prismatic else self.u.expand(n, self.dof, 3)
        m = torch.cat((torch.cat((rot, t[..., None]), dim=-1), self.bottom.expand(n, self.dof, 1, 4)), dim=-2)
        g = m[:, 0]
        chain = [g]
        for j in range(1, self.dof):
            g = torch.matmul(g, m[:, j])
            chain.append(g)
        end = torch.matmul(g, self.tail)
        pos, rot_end = end[:, :3, 3], end[:, :3, :3]
        if frames:
            gs = torch.stack(chain, dim=1)  # (N, dof, 4, 4)
            axes = torch.matmul(gs[..., :3, :3], self.e[..., None]).squeeze(-1)
            return pos, rot_end, axes, gs[..., :3, 3]
        return pos, rot_end

def _linear_columns(pos, axes, origins, rev):
    """``dx/dq_j`` for every joint: ``z_j x (x - o_j)`` (revolute) or ``z_j`` (prismatic), ``(N, dof, 3)``."""
    return torch.where(rev[:, None], torch.cross(axes, pos[:, None, :] - origins, dim=-1), axes)


def geometric_jacobian(kin: FastKinematics, q: torch.Tensor):
    """Linear and angular Jacobian columns, ``q (N, dof)`` -> two ``(N, dof, 3)`` (differentiable)."""
    pos, _, axes, origins = kin.forward(q, frames=True)
    rev = kin.rev_bool
    return _linear_columns(pos, axes, origins, rev), axes * rev[:, None]


def first_order(kin: FastKinematics, q: torch.Tensor):
    """Pose and its first derivatives, ``q (N, dof)``, plus what :func:`contract_second` needs.

    Returns ``pos (N, 3)``, ``rot (N, 3, 3)``, ``dpos (N, dof, 3)``, ``drot (N, dof, 3, 3)``
    (derivative with respect to joint j in slot j) and ``axes (N, dof, 3)`` (world joint axes).
    """
    pos, rot, axes, origins = kin.forward(q, frames=True)
    n, dof = q.shape
    # d R / d q_j = [z_j]x R: the cross product of z_j with each column of R
    drot = torch.cross(axes[:, :, :, None].expand(n, dof, 3, 3), rot[:, None].expand(n, dof, 3, 3), dim=2)
    if kin.has_prismatic:
        dpos = _linear_columns(pos, axes, origins, kin.rev_bool)
        drot = drot * kin.rev_float[:, None, None]
    else:
        dpos = torch.cross(axes, pos[:, None, :] - origins, dim=-1)
    return pos, rot, dpos, drot, axes


def contract_second(kin: FastKinematics, dpos, drot, axes, w_pos, w_rot) -> torch.Tensor:
    """``sum_k w_k d2 pose_k / dq_i dq_j`` for weights ``w_pos (N, 3)`` and ``w_rot (N, 3, 3)``.

    For revolute joint i <= j: ``d2x/dq_i dq_j = z_i x dx/dq_j`` and ``d2R/dq_i dq_j = [z_i]x dR/dq_j``
    (this also holds for a prismatic j). With ``(z x m) . w = z . (m x w)`` the contraction is
    ``z_i . w_j``, ``w_j = dx/dq_j x w_pos + sum_b (dR/dq_j)[:, b] x w_rot[:, b]``: ``(N, dof, dof)``.
    """
    wj = torch.cross(dpos, w_pos[:, None, :].expand_as(dpos), dim=-1)
    wj = wj + torch.cross(drot, w_rot[:, None].expand_as(drot), dim=2).sum(-1)
    h = torch.matmul(axes, wj.transpose(1, 2)) * kin.upper_mask  # z_i . w_j for i <= j (revolute i)
    return h + h.transpose(1, 2) * kin.offdiag_mask
