"""A fast, generic, batched forward-kinematics kernel for serial chains.

Every movable joint j contributes ``offset_j @ Rot(axis_j, q_j)`` (revolute) or
``offset_j @ Trans(axis_j * q_j)`` (prismatic). Writing ``Rot(a, q) = P Rz(q) P^T`` with a constant
rotation ``P`` that maps z onto ``a``, the ``P`` factors of consecutive joints fold into constants,
so each joint costs one batched product with a constant 3x3 matrix and a two-column mix by
``cos q``, ``sin q``. Only smooth torch operations are used: autograd gives exact derivatives of any
order (no custom backward that drops curvature).
"""
from __future__ import annotations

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
        self._np = dict(k=np.stack(ks), u=np.stack(us), w=np.stack(ws),
                        kf=p_prev.T @ data.tail[:3, :3], uf=p_prev.T @ data.tail[:3, 3])
        self.revolute = tuple(revolute)
        self.dof = len(revolute)
        self.to(dtype, device)

    def to(self, dtype, device):
        self.dtype, self.device = dtype, torch.device(device)
        for name, value in self._np.items():
            setattr(self, name, torch.as_tensor(value, dtype=dtype, device=device))
        return self

    def forward(self, q: torch.Tensor, frames: bool = False):
        """``q (N, dof)`` -> position ``(N, 3)``, rotation ``(N, 3, 3)`` of the end link.

        With ``frames=True`` also returns the world joint axes ``(N, dof, 3)`` and joint origins
        ``(N, dof, 3)`` that the geometric Jacobian needs.
        """
        cos, sin = torch.cos(q), torch.sin(q)
        n = q.shape[0]
        v = None  # world rotation in the current joint's P-frame, (N, 3, 3)
        p = None  # (N, 3)
        axes, origins = [], []
        for j in range(self.dof):
            k, u = self.k[j], self.u[j]
            if v is None:
                m = k.expand(n, 3, 3)
                p = u.expand(n, 3)
            else:
                p = p + torch.matmul(v, u)
                m = torch.matmul(v, k)
            if self.revolute[j]:
                c, s = cos[:, j:j + 1], sin[:, j:j + 1]
                m0, m1 = m[..., 0], m[..., 1]
                v = torch.stack((c * m0 + s * m1, c * m1 - s * m0, m[..., 2]), dim=-1)
                if frames:
                    axes.append(v[..., 2])
                    origins.append(p)
            else:
                axis_world = self.w[j].expand(n, 3) if v is None else torch.matmul(v, self.w[j])
                p = p + axis_world * q[:, j:j + 1]
                v = m
                if frames:
                    axes.append(axis_world)
                    origins.append(p)
        pos = p + torch.matmul(v, self.uf)
        rot = torch.matmul(v, self.kf)
        if frames:
            return pos, rot, torch.stack(axes, dim=1), torch.stack(origins, dim=1)
        return pos, rot


def _linear_columns(pos, axes, origins, rev):
    """``dx/dq_j`` for every joint: ``z_j x (x - o_j)`` (revolute) or ``z_j`` (prismatic), ``(N, dof, 3)``."""
    return torch.where(rev[:, None], torch.cross(axes, pos[:, None, :] - origins, dim=-1), axes)


def geometric_jacobian(kin: FastKinematics, q: torch.Tensor):
    """Linear and angular Jacobian columns, ``q (N, dof)`` -> two ``(N, dof, 3)`` (differentiable)."""
    pos, _, axes, origins = kin.forward(q, frames=True)
    rev = torch.tensor(kin.revolute, device=q.device)
    return _linear_columns(pos, axes, origins, rev), axes * rev[:, None]


def first_order(kin: FastKinematics, q: torch.Tensor):
    """Pose and its first derivatives, ``q (N, dof)``, plus what :func:`contract_second` needs.

    Returns ``pos (N, 3)``, ``rot (N, 3, 3)``, ``dpos (N, dof, 3)``, ``drot (N, dof, 3, 3)``
    (derivative with respect to joint j in slot j) and ``axes (N, dof, 3)`` (world joint axes).
    """
    pos, rot, axes, origins = kin.forward(q, frames=True)
    rev = torch.tensor(kin.revolute, device=q.device)
    dpos = _linear_columns(pos, axes, origins, rev)
    # d R / d q_j = [z_j]x R: the cross product of z_j with each column of R
    n, dof = q.shape
    drot = torch.cross(axes[:, :, :, None].expand(n, dof, 3, 3), rot[:, None].expand(n, dof, 3, 3), dim=2)
    drot = drot * rev[:, None, None]
    return pos, rot, dpos, drot, axes


def contract_second(kin: FastKinematics, dpos, drot, axes, w_pos, w_rot) -> torch.Tensor:
    """``sum_k w_k d2 pose_k / dq_i dq_j`` for weights ``w_pos (N, 3)`` and ``w_rot (N, 3, 3)``.

    For revolute joint i <= j: ``d2x/dq_i dq_j = z_i x dx/dq_j`` and ``d2R/dq_i dq_j = [z_i]x dR/dq_j``
    (this also holds for a prismatic j). With ``(z x m) . w = z . (m x w)`` the contraction is
    ``z_i . w_j``, ``w_j = dx/dq_j x w_pos + sum_b (dR/dq_j)[:, b] x w_rot[:, b]``: ``(N, dof, dof)``.
    """
    n, dof, _ = dpos.shape
    wj = torch.cross(dpos, w_pos[:, None, :].expand_as(dpos), dim=-1)
    wj = wj + torch.cross(drot, w_rot[:, None].expand_as(drot), dim=2).sum(-1)
    h = torch.einsum("nia,nja->nij", axes, wj)
    ii = torch.arange(dof, device=dpos.device)
    rev = torch.tensor(kin.revolute, device=dpos.device)
    upper = (ii[:, None] <= ii[None, :]) & rev[:, None]
    h = h * upper
    return h + h.transpose(1, 2) * (ii[:, None] != ii[None, :])
