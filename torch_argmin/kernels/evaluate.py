"""A problem's cost, gradient and Hessian blocks: the compiled term kinds (:mod:`.terms`) summed
over a :class:`~.layout.Table` at one trajectory ``x (T, d)`` (flat index ``t * d + j``). The
Hessian is ``kron(Q, I_d) + blockdiag(blocks)``: ``Q`` the joint terms' band (constant), one
``d x d`` block per knot from the terms that see the kinematics."""
from __future__ import annotations

import math

import numpy as np
from ._cache import kernel, step  # (first: numba's cache keyed on all the kernels' sources)

from . import kinematics as kin
from . import terms as tm
from .layout import PART_JOINTS, PART_POSITION, Targets


@kernel
def _positions_value(value, x, chain, table, p_tgt, pos, rot, axes, origins, scratch):
    """``value`` plus the position targets' values (added in turn, as :func:`evaluate` does)."""
    for m in range(table.p_way.shape[0]):
        kin.fk_frames(x[table.p_way[m]], chain, pos, rot, axes, origins, scratch)
        for i in range(3):
            r = pos[i] - p_tgt[m, i]
            value += table.p_rho[m] * r * r
    return value


@kernel
def _obstacles_value(value, x, chain, table, o_ctr, pos, rot, axes, origins, scratch, c):
    """``value`` plus the obstacle terms' values at every knot (``c (3,)`` scratch)."""
    if table.o_first.shape[0] == 0:
        return value
    idx = np.empty(table.s_seg.shape[0], dtype=np.int64)
    for t in range(x.shape[0]):
        kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
        value += tm.obstacles_value(table, o_ctr, pos, origins, c, idx)
    return value


@step
def row_targets(tg, i):
    """Problem ``i``'s targets of a batch's ``tg``."""
    return Targets(tg.a[i], tg.p[i], tg.o[i])


@kernel
def cost(x, chain, table, tg):
    """``f(x)`` of one trajectory ``x (T, d)`` with targets ``tg`` (the light path of line
    searches: no derivatives)."""
    T, d = x.shape
    value = tm.joint_terms(x, table, tg.a, np.empty((0, 0)))
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    scratch = np.empty((7, 3))
    row = np.empty(3)
    c = np.empty(d)
    s = np.empty(d)
    if table.o_first.shape[0] > 0:  # the whole kinematics at every knot: the orientation from it too
        idx = np.empty(table.s_seg.shape[0], dtype=np.int64)
        for t in range(T):
            kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
            value += tm.orientation_value(rot[2], table.orient) + tm.obstacles_value(table, tg.o, pos, origins, row, idx)
        return _positions_value(value, x, chain, table, tg.p, pos, rot, axes, origins, scratch)
    for t in range(T):
        for j in range(d):
            c[j], s[j] = math.cos(x[t, j]), math.sin(x[t, j])
        kin.last_row_trig(c, s, chain, row, scratch[0])
        value += tm.orientation_value(row, table.orient)
    return _positions_value(value, x, chain, table, tg.p, pos, rot, axes, origins, scratch)


@kernel
def _first_trig(x, delta, eta, step, spaced, c, s, c1, s1):
    """``c``, ``s``: cosines and sines of ``x + eta delta``; with ``spaced``, ``c1``, ``s1``: of
    ``step delta`` (the rotation from one candidate to the next); all ``(T, d)``, written."""
    T, d = x.shape
    for t in range(T):
        for j in range(d):
            a = x[t, j] + eta * delta[t, j]
            c[t, j], s[t, j] = math.cos(a), math.sin(a)
            if spaced:
                h = step * delta[t, j]
                c1[t, j], s1[t, j] = math.cos(h), math.sin(h)


@kernel
def line_costs(x, delta, etas, lo, hi, chain, table, tg, out, stop_below):
    """Costs of the candidates ``clip(x + eta delta)`` ``(T, d)`` for the ``etas (K,)`` in order,
    ``out (K,)`` written; stops at the first finite cost below ``stop_below`` (-inf: never).
    Returns how many were scored.

    What a line search spends its time on is the joints' sines and cosines: where the etas are
    equally spaced (the paper's 0.05, 0.10, ..., 1.00) they advance from one candidate to the
    next by a rotation (four products a joint) instead of two calls of the math library; the
    clipped joints, and etas that are not equally spaced, get them directly. The costs are those
    of :func:`cost` to a few units of round-off."""
    T, d = x.shape
    K = etas.shape[0]
    step = etas[1] - etas[0] if K > 1 else 0.0
    spaced = K > 2
    for e in range(K):
        if abs(etas[e] - (etas[0] + e * step)) > 1e-12 * (1.0 + abs(etas[e])):
            spaced = False
    c = np.empty((T, d))
    s = np.empty((T, d))
    c1 = np.empty((T, d))
    s1 = np.empty((T, d))
    cand = np.empty((T, d))
    cc = np.empty(d)
    sc = np.empty(d)
    row = np.empty(3)
    scratch = np.empty((7, 3))
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    _first_trig(x, delta, etas[0], step, spaced, c, s, c1, s1)
    scored = 0
    for e in range(K):
        eta = etas[e]
        if e > 0:
            for t in range(T):
                for j in range(d):
                    if spaced:
                        cn = c[t, j] * c1[t, j] - s[t, j] * s1[t, j]
                        s[t, j] = s[t, j] * c1[t, j] + c[t, j] * s1[t, j]
                        c[t, j] = cn
                    else:
                        a = x[t, j] + eta * delta[t, j]
                        c[t, j], s[t, j] = math.cos(a), math.sin(a)
        f = 0.0
        for t in range(T):
            for j in range(d):
                v = x[t, j] + eta * delta[t, j]
                q = min(max(v, lo[t, j]), hi[t, j])
                cand[t, j] = q
                if q != v:  # clipped: the bound's own sine and cosine
                    cc[j], sc[j] = math.cos(q), math.sin(q)
                else:
                    cc[j], sc[j] = c[t, j], s[t, j]
            kin.last_row_trig(cc, sc, chain, row, scratch[0])
            f += tm.orientation_value(row, table.orient)
        f += tm.joint_terms(cand, table, tg.a, np.empty((0, 0)))
        f = _positions_value(f, cand, chain, table, tg.p, pos, rot, axes, origins, scratch)
        f = _obstacles_value(f, cand, chain, table, tg.o, pos, rot, axes, origins, scratch, row)
        out[e] = f
        scored += 1
        if math.isfinite(f) and f < stop_below:
            break
    return scored


@kernel
def evaluate(x, chain, table, tg, grad, blocks, gn_blocks, want_gn):
    """Cost of ``x (T, d)``; gradient ``grad (T, d)``, Hessian blocks ``blocks (T, d, d)`` and
    (``want_gn``) Gauss-Newton blocks ``gn_blocks (T, d, d)`` written (the Hessian is
    ``kron(Q, I_d) + blockdiag(blocks)``): the joint terms, then knot by knot the orientation and
    position terms and their blocks, then (where the table has obstacles) the obstacle terms from
    the knots' frames kept by the first pass (a loop of their own: inside the first, their code
    would slow the pose terms' loop of every problem)."""
    T, d = x.shape
    rev = chain.rev
    value = tm.joint_terms(x, table, tg.a, grad)
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    dpos = np.empty((d, 3))
    ju = np.empty((d, 3))
    g_row = np.empty(3)
    h_row = np.empty((3, 3))
    gn_row = np.empty((3, 3))
    g_pos = np.empty(3)
    rw = np.empty(3)
    wj = np.empty((d, 3))
    hj = np.empty((d, 3))
    scratch = np.empty((7, 3))
    obstacles = table.o_first.shape[0] > 0
    frames = np.empty((T if obstacles else 0, 2 * d + 1, 3))  # per knot: the axes, the origins, the end position
    for t in range(T):
        kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
        kin.jacobian_columns(pos, rot, axes, origins, rev, dpos, ju)
        value += tm.orientation(rot[2], table.orient, g_row, h_row, gn_row, want_gn)
        value, curv = tm.position_terms(t, pos, table, tg.p, value, g_pos)
        # gradient: J_x^T g_pos + J_u^T g_row
        for j in range(d):
            grad[t, j] += dpos[j, 0] * g_pos[0] + dpos[j, 1] * g_pos[1] + dpos[j, 2] * g_pos[2]
            grad[t, j] += ju[j, 0] * g_row[0] + ju[j, 1] * g_row[1] + ju[j, 2] * g_row[2]
        kin.second_order(rot, axes, rev, dpos, ju, g_pos, g_row, h_row, rw, wj, hj)
        kin.pose_blocks(axes, rev, dpos, ju, wj, hj, gn_row, curv, want_gn, blocks[t], gn_blocks[t])
        if obstacles:
            for r in range(3):
                for j in range(d):
                    frames[t, j, r] = axes[j, r]
                    frames[t, d + j, r] = origins[j, r]
                frames[t, 2 * d, r] = pos[r]
    if obstacles:
        value += _obstacle_blocks(frames, table, tg.o, rev, grad, blocks, gn_blocks, want_gn)
    return value


@kernel
def _obstacle_blocks(frames, table, o_ctr, rev, grad, blocks, gn_blocks, want_gn):
    """The obstacle terms at every knot from its frames ``(T, 2 d + 1, 3)`` (the axes, the joint
    origins, the end position): value returned, gradient and blocks added."""
    T, d = grad.shape
    buf = np.empty(9 + (tm.MOMENT_FLOATS + 6) * d)
    c, g, u = buf[0:3], buf[3:6], buf[6:9]
    mo = tm.moments(buf[9:9 + tm.MOMENT_FLOATS * d], d)
    uz = buf[9 + tm.MOMENT_FLOATS * d:].reshape(2, d, 3)
    idx = np.empty(table.s_seg.shape[0], dtype=np.int64)
    value = 0.0
    for t in range(T):
        value += tm.obstacles_at_knot(table, o_ctr, frames[t, 2 * d], frames[t, :d], frames[t, d:2 * d], rev, grad[t],
                                      blocks[t], gn_blocks[t], want_gn, mo, c, g, u, uz, idx)
    return value


@kernel
def cross_jvp(x, chain, table, tg, dy, out):
    """``C dp`` of one trajectory at targets ``tg``, the targets moving by ``dy`` (a
    :class:`~.layout.Targets`), ``out (T, d)`` written: a joint target moving by ``dy.a`` gives
    ``-2 rho dy`` at its knot, a position target ``-2 rho J_x^T dy``, an obstacle ``-J^T H_c dy``
    (:func:`.terms.obstacles_cross`)."""
    T, d = x.shape
    rev = chain.rev
    out[:, :] = 0.0
    for a in range(table.a_way.shape[0]):
        for j in range(d):
            out[table.a_way[a], j] -= 2.0 * table.a_rho[a] * dy.a[a, j]
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    scratch = np.empty((7, 3))
    for m in range(table.p_way.shape[0]):
        t = table.p_way[m]
        kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
        for j in range(d):
            z0, z1, z2 = axes[j, 0], axes[j, 1], axes[j, 2]
            if rev[j] > 0.5:
                e0, e1, e2 = pos[0] - origins[j, 0], pos[1] - origins[j, 1], pos[2] - origins[j, 2]
                c0, c1, c2 = z1 * e2 - z2 * e1, z2 * e0 - z0 * e2, z0 * e1 - z1 * e0
            else:
                c0, c1, c2 = z0, z1, z2
            out[t, j] -= 2.0 * table.p_rho[m] * (c0 * dy.p[m, 0] + c1 * dy.p[m, 1] + c2 * dy.p[m, 2])
    if table.o_first.shape[0] == 0:
        return
    c, g, u = np.empty(3), np.empty(3), np.empty(3)
    jac = np.empty((d, 3))
    idx = np.empty(table.s_seg.shape[0], dtype=np.int64)
    for t in range(T):
        kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
        tm.obstacles_cross(table, tg.o, dy.o, pos, axes, origins, rev, out[t], c, g, u, jac, idx)


@kernel
def _differences_dot(x, u, j, rx, ru):
    """``(<D1 x, D1 u>, <D2 x, D2 u>, <D3 x, D3 u>)`` along time for joint ``j`` (``rx``, ``ru (T,)``
    scratch)."""
    T = x.shape[0]
    for t in range(T):
        rx[t], ru[t] = x[t, j], u[t, j]
    out = np.zeros(3)
    for k in range(3):
        for t in range(T - 1 - k):
            rx[t], ru[t] = rx[t + 1] - rx[t], ru[t + 1] - ru[t]
            out[k] += rx[t] * ru[t]
    return out[0], out[1], out[2]


@kernel
def _joint_partials(x, table, tg, u, dt, dw):
    """:func:`cross_vjp`'s joint terms: the smoothness weights' partials ``2 <D^k x, D^k u>`` and the
    joint targets' (their weights' ``2 <x_k - y, u_k>``, their targets' ``-2 rho u_k``)."""
    T, d = x.shape
    rx, ru = np.empty(T), np.empty(T)
    dw.rho_s[:] = 0.0
    for j in range(d):
        s1, s2, s3 = _differences_dot(x, u, j, rx, ru)
        dw.rho_s[0] += 2.0 * s1
        dw.rho_s[1] += 2.0 * s2
        dw.rho_s[2] += 2.0 * s3
    for a in range(table.a_way.shape[0]):
        t = table.a_way[a]
        acc = 0.0
        for j in range(d):
            acc += 2.0 * (x[t, j] - tg.a[a, j]) * u[t, j]
            dt.a[a, j] = -2.0 * table.a_rho[a] * u[t, j]
        dw.a_rho[a] = acc


@kernel
def _obstacle_partials(table, o_ctr, pos, axes, origins, rev, u_t, dt_o, dw_o, c, g, uv, v, jac, idx):
    """:func:`cross_vjp`'s obstacle terms at one knot (its frames ``pos``, ``axes``, ``origins``;
    ``u_t (d,)``): each acting pair adds ``<g / rho, J u_t>`` to its obstacle's weight partial
    ``dw_o (K,)`` and ``-H J u_t`` to its centre's ``dt_o (K, 3)`` (``c``, ``g``, ``uv``, ``v (3,)``,
    ``jac (d, 3)``, ``idx (S,)`` scratch)."""
    d = axes.shape[0]
    for kk in range(table.o_first.shape[0]):
        rho = table.o_rho[kk]
        for q in range(tm.spheres_in_reach(table, kk, pos, origins, o_ctr[kk], idx)):
            last = tm.link_point(idx[q], table, pos, origins, c)
            _, acting, alpha, beta = tm.obstacle_pair(c, o_ctr[kk], 1.0, table.o_reach[kk], g, uv)
            if not acting:
                continue
            kin.point_columns(c, last, axes, origins, rev, jac)
            for a in range(3):
                v[a] = 0.0
                for j in range(d):
                    v[a] += jac[j, a] * u_t[j]
            uvv = uv[0] * v[0] + uv[1] * v[1] + uv[2] * v[2]
            for a in range(3):
                dw_o[kk] += g[a] * v[a]
                dt_o[kk, a] -= rho * (alpha * uv[a] * uvv - beta * v[a])


@kernel
def cross_vjp(x, chain, table, tg, u, dt, dw):
    """``<d/d theta grad_x f(x), u>`` for every constant ``theta`` of the table at one trajectory
    ``x (T, d)``, ``u (T, d)`` (the transpose of :func:`cross_jvp`, and the weights' partials): the
    targets' ``dt`` (a :class:`~.layout.Targets`) and the weights' ``dw`` (a :class:`~.layout.Partials`)
    written. Each term is ``rho`` times a function of ``x`` and its target, so
    a weight's partial is ``<grad_x (term / rho), u>`` and a target's ``-2 rho u_k`` (joints), ``-2
    rho J u_k`` (positions), ``-H J u_k`` (obstacle centres, ``H`` the pair's Hessian in its sphere's
    centre); the orientation's roll and pitch: ``-2 rho <grad roll, J_row u_k>`` (and pitch)."""
    T, d = x.shape
    rev = chain.rev
    _joint_partials(x, table, tg, u, dt, dw)
    dw.orient[:] = 0.0
    dt.p[:, :] = 0.0
    dw.p_rho[:] = 0.0
    dt.o[:, :] = 0.0
    dw.o_rho[:] = 0.0
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    dpos = np.empty((d, 3))
    ju = np.empty((d, 3))
    scratch = np.empty((7, 3))
    w_row, w_pos = np.empty(3), np.empty(3)
    c, g, uv, v = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    jac = np.empty((d, 3))
    idx = np.empty(table.s_seg.shape[0], dtype=np.int64)
    rho_o = table.orient[0]
    for t in range(T):
        kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
        kin.jacobian_columns(pos, rot, axes, origins, rev, dpos, ju)
        for k in range(3):
            w_row[k] = 0.0
            w_pos[k] = 0.0
            for j in range(d):
                w_row[k] += ju[j, k] * u[t, j]
                w_pos[k] += dpos[j, k] * u[t, j]
        pa, rb, rc, er, ep, _ = tm.orientation_parts(rot[2], table.orient)
        roll_w = rb * w_row[1] + rc * w_row[2]
        dw.orient[0] += 2.0 * (ep * pa * w_row[0] + er * roll_w)
        dw.orient[1] -= 2.0 * rho_o * roll_w
        dw.orient[2] -= 2.0 * rho_o * pa * w_row[0]
        for m in range(table.p_way.shape[0]):
            if table.p_way[m] == t:
                for i in range(3):
                    dw.p_rho[m] += 2.0 * (pos[i] - tg.p[m, i]) * w_pos[i]
                    dt.p[m, i] = -2.0 * table.p_rho[m] * w_pos[i]
        if table.o_first.shape[0] > 0:
            _obstacle_partials(table, tg.o, pos, axes, origins, rev, u[t], dt.o, dw.o_rho, c, g, uv, v, jac, idx)


@kernel
def achieved(x, chain, parts, out):
    """The parameter ``x (T, d)`` achieves, ``out (m,)``: the rows ``parts (R, 2)`` of kinds
    ``PART_JOINTS`` (the joints at a knot) and ``PART_POSITION`` (the end position at a knot) in
    order; continuation rows (``PART_CONTINUATION``, their width) are skipped (left as they are)."""
    d = x.shape[1]
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    scratch = np.empty((7, 3))
    c = 0
    for r in range(parts.shape[0]):
        kind, t = parts[r, 0], parts[r, 1]
        if kind == PART_JOINTS:
            for j in range(d):
                out[c] = x[t, j]
                c += 1
        elif kind == PART_POSITION:
            kin.fk_frames(x[t], chain, pos, rot, axes, origins, scratch)
            for i in range(3):
                out[c] = pos[i]
                c += 1
        else:
            c += t


@kernel
def evaluate_repeat(reps, x, chain, table, tg):
    """:func:`evaluate` ``reps`` times at ``x (T, d)`` without the Gauss-Newton blocks (for timing
    the evaluation alone, without the call overhead of Python); returns the sum of the costs."""
    T, d = x.shape
    grad = np.empty((T, d))
    blocks = np.empty((T, d, d))
    gnb = np.empty((T, d, d))
    s = 0.0
    for _ in range(reps):
        s += evaluate(x, chain, table, tg, grad, blocks, gnb, False)
    return s
