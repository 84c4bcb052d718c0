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

# From this many configurations on (with frames: the second; the rotation's last row: the third),
# the planar layout is faster (measured on one CPU thread: the product layouts cost 145 / 237 /
# 114 us at 50 configurations against 655 / 751 / 369 us planar; at 2000, 3.5 / 4.8 / 2.1 ms
# against 1.1 / 1.7 / 0.6 ms: below the crossover the count of tensor operations is what costs time).
PLANAR_FROM = 512
PLANAR_FRAMES_FROM = 384
PLANAR_ROW_FROM = 768
# Beyond this many configurations the planar layout runs in slices of it: its temporaries then
# stay in the cache (memory traffic, not arithmetic, bounds it there; measured at 180 000
# configurations: the rotation's last row 48 -> 24 ms, the pose 98 -> 54 ms).
PLANAR_SLICE = 16384


def _sliced(fn, q: torch.Tensor, *args):
    """``fn(q, *args)`` on slices of ``PLANAR_SLICE`` configurations, outputs concatenated."""
    parts = [fn(q[i:i + PLANAR_SLICE], *args) for i in range(0, q.shape[0], PLANAR_SLICE)]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat(p) for p in zip(*parts))
    return torch.cat(parts)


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
        # [k_j | u_j (| w_j)] transposed, (dof, 4 or 5, 3): the planar kernel's constant factors
        cols = [self.k, self.u[..., None]] + ([self.w[..., None]] if self.has_prismatic else [])
        self.kuw_t = torch.cat(cols, dim=-1).transpose(1, 2).contiguous()
        self.k_t = self.k.transpose(1, 2).contiguous()
        # the joint transforms as G_j(q) = G0_j + Gc_j cos q_j + Gs_j sin q_j (+ Gq_j q_j for a
        # prismatic joint), (dof, 4, 4) constants: k Rz(q) = k diag(0, 0, 1) + k diag(1, 1, 0) c
        # + k [[0, -1, 0], [1, 0, 0], [0, 0, 0]] s
        dof = self.dof
        zc = torch.zeros(3, 3, dtype=dtype, device=device)
        e0, ec, es = zc.clone(), zc.clone(), zc.clone()
        e0[2, 2], ec[0, 0], ec[1, 1], es[0, 1], es[1, 0] = 1.0, 1.0, 1.0, -1.0, 1.0
        rev = self.rev_float[:, None, None]
        g0 = torch.zeros(dof, 4, 4, dtype=dtype, device=device)
        g0[:, :3, :3] = rev * (self.k @ e0) + (1.0 - rev) * self.k  # a prismatic joint keeps k
        g0[:, :3, 3], g0[:, 3, 3] = self.u, 1.0
        gc = torch.zeros_like(g0)
        gc[:, :3, :3] = rev * (self.k @ ec)
        gs = torch.zeros_like(g0)
        gs[:, :3, :3] = rev * (self.k @ es)
        gq = torch.zeros_like(g0)
        gq[:, :3, 3] = self.w
        self.g0, self.gc, self.gs, self.gq = g0, gc, gs, gq
        return self

    def _joint_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """``q (N, dof)`` -> every joint's transform ``G_j(q_j)`` ``(N, dof, 4, 4)``: three
        elementwise operations on the constants (the small-batch layouts' first step)."""
        c, s = torch.cos(q)[..., None, None], torch.sin(q)[..., None, None]
        m = self.g0 + self.gc * c + self.gs * s
        return m + self.gq * q[..., None, None] if self.has_prismatic else m

    def forward(self, q: torch.Tensor, frames: bool = False):
        """``q (N, dof)`` -> position ``(N, 3)``, rotation ``(N, 3, 3)`` of the end link.

        With ``frames=True`` also returns the world joint axes ``(N, dof, 3)`` and joint origins
        ``(N, dof, 3)`` that the geometric Jacobian needs.

        Two layouts of the same product, chosen by size (they agree to rounding): below
        ``PLANAR_FROM`` configurations, one batched 4x4 product per joint (fewest tensor
        operations: at small batches their count is what costs time); from there on, the planar
        form (:meth:`_forward_planar`), whose operations run on long contiguous rows.
        """
        if q.shape[0] > PLANAR_SLICE:
            return _sliced(self._forward_planar, q, frames)
        if q.shape[0] >= (PLANAR_FRAMES_FROM if frames else PLANAR_FROM):
            return self._forward_planar(q, frames)
        m = self._joint_transforms(q)
        g = m[:, 0]
        chain = [g]
        for j in range(1, self.dof):
            g = torch.bmm(g, m[:, j])
            chain.append(g)
        end = torch.matmul(g, self.tail)
        pos, rot_end = end[:, :3, 3], end[:, :3, :3]
        if frames:
            gs = torch.stack(chain, dim=1)  # (N, dof, 4, 4)
            axes = (gs[..., :3, :3] * self.e[:, None, :]).sum(-1)
            return pos, rot_end, axes, gs[..., :3, 3]
        return pos, rot_end

    def _forward_planar(self, q: torch.Tensor, frames: bool):
        """:meth:`forward` with the configurations along the last axis: ``R (3, 3, N)``, ``t (3, N)``.

        Per joint, ``R_{j-1} [k_j | u_j | w_j]`` is one matrix product with a constant (a large
        GEMM over all N), then the two columns mixed by ``cos q_j``, ``sin q_j``:
        ``R_j = R_{j-1} k_j Rz(q_j)``, ``t_j = t_{j-1} + R_{j-1} (u_j + w_j q_j)``.
        """
        qt = q.transpose(0, 1)  # (dof, N)
        qr = qt * self.rev_float[:, None] if self.has_prismatic else qt
        c, s = torch.cos(qr), torch.sin(qr)
        rot = t = None
        axes, origins = [], []
        for j in range(self.dof):
            if rot is None:  # the root frame is the identity
                a = self.kuw_t[j].transpose(0, 1)[:, :, None].expand(3, self.kuw_t.shape[1], q.shape[0])
                t = a[:, 3]
            else:
                a = torch.matmul(self.kuw_t[j], rot)  # (3, 4 or 5, N)
                t = t + a[:, 3]
            if self.has_prismatic:
                t = t + a[:, 4] * qt[j]
            a0, a1 = a[:, 0], a[:, 1]
            rot = torch.stack((a0 * c[j] + a1 * s[j], a1 * c[j] - a0 * s[j], a[:, 2]), dim=1)
            if frames:
                axes.append(rot)
                origins.append(t)
        pos = (t + torch.einsum("ikn,k->in", rot, self.tail[:3, 3])).transpose(0, 1)
        rot_end = torch.matmul(self.tail[:3, :3].transpose(0, 1), rot).permute(2, 0, 1)
        if frames:
            axes = torch.einsum("jikn,jk->nji", torch.stack(axes), self.e)
            return pos, rot_end, axes, torch.stack(origins).permute(2, 0, 1)
        return pos, rot_end


    def last_row(self, q: torch.Tensor) -> torch.Tensor:
        """The last row of the end link's rotation (the root frame's z axis seen from the end
        link): ``q (N, dof)`` -> ``(N, 3)``, at a fraction of :meth:`forward`'s cost.

        ``u_j = u_{j-1} k_j Rz(q_j)`` needs one row per joint and no translation: below
        ``PLANAR_ROW_FROM`` configurations one ``(N, 1, 3) x (N, 3, 3)`` product per joint, from
        there on the planar layout ``u (3, N)``. Differentiable, like :meth:`forward`."""
        if q.shape[0] > PLANAR_SLICE:
            return _sliced(self.last_row, q)
        if q.shape[0] < PLANAR_ROW_FROM:  # the row through the joints' 3x3 blocks, one bmm each
            m = self._joint_transforms(q)[..., :3, :3]
            row = m[:, 0, 2:3]  # (N, 1, 3)
            for j in range(1, self.dof):
                row = torch.bmm(row, m[:, j])
            return torch.matmul(row[:, 0], self.tail[:3, :3])
        qt = q.transpose(0, 1)
        qr = qt * self.rev_float[:, None] if self.has_prismatic else qt
        c, s = torch.cos(qr), torch.sin(qr)
        row = None
        for j in range(self.dof):
            if row is None:  # the root frame's z row times k_0
                a = self.k[0][2][:, None].expand(3, q.shape[0])
            else:
                a = torch.matmul(self.k_t[j], row)  # (3, N): (u k_j)^T = k_j^T u^T
            row = torch.stack((a[0] * c[j] + a[1] * s[j], a[1] * c[j] - a[0] * s[j], a[2]))
        return torch.matmul(self.tail[:3, :3].transpose(0, 1), row).transpose(0, 1)


def _linear_columns(pos, axes, origins, rev):
    """``dx/dq_j`` for every joint: ``z_j x (x - o_j)`` (revolute) or ``z_j`` (prismatic), ``(N, dof, 3)``."""
    return torch.where(rev[:, None], torch.cross(axes, pos[:, None, :] - origins, dim=-1), axes)


def geometric_jacobian(kin: FastKinematics, q: torch.Tensor):
    """Linear and angular Jacobian columns, ``q (N, dof)`` -> two ``(N, dof, 3)`` (differentiable)."""
    pos, _, axes, origins = kin.forward(q, frames=True)
    rev = kin.rev_bool
    return _linear_columns(pos, axes, origins, rev), axes * rev[:, None]


def position_first_order(kin: FastKinematics, q: torch.Tensor):
    """The pose and the position's derivatives, ``q (N, dof)``: ``pos (N, 3)``, ``rot (N, 3, 3)``,
    ``dpos (N, dof, 3)`` (derivative with respect to joint j in slot j) and ``axes (N, dof, 3)``
    (world joint axes). The rotation's derivatives follow from ``rot`` and ``axes``
    (:func:`rotation_derivatives`, :func:`last_row_derivatives`) where they are needed."""
    pos, rot, axes, origins = kin.forward(q, frames=True)
    if kin.has_prismatic:
        dpos = _linear_columns(pos, axes, origins, kin.rev_bool)
    else:
        dpos = torch.cross(axes, pos[:, None, :] - origins, dim=-1)
    return pos, rot, dpos, axes


def rotation_derivatives(kin: FastKinematics, rot: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """``d R / d q_j = [z_j]x R`` (zero for a prismatic joint): ``(N, dof, 3, 3)``."""
    n, dof = axes.shape[0], axes.shape[1]
    drot = torch.cross(axes[:, :, :, None].expand(n, dof, 3, 3), rot[:, None].expand(n, dof, 3, 3), dim=2)
    return drot * kin.rev_float[:, None, None] if kin.has_prismatic else drot


def last_row_derivatives(kin: FastKinematics, rot: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """The last row of :func:`rotation_derivatives`, ``(N, dof, 3)``: row 2 of ``[z_j]x R`` is
    ``z_j0 R[1, :] - z_j1 R[0, :]`` (what roll and pitch terms need, at a fraction of the cost)."""
    ju = axes[:, :, 0, None] * rot[:, None, 1] - axes[:, :, 1, None] * rot[:, None, 0]
    return ju * kin.rev_float[:, None] if kin.has_prismatic else ju


def contract_second(kin: FastKinematics, dpos, drot, axes, w_pos, w_rot) -> torch.Tensor:
    """``sum_k w_k d2 pose_k / dq_i dq_j`` for weights ``w_pos (N, 3)`` and ``w_rot (N, 3, 3)``.

    For revolute joint i <= j: ``d2x/dq_i dq_j = z_i x dx/dq_j`` and ``d2R/dq_i dq_j = [z_i]x dR/dq_j``
    (this also holds for a prismatic j). With ``(z x m) . w = z . (m x w)`` the contraction is
    ``z_i . w_j``, ``w_j = dx/dq_j x w_pos + sum_b (dR/dq_j)[:, b] x w_rot[:, b]``: ``(N, dof, dof)``.
    """
    wj = torch.cross(dpos, w_pos[:, None, :].expand_as(dpos), dim=-1)
    wj = wj + torch.cross(drot, w_rot[:, None].expand_as(drot), dim=2).sum(-1)
    return _symmetric_contraction(kin, axes, wj)


def contract_second_row(kin: FastKinematics, dpos, axes, rot, w_pos, w_row) -> torch.Tensor:
    """:func:`contract_second` for a rotation weight with only a last row ``w_row (N, 3)`` (the
    roll and pitch terms see nothing else), without the rotation's derivatives.

    With ``W = e_3 w_row^T``: ``sum_b (dR/dq_j)[:, b] x W[:, b] = (dR/dq_j w_row) x e_3`` and
    ``dR/dq_j w_row = z_j x (R w_row)`` (zero for a prismatic j): one cross product per joint
    instead of three. ``(N, dof, dof)``."""
    v = torch.cross(axes, (rot @ w_row[..., None]).transpose(1, 2).expand_as(axes), dim=-1)
    if kin.has_prismatic:
        v = v * kin.rev_float[:, None]
    wj = torch.cross(dpos, w_pos[:, None, :].expand_as(dpos), dim=-1)
    wj = wj + torch.stack((v[..., 1], -v[..., 0], torch.zeros_like(v[..., 0])), dim=-1)
    return _symmetric_contraction(kin, axes, wj)


def _symmetric_contraction(kin: FastKinematics, axes, wj) -> torch.Tensor:
    """The contracted Hessian ``z_i . w_j`` for ``i <= j`` (revolute i), mirrored below the
    diagonal: ``axes, wj (N, dof, 3)`` -> ``(N, dof, dof)``."""
    h = torch.matmul(axes, wj.transpose(1, 2)) * kin.upper_mask
    return h + h.transpose(1, 2) * kin.offdiag_mask
