"""Forward kinematics of a folded chain (:class:`~.layout.Chain`) and its first and second
derivatives contracted with a cost's gradient, for one configuration. No allocation: the callers
pass scratch arrays (these run once per knot)."""
from __future__ import annotations

import math

from ._cache import kernel  # (first: numba's cache keyed on all the kernels' sources)


@kernel
def fk_frames(q, chain, pos, rot, axes, origins, scratch):
    """Pose of the end link and the world joint axes and origins of one configuration ``q (d,)``:
    ``pos (3,)``, ``rot (3, 3)``, ``axes (d, 3)``, ``origins (d, 3)`` written; ``scratch (7, 3)``.
    A prismatic joint's origin includes its own slide."""
    k, u, w, tail, rev = chain
    d = q.shape[0]
    r = scratch[0:3]
    m = scratch[3:6]
    t = scratch[6]
    r[:, :] = 0.0
    r[0, 0] = r[1, 1] = r[2, 2] = 1.0
    t[:] = 0.0
    for j in range(d):
        # m = r @ k_j (the joint's rotation before its own motion); t += r @ u_j
        for i in range(3):
            for c in range(3):
                m[i, c] = r[i, 0] * k[j, 0, c] + r[i, 1] * k[j, 1, c] + r[i, 2] * k[j, 2, c]
        for i in range(3):
            t[i] += r[i, 0] * u[j, 0] + r[i, 1] * u[j, 1] + r[i, 2] * u[j, 2]
        if rev[j] > 0.5:
            cq, sq = math.cos(q[j]), math.sin(q[j])
            for i in range(3):
                a0, a1 = m[i, 0], m[i, 1]
                r[i, 0] = a0 * cq + a1 * sq
                r[i, 1] = a1 * cq - a0 * sq
                r[i, 2] = m[i, 2]
                axes[j, i] = m[i, 2]
        else:  # prismatic: the axis is r @ w_j, the rotation m
            for i in range(3):
                axes[j, i] = r[i, 0] * w[j, 0] + r[i, 1] * w[j, 1] + r[i, 2] * w[j, 2]
            for i in range(3):
                t[i] += axes[j, i] * q[j]
                for c in range(3):
                    r[i, c] = m[i, c]
        for i in range(3):
            origins[j, i] = t[i]
    for i in range(3):
        pos[i] = t[i] + r[i, 0] * tail[0, 3] + r[i, 1] * tail[1, 3] + r[i, 2] * tail[2, 3]
        for c in range(3):
            rot[i, c] = r[i, 0] * tail[0, c] + r[i, 1] * tail[1, c] + r[i, 2] * tail[2, c]


@kernel
def last_row_trig(c, s, chain, row, scratch):
    """The last row of the end link's rotation (what roll and pitch need: one row through the
    chain, ``row_j = row_{j-1} k_j Rz(q_j)``), ``row (3,)`` written, from the joints' cosines and
    sines ``c``, ``s (d,)`` (a prismatic joint's are not read: the row does not see it);
    ``scratch (3,)``."""
    k, tail, rev = chain.k, chain.tail, chain.rev
    d = c.shape[0]
    row[0], row[1], row[2] = 0.0, 0.0, 1.0
    for j in range(d):
        for m in range(3):
            scratch[m] = row[0] * k[j, 0, m] + row[1] * k[j, 1, m] + row[2] * k[j, 2, m]
        if rev[j] > 0.5:
            row[0] = scratch[0] * c[j] + scratch[1] * s[j]
            row[1] = scratch[1] * c[j] - scratch[0] * s[j]
            row[2] = scratch[2]
        else:
            row[0], row[1], row[2] = scratch[0], scratch[1], scratch[2]
    for m in range(3):
        scratch[m] = row[0] * tail[0, m] + row[1] * tail[1, m] + row[2] * tail[2, m]
    row[0], row[1], row[2] = scratch[0], scratch[1], scratch[2]


@kernel
def jacobian_columns(pos, rot, axes, origins, rev, dpos, ju):
    """The end position's and the rotation's last row's derivatives in every joint, ``dpos``, ``ju
    (d, 3)`` written: ``z_j x (x - o_j)`` and ``z_j0 R[1] - z_j1 R[0]`` (revolute), ``z_j`` and 0
    (prismatic)."""
    for j in range(axes.shape[0]):
        z0, z1, z2 = axes[j, 0], axes[j, 1], axes[j, 2]
        if rev[j] > 0.5:
            e0, e1, e2 = pos[0] - origins[j, 0], pos[1] - origins[j, 1], pos[2] - origins[j, 2]
            dpos[j, 0] = z1 * e2 - z2 * e1
            dpos[j, 1] = z2 * e0 - z0 * e2
            dpos[j, 2] = z0 * e1 - z1 * e0
            for c in range(3):
                ju[j, c] = z0 * rot[1, c] - z1 * rot[0, c]
        else:
            dpos[j, 0], dpos[j, 1], dpos[j, 2] = z0, z1, z2
            ju[j, 0] = ju[j, 1] = ju[j, 2] = 0.0


@kernel
def point_columns(point, last, axes, origins, rev, jac):
    """The derivatives of a point fixed to the link after joint ``last`` (moved by joints ``0 ..
    last``) in every joint, ``jac (d, 3)`` written: ``z_j x (point - o_j)`` (revolute), ``z_j``
    (prismatic), zero after ``last``."""
    for j in range(axes.shape[0]):
        z0, z1, z2 = axes[j, 0], axes[j, 1], axes[j, 2]
        if j > last:
            jac[j, 0] = jac[j, 1] = jac[j, 2] = 0.0
        elif rev[j] > 0.5:
            e0, e1, e2 = point[0] - origins[j, 0], point[1] - origins[j, 1], point[2] - origins[j, 2]
            jac[j, 0] = z1 * e2 - z2 * e1
            jac[j, 1] = z2 * e0 - z0 * e2
            jac[j, 2] = z0 * e1 - z1 * e0
        else:
            jac[j, 0], jac[j, 1], jac[j, 2] = z0, z1, z2


@kernel
def second_order(rot, axes, rev, dpos, ju, g_pos, g_row, h_row, rw, wj, hj):
    """The second-order kinematics contracted with the pose gradient at one knot
    (``contract_second_row``): ``wj (d, 3)``, ``w_j = dx/dq_j x g_pos + (v_j1, -v_j0, 0)``,
    ``v_j = z_j x (R g_row)``, and ``hj (d, 3)``, the columns of ``H_row J_u``, written.
    ``rot (3, 3)``, ``axes``, ``dpos``, ``ju (d, 3)``, ``g_pos``, ``g_row (3,)``,
    ``h_row (3, 3)``; ``rw (3,)`` scratch (``R g_row``)."""
    d = axes.shape[0]
    for i in range(3):
        rw[i] = rot[i, 0] * g_row[0] + rot[i, 1] * g_row[1] + rot[i, 2] * g_row[2]
    for j in range(d):
        z0, z1, z2 = axes[j, 0], axes[j, 1], axes[j, 2]
        if rev[j] > 0.5:
            v0 = z1 * rw[2] - z2 * rw[1]
            v1 = z2 * rw[0] - z0 * rw[2]
        else:
            v0 = v1 = 0.0
        wj[j, 0] = dpos[j, 1] * g_pos[2] - dpos[j, 2] * g_pos[1] + v1
        wj[j, 1] = dpos[j, 2] * g_pos[0] - dpos[j, 0] * g_pos[2] - v0
        wj[j, 2] = dpos[j, 0] * g_pos[1] - dpos[j, 1] * g_pos[0]
        # H_row J_u, column j
        for c in range(3):
            hj[j, c] = h_row[c, 0] * ju[j, 0] + h_row[c, 1] * ju[j, 1] + h_row[c, 2] * ju[j, 2]


@kernel
def pose_blocks(axes, rev, dpos, ju, wj, hj, gn_row, curv, want_gn, block, gn_block):
    """The pose terms' Hessian block ``block (d, d)`` at one knot, ``h_ij = z_i . w_j``
    (revolute ``i``) ``+ curv J_x^T J_x + J_u^T H_row J_u``, and (``want_gn``) its Gauss-Newton
    part ``gn_block (d, d)`` (``curv J_x^T J_x + J_u^T GN_row J_u``), written. ``axes``,
    ``dpos``, ``ju``, ``wj``, ``hj (d, 3)`` (see :func:`second_order`), ``gn_row (3, 3)``."""
    d = axes.shape[0]
    for i in range(d):
        for j in range(i, d):
            h = 0.0
            if rev[i] > 0.5:
                h = axes[i, 0] * wj[j, 0] + axes[i, 1] * wj[j, 1] + axes[i, 2] * wj[j, 2]
            jj = dpos[i, 0] * dpos[j, 0] + dpos[i, 1] * dpos[j, 1] + dpos[i, 2] * dpos[j, 2]
            uu = ju[i, 0] * hj[j, 0] + ju[i, 1] * hj[j, 1] + ju[i, 2] * hj[j, 2]
            block[i, j] = h + curv * jj + uu
            if i != j:
                block[j, i] = h + curv * jj + ju[j, 0] * hj[i, 0] + ju[j, 1] * hj[i, 1] + ju[j, 2] * hj[i, 2]
            if want_gn:
                gu = 0.0
                for a in range(3):
                    gu += ju[i, a] * (gn_row[a, 0] * ju[j, 0] + gn_row[a, 1] * ju[j, 1] + gn_row[a, 2] * ju[j, 2])
                gn_block[i, j] = curv * jj + gu
                gn_block[j, i] = curv * jj + gu
