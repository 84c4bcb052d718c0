"""Compiled CPU kernels (numba) of the library's own trajectory problems: the evaluation, the
banded factorisations, the box-QP step and the whole batched Newton solve.

Every kernel lives in this one module (numba's cache does not see edits across files) and takes
plain float64 arrays only, never Python objects; :mod:`torch_argmin.engine` turns a problem into
those arrays (its *compiled form*) and back. The arithmetic mirrors the torch engine
(:mod:`torch_argmin._newton`, :mod:`torch_argmin.derivatives`) operation for operation, so that
both engines take the same iterates to rounding; where the torch engine's choices are written
out (damping ladder, box-QP rounds, line search), the constants are passed in from it.

Layouts (one problem; the batch is an outer loop, run without the GIL so that the engine can
give slices of a batch to several threads):

- a trajectory ``x (T, d)``; flat index ``t * d + j``;
- the chain (see ``robots.Robot.folded_chain``): ``k (d, 3, 3)``, ``u (d, 3)``, ``w (d, 3)``,
  ``tail (4, 4)``, ``rev (d,)`` 1.0 for a revolute joint, 0.0 for a prismatic one;
- the joint terms: ``band (T, W)`` the lower band of ``Q`` (``band[t, k] = Q[t, t-k]``),
  ``rho_s (3,)`` the smoothness weights, anchors ``(way (A,), rho (A,), target (A, d))``;
- the way-point terms: orientation ``orient = (rho, roll, pitch, wrap)``, positions
  ``(way (P,), rho (P,), target (P, 3))``;
- a symmetric matrix in lower band storage ``ab (n, kd + 1)``, ``ab[j, k] = A[j + k, j]``
  (LAPACK's lower storage, transposed so that rows are contiguous).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# status codes of the Newton kernel (the order of engine.STATUS_NAMES)
MAX_ITERS, CONVERGED, LINE_SEARCH_FAILED, NONFINITE = 0, 1, 2, 3

# The Newton kernels' constants ``consts`` (float64, one entry a name, in this order): the values of
# these names of torch_argmin._newton (their one source), put in an array by
# engine._newton_constants; ``C_<name>`` is the index of each.
NEWTON_CONSTANTS = ("ARMIJO", "HALVINGS", "QP_ROUNDS", "MAX_DAMPING", "GOOD_MODEL", "FAIR_MODEL", "RELAX", "HALVE",
                    "GROW", "POOR_FLOOR", "SHORT_FLOOR", "CAP", "ZERO_BELOW", "RETRY_GROWTH", "RETRY_FLOOR",
                    "NEGLIGIBLE", "SLACK_FLOOR", "SLACK_EPS", "EXTRAPOLATE_MODEL", "LONGER_STEP", "GN_KEEP",
                    "RATIO_GUARD", "STALLED_EPS", "QP_TINY", "EXTRAPOLATE")
(C_ARMIJO, C_HALVINGS, C_QP_ROUNDS, C_MAX_DAMPING, C_GOOD_MODEL, C_FAIR_MODEL, C_RELAX, C_HALVE, C_GROW,
 C_POOR_FLOOR, C_SHORT_FLOOR, C_CAP, C_ZERO_BELOW, C_RETRY_GROWTH, C_RETRY_FLOOR, C_NEGLIGIBLE, C_SLACK_FLOOR,
 C_SLACK_EPS, C_EXTRAPOLATE_MODEL, C_LONGER_STEP, C_GN_KEEP, C_RATIO_GUARD, C_STALLED_EPS, C_QP_TINY,
 C_EXTRAPOLATE) = range(25)  # (EXTRAPOLATE, the longer steps' three factors, last: entries 24, 25, 26)
# The damping ladder's constants ``lc`` (float64) of :func:`factor`: the values of these names of
# torch_argmin.derivatives.linalg in this order, LADDER's three levels spread over three entries;
# ``L_<name>`` is the index of each (of the first level for LADDER).
LADDER_CONSTANTS = ("LADDER", "DAMPING_START", "DAMPING_GROWTH", "DAMPING_TRIES", "SAFETY", "RETRY_ABOVE_START",
                    "SCALE_OFFSET")
L_LADDER, L_DAMPING_START, L_DAMPING_GROWTH, L_DAMPING_TRIES, L_SAFETY, L_RETRY_ABOVE_START, L_SCALE_OFFSET = (
    0, 3, 4, 5, 6, 7, 8)


# -- kinematics ---------------------------------------------------------------------------------
@njit(cache=True)
def _fk_frames(q, k, u, w, tail, rev, pos, rot, axes, origins, scratch):
    """Pose of the end link and the world joint axes and origins of one configuration
    ``q (d,)``: ``pos (3,)``, ``rot (3, 3)``, ``axes (d, 3)``, ``origins (d, 3)`` written;
    ``scratch (7, 3)`` (no allocation: this runs once per way-point)."""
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


# -- the cost terms -----------------------------------------------------------------------------
@njit(cache=True)
def _roll_error(roll, target, wrap):
    e = roll - target
    if wrap:
        two_pi = 2.0 * math.pi
        v = e + math.pi
        return v - two_pi * math.floor(v / two_pi) - math.pi
    return e


@njit(cache=True)
def _orientation(row, orient, grad, hess, gn, want_gn):
    """Value of the roll/pitch term at one way-point from the rotation's last row ``(3,)``;
    its gradient ``(3,)``, Hessian ``(3, 3)`` and (``want_gn``) Gauss-Newton part in the row
    (written). The formulas of ``Orientation.derivatives``."""
    rho, roll_d, pitch_d, wrap = orient[0], orient[1], orient[2], orient[3] > 0.5
    a, b, c = row[0], row[1], row[2]
    s2 = b * b + c * c
    ok = s2 > 0
    inv = 1.0 / s2 if ok else 0.0
    s = math.sqrt(s2)
    er = _roll_error(math.atan2(b, c) if ok else 0.0, roll_d, wrap)
    ep = -math.atan2(a, s) - pitch_d
    p_a, r_b, r_c = -s * inv, c * inv, -b * inv
    two = 2.0 * rho
    grad[0], grad[1], grad[2] = two * ep * p_a, two * er * r_b, two * er * r_c
    er_inv2 = er * inv * inv
    bc = 2.0 * b * c * er_inv2
    h_bc = r_b * r_c + (b * b - c * c) * er_inv2
    hess[:, :] = 0.0
    hess[0, 0] = two * (p_a * p_a + ep * a * p_a * inv)
    hess[1, 1] = two * (r_b * r_b - bc)
    hess[1, 2] = hess[2, 1] = two * h_bc
    hess[2, 2] = two * (r_c * r_c + bc)
    if want_gn:
        gn[:, :] = 0.0
        gn[0, 0] = two * p_a * p_a
        gn[1, 1] = two * r_b * r_b
        gn[1, 2] = gn[2, 1] = two * r_b * r_c
        gn[2, 2] = two * r_c * r_c
    return rho * (er * er + ep * ep)


@njit(cache=True)
def _orientation_value(row, orient):
    """The roll/pitch term at one way-point (what ``Orientation.per_waypoint_row`` computes)."""
    rho, roll_d, pitch_d, wrap = orient[0], orient[1], orient[2], orient[3] > 0.5
    a, b, c = row[0], row[1], row[2]
    c2 = b * b + c * c
    ok = c2 > 0
    pitch = -math.atan2(a, math.sqrt(c2) if ok else 0.0)
    roll = math.atan2(b, c) if ok else 0.0
    er = _roll_error(roll, roll_d, wrap)
    ep = pitch - pitch_d
    return rho * (er * er + ep * ep)


@njit(cache=True)
def _adjoint_add(r, scale, extra, extra_scale, out):
    """``out = D_1^T (scale r) + extra_scale extra`` along time for one joint: ``r (L,)`` ->
    ``out (L + 1,)`` (``D_1^T r [t] = r[t - 1] - r[t]``, zero outside), ``extra (L + 1,)``."""
    L = r.shape[0]
    for t in range(L + 1):
        a = scale * r[t - 1] if t >= 1 else 0.0
        b = scale * r[t] if t < L else 0.0
        out[t] = (a - b) + extra_scale * extra[t] if extra.shape[0] else a - b


@njit(cache=True)
def _joint_terms(x, rho_s, a_way, a_rho, a_tgt, grad):
    """Smoothness plus anchors at ``x (T, d)``: value; gradient ``(T, d)`` written (or skipped
    where ``grad`` has no rows). The gradient as ``Smoothness.value_and_gradient`` nests it:
    ``D^T (D^T (D^T (2 rho_j r3) + 2 rho_a r2) + 2 rho_v r1)``, whose round-off is that of
    the torch engine (near an optimum the terms cancel)."""
    T, d = x.shape
    rv, ra, rj = rho_s[0], rho_s[1], rho_s[2]
    want = grad.shape[0] > 0
    s1 = s2 = s3 = 0.0
    r1 = np.empty(T - 1)
    r2 = np.empty(T - 2)
    r3 = np.empty(T - 3)
    ga = np.empty(T - 2)
    gb = np.empty(T - 1)
    gc = np.empty(T)
    none = np.empty(0)
    for j in range(d):
        for t in range(T - 1):
            r1[t] = x[t + 1, j] - x[t, j]
            s1 += r1[t] * r1[t]
        for t in range(T - 2):
            r2[t] = r1[t + 1] - r1[t]
            s2 += r2[t] * r2[t]
        for t in range(T - 3):
            r3[t] = r2[t + 1] - r2[t]
            s3 += r3[t] * r3[t]
        if want:
            _adjoint_add(r3, 2.0 * rj, r2, 2.0 * ra, ga)
            _adjoint_add(ga, 1.0, r1, 2.0 * rv, gb)
            _adjoint_add(gb, 1.0, none, 0.0, gc)
            for t in range(T):
                grad[t, j] = gc[t]
    value = rv * s1 + ra * s2 + rj * s3
    for a in range(a_way.shape[0]):
        t = a_way[a]
        sa = 0.0
        for j in range(d):
            r = x[t, j] - a_tgt[a, j]
            sa += r * r
            if want:
                grad[t, j] += 2.0 * a_rho[a] * r
        value += a_rho[a] * sa
    return value


@njit(cache=True)
def cost(x, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt):
    """``f(x)`` of one trajectory ``x (T, d)`` (the light path of line searches: no derivatives)."""
    T, d = x.shape
    value = _joint_terms(x, rho_s, a_way, a_rho, a_tgt, np.empty((0, 0)))
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    scratch = np.empty((7, 3))
    row = np.empty(3)
    c = np.empty(d)
    s = np.empty(d)
    for t in range(T):
        for j in range(d):
            c[j], s[j] = math.cos(x[t, j]), math.sin(x[t, j])
        _last_row_trig(c, s, k, tail, rev, row, scratch[0])
        value += _orientation_value(row, orient)
    for m in range(p_way.shape[0]):
        _fk_frames(x[p_way[m]], k, u, w, tail, rev, pos, rot, axes, origins, scratch)
        for i in range(3):
            r = pos[i] - p_tgt[m, i]
            value += p_rho[m] * r * r
    return value


@njit(cache=True)
def _last_row_trig(c, s, k, tail, rev, row, scratch):
    """The last row of the end link's rotation (what roll and pitch need: one row through the
    chain, ``row_j = row_{j-1} k_j Rz(q_j)``), ``row (3,)`` written, from the joints' cosines and
    sines ``c``, ``s (d,)`` (a prismatic joint's are not read: the row does not see it);
    ``scratch (3,)``."""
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


@njit(cache=True)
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


@njit(cache=True)
def line_costs(x, delta, etas, lo, hi, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
               p_tgt, out, stop_below):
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
            _last_row_trig(cc, sc, k, tail, rev, row, scratch[0])
            f += _orientation_value(row, orient)
        f += _joint_terms(cand, rho_s, a_way, a_rho, a_tgt, np.empty((0, 0)))
        for m in range(p_way.shape[0]):
            _fk_frames(cand[p_way[m]], k, u, w, tail, rev, pos, rot, axes, origins, scratch)
            for i in range(3):
                r = pos[i] - p_tgt[m, i]
                f += p_rho[m] * r * r
        out[e] = f
        scored += 1
        if math.isfinite(f) and f < stop_below:
            break
    return scored


@njit(cache=True)
def _jacobian_columns(pos, rot, axes, origins, rev, dpos, ju):
    """The position's and the rotation's last row's derivatives in every joint, ``dpos``, ``ju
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


@njit(cache=True)
def _position_terms(t, pos, p_way, p_rho, p_tgt, value, g_pos):
    """The position terms at way-point ``t``: ``value`` plus their values, each added in turn;
    their gradient in the position ``g_pos (3,)`` written; returns (value, the curvature
    ``2 sum rho`` of the terms at ``t``). ``pos (3,)``; ``p_way (P,)``, ``p_rho (P,)``,
    ``p_tgt (P, 3)``."""
    g_pos[:] = 0.0
    curv = 0.0
    for m in range(p_way.shape[0]):
        if p_way[m] == t:
            for i in range(3):
                r = pos[i] - p_tgt[m, i]
                value += p_rho[m] * r * r
                g_pos[i] += 2.0 * p_rho[m] * r
            curv += 2.0 * p_rho[m]
    return value, curv


@njit(cache=True)
def _second_order(rot, axes, rev, dpos, ju, g_pos, g_row, h_row, rw, wj, hj):
    """The second-order kinematics contracted with the pose gradient at one way-point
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


@njit(cache=True)
def _pose_blocks(axes, rev, dpos, ju, wj, hj, gn_row, curv, want_gn, block, gn_block):
    """The pose terms' Hessian block ``block (d, d)`` at one way-point, ``h_ij = z_i . w_j``
    (revolute ``i``) ``+ curv J_x^T J_x + J_u^T H_row J_u``, and (``want_gn``) its Gauss-Newton
    part ``gn_block (d, d)`` (``curv J_x^T J_x + J_u^T GN_row J_u``), written. ``axes``,
    ``dpos``, ``ju``, ``wj``, ``hj (d, 3)`` (see :func:`_second_order`), ``gn_row (3, 3)``."""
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


@njit(cache=True)
def evaluate(x, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt,
             grad, blocks, gn_blocks, want_gn):
    """Cost of ``x (T, d)``; gradient ``grad (T, d)``, Hessian blocks ``blocks (T, d, d)`` and
    (``want_gn``) Gauss-Newton blocks ``gn_blocks (T, d, d)`` written (the Hessian is
    ``kron(Q, I_d) + blockdiag(blocks)``): the joint terms, then way-point by way-point the
    orientation and position terms and their blocks."""
    T, d = x.shape
    value = _joint_terms(x, rho_s, a_way, a_rho, a_tgt, grad)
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
    for t in range(T):
        _fk_frames(x[t], k, u, w, tail, rev, pos, rot, axes, origins, scratch)
        _jacobian_columns(pos, rot, axes, origins, rev, dpos, ju)
        value += _orientation(rot[2], orient, g_row, h_row, gn_row, want_gn)
        value, curv = _position_terms(t, pos, p_way, p_rho, p_tgt, value, g_pos)
        # gradient: J_x^T g_pos + J_u^T g_row
        for j in range(d):
            grad[t, j] += dpos[j, 0] * g_pos[0] + dpos[j, 1] * g_pos[1] + dpos[j, 2] * g_pos[2]
            grad[t, j] += ju[j, 0] * g_row[0] + ju[j, 1] * g_row[1] + ju[j, 2] * g_row[2]
        _second_order(rot, axes, rev, dpos, ju, g_pos, g_row, h_row, rw, wj, hj)
        _pose_blocks(axes, rev, dpos, ju, wj, hj, gn_row, curv, want_gn, blocks[t], gn_blocks[t])
    return value


@njit(cache=True)
def cross_jvp(x, k, u, w, tail, rev, a_way, a_rho, a_dy, p_way, p_rho, p_dy, out):
    """``C dp`` of one trajectory, ``out (T, d)`` written: a joint anchor whose target moves by
    ``a_dy (A, d)`` gives ``-2 rho dy`` at its way-point, a position term whose target moves by
    ``p_dy (P, 3)`` gives ``-2 rho J_x^T dy``."""
    T, d = x.shape
    out[:, :] = 0.0
    for a in range(a_way.shape[0]):
        for j in range(d):
            out[a_way[a], j] -= 2.0 * a_rho[a] * a_dy[a, j]
    pos = np.empty(3)
    rot = np.empty((3, 3))
    axes = np.empty((d, 3))
    origins = np.empty((d, 3))
    scratch = np.empty((7, 3))
    for m in range(p_way.shape[0]):
        t = p_way[m]
        _fk_frames(x[t], k, u, w, tail, rev, pos, rot, axes, origins, scratch)
        for j in range(d):
            z0, z1, z2 = axes[j, 0], axes[j, 1], axes[j, 2]
            if rev[j] > 0.5:
                e0, e1, e2 = pos[0] - origins[j, 0], pos[1] - origins[j, 1], pos[2] - origins[j, 2]
                c0, c1, c2 = z1 * e2 - z2 * e1, z2 * e0 - z0 * e2, z0 * e1 - z1 * e0
            else:
                c0, c1, c2 = z0, z1, z2
            out[t, j] -= 2.0 * p_rho[m] * (c0 * p_dy[m, 0] + c1 * p_dy[m, 1] + c2 * p_dy[m, 2])


# -- banded matrices ----------------------------------------------------------------------------
@njit(cache=True)
def band_matrix(band, blocks, free, lam, ab):
    """``kron(Q, I_d) + blockdiag(blocks) + lam I`` restricted to the ``free (n,)`` variables
    (fixed ones get an identity row and column), in lower band storage ``ab (n, W d)``."""
    T, d = blocks.shape[0], blocks.shape[1]
    W = band.shape[1]
    n = T * d
    ab[:, :] = 0.0
    for t in range(T):
        for a in range(d):
            col = t * d + a
            for b in range(a, d):  # the block's lower triangle: A[t d + b, t d + a]
                ab[col, b - a] = blocks[t, b, a]
            for L in range(1, W):  # Q[t + L, t] on the joint's own diagonal
                if t + L < T:
                    ab[col, L * d] = band[t + L, L]
            ab[col, 0] += band[t, 0]
    kw = W * d
    for j in range(n):
        if free[j]:
            for kk in range(1, kw):
                if j + kk < n and not free[j + kk]:
                    ab[j, kk] = 0.0
            ab[j, 0] += lam
        else:
            for kk in range(kw):
                ab[j, kk] = 0.0
            ab[j, 0] = 1.0


@njit(cache=True)
def band_cholesky(ab):
    """In place: the lower Cholesky factor of the band matrix ``ab (n, kd + 1)``. Returns False
    (and leaves ``ab`` partly factored) where the matrix is not positive definite."""
    n, kw = ab.shape
    for j in range(n):
        ajj = ab[j, 0]
        if not (ajj > 0.0) or not math.isfinite(ajj):
            return False
        ajj = math.sqrt(ajj)
        ab[j, 0] = ajj
        kn = min(kw - 1, n - 1 - j)
        inv = 1.0 / ajj
        for i in range(1, kn + 1):
            ab[j, i] *= inv
        col = ab[j]
        for kk in range(1, kn + 1):  # the trailing triangle: column j + kk, rows j + kk .. j + kn
            lk = col[kk]
            dst = ab[j + kk, 0:kn + 1 - kk]
            src = col[kk:kn + 1]
            for i in range(kn + 1 - kk):  # (0-based loops over views: vectorised)
                dst[i] -= src[i] * lk
    return True


@njit(cache=True)
def band_solve(l, r):
    """``L L^T x = r`` with a factor of :func:`band_cholesky`; ``r (n,)`` overwritten with x."""
    n, kw = l.shape
    for j in range(n):  # forward: L y = r
        yj = r[j] / l[j, 0]
        r[j] = yj
        kn = min(kw - 1, n - 1 - j)
        for i in range(1, kn + 1):
            r[j + i] -= l[j, i] * yj
    for j in range(n - 1, -1, -1):  # backward: L^T x = y
        s = r[j]
        kn = min(kw - 1, n - 1 - j)
        for i in range(1, kn + 1):
            s -= l[j, i] * r[j + i]
        r[j] = s / l[j, 0]


@njit(cache=True)
def band_matvec(band, blocks, x, out):
    """``(kron(Q, I_d) + blockdiag(blocks)) x`` for flat ``x (n,)``; ``out (n,)`` written."""
    T, d = blocks.shape[0], blocks.shape[1]
    W = band.shape[1]
    for t in range(T):
        for a in range(d):
            s = band[t, 0] * x[t * d + a]
            for L in range(1, W):
                if t - L >= 0:
                    s += band[t, L] * x[(t - L) * d + a]
                if t + L < T:
                    s += band[t + L, L] * x[(t + L) * d + a]
            for b in range(d):
                s += blocks[t, a, b] * x[t * d + b]
            out[t * d + a] = s


# -- factorisations with the damping ladder -------------------------------------------------------
@njit(cache=True)
def _positive_definite(a, work):
    """Whether the small symmetric ``a (d, d)`` has a Cholesky factor (``work (d, d)`` scratch)."""
    d = a.shape[0]
    for j in range(d):
        s = a[j, j]
        for m in range(j):
            s -= work[j, m] * work[j, m]
        if not (s > 0.0):
            return False
        r = math.sqrt(s)
        work[j, j] = r
        for i in range(j + 1, d):
            v = a[i, j]
            for m in range(j):
                v -= work[i, m] * work[j, m]
            work[i, j] = v / r
    return True


@njit(cache=True)
def _safe_damping(blocks, safety):
    """``safety`` x minus the least eigenvalue of the way-point blocks (0 if none is negative):
    with ``kron(Q, I_d)`` positive semi-definite, a damping that makes the matrix positive
    definite (``BlockBanded.damping_guess``). Blocks with a Cholesky factor have no
    negative eigenvalue: only the others are decomposed."""
    T, d = blocks.shape[0], blocks.shape[1]
    least = np.inf
    a = np.empty((d, d))
    work = np.empty((d, d))
    for t in range(T):
        for i in range(d):
            for j in range(d):
                v = blocks[t, i, j]
                a[i, j] = v if math.isfinite(v) else 0.0
        if _positive_definite(a, work):
            continue
        ev = np.linalg.eigvalsh(a)
        if ev[0] < least:
            least = ev[0]
    return safety * max(-least, 0.0) if math.isfinite(least) else 0.0


@njit(cache=True)
def factor(band, blocks, free, start, ladder, ab, lc):
    """Cholesky of ``H_FF + lambda I`` into ``ab (n, W d)``; returns (ok, lambda).

    ``ladder=False``: only ``lambda = start``. Else ``start`` first; where that fails, the
    torch engine's sequential ladder (``derivatives.damping.damped_retry``): ``max(safe * level, floor,
    retry_above_start x start)`` for each of the three levels, then ``base * growth^(i + 1)`` for
    ``tries`` more, ``safe`` from :func:`_safe_damping`, ``floor = damping_start * scale``,
    ``scale = max |diag H_FF| + scale_offset``. A total failure keeps ``lambda = start``, ok
    False. ``lc``: the ladder's constants (:data:`LADDER_CONSTANTS`)."""
    damping_start, growth, tries = lc[L_DAMPING_START], lc[L_DAMPING_GROWTH], int(lc[L_DAMPING_TRIES])
    band_matrix(band, blocks, free, start, ab)
    if band_cholesky(ab):
        return True, start
    if not ladder:
        return False, start
    band_matrix(band, blocks, free, 0.0, ab)
    scale = 0.0
    for j in range(ab.shape[0]):
        scale = max(scale, abs(ab[j, 0]))
    scale += lc[L_SCALE_OFFSET]
    safe = _safe_damping(blocks, lc[L_SAFETY])
    least = lc[L_RETRY_ABOVE_START] * start
    floor = damping_start * scale
    for level in lc[L_LADDER:L_LADDER + 3]:
        lam = max(safe * level, max(floor, least))
        band_matrix(band, blocks, free, lam, ab)
        if band_cholesky(ab):
            return True, lam
    base = max(max(safe, damping_start * scale), least)
    for i in range(tries):
        lam = base * growth ** (i + 1)
        band_matrix(band, blocks, free, lam, ab)
        if band_cholesky(ab):
            return True, lam
    return False, start


@njit(cache=True)
def _first_sets(g, l, u, guess_lo, guess_hi, has_guess, lo_s, hi_s):
    """The box QP's first active sets ``lo_s``, ``hi_s (n,)`` (written): the guess, or the
    variables at a bound with the gradient pushing outward."""
    for i in range(g.shape[0]):
        glo = guess_lo[i] if has_guess else (l[i] >= 0 and g[i] > 0)
        ghi = guess_hi[i] if has_guess else (u[i] <= 0 and g[i] < 0)
        lo_s[i] = glo and math.isfinite(l[i])
        hi_s[i] = ghi and math.isfinite(u[i]) and not glo


@njit(cache=True)
def _finish_qp(dd, g, l, u, c, lo_s, hi_s, fallback, d_out, at_lo, at_hi):
    """The step clipped into ``[l, u]``, ``d_out``, and the sets it ended with (written); where it
    does not descend (a cycling active set) and ``fallback``, a scaled projected gradient step."""
    n = g.shape[0]
    slope = 0.0
    for i in range(n):
        v = min(max(dd[i], l[i]), u[i])
        d_out[i] = v
        slope += g[i] * v
        at_lo[i] = lo_s[i]
        at_hi[i] = hi_s[i]
    if not (slope < 0) and fallback:
        for i in range(n):
            d_out[i] = min(max(-g[i] / c[i], l[i]), u[i])


@njit(cache=True)
def box_qp(band, blocks, g, l, u, guess_lo, guess_hi, has_guess, damping, ladder, rounds, tiny_eps, ab, lc,
           d_out, at_lo, at_hi):
    """``min_d g.d + 1/2 d.H d`` s.t. ``l <= d <= u`` for one problem, by the torch engine's
    primal-dual active set (``_newton.box_qp``): ``d_out``, ``at_lo``, ``at_hi (n,)`` written;
    returns (damping used, exact, rounds). ``damping``: the least damping (the ladder's start);
    ``ladder=False``: that damping only, and where it fails d = 0 and the damping is inf."""
    n = g.shape[0]
    T, d = blocks.shape[0], blocks.shape[1]
    c = np.empty(n)
    for t in range(T):
        for a in range(d):
            c[t * d + a] = max(abs(blocks[t, a, a] + band[t, 0]), 1e-12)
    lo_s = np.empty(n, dtype=np.bool_)
    hi_s = np.empty(n, dtype=np.bool_)
    new_lo = np.empty(n, dtype=np.bool_)
    new_hi = np.empty(n, dtype=np.bool_)
    free = np.empty(n, dtype=np.bool_)
    dfix = np.empty(n)
    rhs = np.empty(n)
    hd = np.empty(n)
    dd = np.empty(n)
    _first_sets(g, l, u, guess_lo, guess_hi, has_guess, lo_s, hi_s)
    used_damping = damping
    exact = False
    used = 0
    for r in range(rounds):
        anyfixed = False
        for i in range(n):
            free[i] = not (lo_s[i] or hi_s[i])
            anyfixed = anyfixed or not free[i]
            dfix[i] = l[i] if lo_s[i] else (u[i] if hi_s[i] else 0.0)
        ok, lam_f = factor(band, blocks, free, damping, ladder, ab, lc)
        if anyfixed:
            band_matvec(band, blocks, dfix, hd)
            for i in range(n):
                rhs[i] = (g[i] + hd[i]) if free[i] else 0.0
        else:
            for i in range(n):
                rhs[i] = g[i]
        if ok:
            band_solve(ab, rhs)
            for i in range(n):
                dd[i] = dfix[i] if not free[i] else -rhs[i]
        else:
            for i in range(n):
                dd[i] = dfix[i] if not free[i] else 0.0
        stable = True
        if anyfixed:
            band_matvec(band, blocks, dd, hd)
        for i in range(n):
            lam_i = (g[i] + hd[i]) if (anyfixed and not free[i]) else 0.0
            tiny = tiny_eps * (1.0 + c[i])
            new_lo[i] = (lam_i + c[i] * (l[i] - dd[i]) > tiny) and math.isfinite(l[i])
            new_hi[i] = (lam_i + c[i] * (u[i] - dd[i]) < -tiny) and math.isfinite(u[i]) and not new_lo[i]
            if new_lo[i] != lo_s[i] or new_hi[i] != hi_s[i]:
                stable = False
        failed = (not ladder) and (not ok)
        if failed:
            dd[:] = 0.0
            stable = False
            lam_f = np.inf
        used += 1
        used_damping = max(used_damping, lam_f)
        if stable or r == rounds - 1 or failed:
            exact = stable
            break
        lo_s[:] = new_lo
        hi_s[:] = new_hi
    _finish_qp(dd, g, l, u, c, lo_s, hi_s, math.isfinite(used_damping), d_out, at_lo, at_hi)
    return used_damping, exact, used


# -- the Newton solve -----------------------------------------------------------------------------
@njit(cache=True)
def _clip_step(x, alpha, s, lo, hi, out):
    """``out = clip(x + alpha s, lo, hi)`` (flat)."""
    for i in range(x.shape[0]):
        out[i] = min(max(x[i] + alpha * s[i], lo[i]), hi[i])


@njit(cache=True)
def _lower_median_abs_diag(band, blocks, scratch):
    T, d = blocks.shape[0], blocks.shape[1]
    for t in range(T):
        for a in range(d):
            scratch[t * d + a] = abs(blocks[t, a, a] + band[t, 0])
    s = np.sort(scratch)
    return s[(s.shape[0] - 1) // 2]


@njit(cache=True)
def _convergence(x, g, f, f_prev, lof, hif, band, blocks, tol, eps, consts):
    """The Newton kernel's convergence test at the flat iterate ``x (n,)`` inside ``lof``,
    ``hif (n,)`` with gradient ``g (n,)``, cost ``f`` (``f_prev`` the last iterate's) and Hessian
    blocks ``blocks (T, d, d)`` (``_newton._converged``): returns (status, the projected
    gradient's infinity norm, ``max |x|``, the median curvature, the round-off floor of the
    projected gradient); status NONFINITE, CONVERGED, or -1 where the solve goes on."""
    n = x.shape[0]
    pg = 0.0
    xmax = 0.0
    finite = math.isfinite(f)
    for i in range(n):
        pg = max(pg, abs(x[i] - min(max(x[i] - g[i], lof[i]), hif[i])))
        xmax = max(xmax, abs(x[i]))
        finite = finite and math.isfinite(g[i])
    curvature = _lower_median_abs_diag(band, blocks, np.empty(n))
    floor = eps * curvature * (1.0 + xmax)
    stalled = (f_prev - f) <= consts[C_STALLED_EPS] * eps * (1.0 + abs(f))
    if not finite:
        return NONFINITE, pg, xmax, curvature, floor
    if pg <= tol or (stalled and pg <= 10.0 * floor):
        return CONVERGED, pg, xmax, curvature, floor
    return -1, pg, xmax, curvature, floor


@njit(cache=True)
def _newton_step(band, blocks, gnb, g, x, lof, hif, lam, gn_on, has_guess, qp_rounds, eps, ab, lc, step, at_lo,
                 at_hi, consts):
    """The Newton step from the flat ``x (n,)`` inside ``lof``, ``hif (n,)``: the box QP of the
    model ``g (n,)``, ``kron(Q, I_d) + blockdiag(blocks (T, d, d))`` damped by at least ``lam``
    (the damping ladder on); with ``gn_on``, the undamped-at-``lam`` exact model first and, where
    it is not positive definite, the Gauss-Newton model's (``gnb (T, d, d)``, ladder on) instead.
    ``step`` and the active sets ``at_lo``, ``at_hi (n,)`` (the first guess where ``has_guess``)
    written; returns (damping used, Gauss-Newton taken, factorisations)."""
    n = x.shape[0]
    l = np.empty(n)
    uu = np.empty(n)
    for i in range(n):
        l[i] = lof[i] - x[i]
        uu[i] = hif[i] - x[i]
    took = False
    tiny_eps = consts[C_QP_TINY] * eps
    if not gn_on:
        lam_used, _, used = box_qp(band, blocks, g, l, uu, at_lo, at_hi, has_guess, lam, True, qp_rounds,
                                   tiny_eps, ab, lc, step, at_lo, at_hi)
    else:
        lam_used, _, used = box_qp(band, blocks, g, l, uu, at_lo, at_hi, has_guess, lam, False, qp_rounds,
                                   tiny_eps, ab, lc, step, at_lo, at_hi)
        if math.isinf(lam_used):  # not positive definite at the least damping: Gauss-Newton
            took = True
            s2 = np.empty(n)
            lo2 = np.zeros(n, dtype=np.bool_)
            hi2 = np.zeros(n, dtype=np.bool_)
            lam_used, _, used2 = box_qp(band, gnb, g, l, uu, at_lo, at_hi, True, 0.0, True, qp_rounds, tiny_eps,
                                        ab, lc, s2, lo2, hi2)
            step[:] = s2
            at_lo[:] = lo2
            at_hi[:] = hi2
            used += used2
    return lam_used, took, used


@njit(cache=True)
def _model(band, blocks, g, step):
    """The quadratic model along the flat ``step (n,)``: returns (slope ``g.step``, curvature
    ``step.H step``, ``max |step|``), ``g (n,)``, ``H = kron(Q, I_d) + blockdiag(blocks (T, d, d))``."""
    n = g.shape[0]
    hv = np.empty(n)
    slope = 0.0
    for i in range(n):
        slope += g[i] * step[i]
    band_matvec(band, blocks, step, hv)
    curv = 0.0
    length = 0.0
    for i in range(n):
        curv += step[i] * hv[i]
        length = max(length, abs(step[i]))
    return slope, curv, length


@njit(cache=True)
def _extrapolate(x, step, f1, lof, hif, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                 p_tgt, gn_eval, x1, g1, blocks1, gnb1, consts):
    """After a damped full step the model predicted well: the costs of the longer steps (2x, 4x
    and 8x: ``_newton.EXTRAPOLATE``, entries ``C_EXTRAPOLATE`` on of ``consts``) ``clip(x + alpha step)`` (flat, ``(n,)``); where the least is below ``f1`` (the full
    step's) it replaces ``x1 (n,)``, evaluated into ``g1 (n,)``, ``blocks1``, ``gnb1 (T, d, d)``.
    Returns the cost of ``x1``."""
    T, d = blocks1.shape[0], blocks1.shape[1]
    cand = np.empty(x.shape[0])
    best = np.empty(x.shape[0])
    fb = np.inf
    for j in range(3):
        alpha = consts[C_EXTRAPOLATE + j]
        _clip_step(x, alpha, step, lof, hif, cand)
        fc = cost(cand.reshape(T, d), k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt)
        if math.isfinite(fc) and fc < fb:
            fb = fc
            best[:] = cand
    if fb < f1:
        x1[:] = best
        f1 = evaluate(x1.reshape(T, d), k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                      p_tgt, g1.reshape(T, d), blocks1, gnb1, gn_eval)
    return f1


@njit(cache=True)
def _halvings(x, step, f, f1, slope, slack, armijo, halvings, lof, hif, k, u, w, tail, rev, rho_s, a_way, a_rho,
              a_tgt, orient, p_way, p_rho, p_tgt, gn_eval, x1, g1, blocks1, gnb1):
    """After a rejected full step: the steps ``alpha = 1/2, 1/4, ...`` (``halvings`` of them)
    along the flat ``step (n,)`` from ``x (n,)``, the largest that passes the Armijo test
    (``f + armijo alpha slope + slack``) taken into ``x1 (n,)``, evaluated into ``g1 (n,)``,
    ``blocks1``, ``gnb1 (T, d, d)``. Returns (one passed, the cost of ``x1``; ``f1`` if none)."""
    T, d = blocks1.shape[0], blocks1.shape[1]
    cand = np.empty(x.shape[0])
    for m in range(1, halvings + 1):
        alpha = 0.5 ** m
        _clip_step(x, alpha, step, lof, hif, cand)
        fc = cost(cand.reshape(T, d), k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt)
        if math.isfinite(fc) and fc <= f + armijo * alpha * slope + slack:
            x1[:] = cand
            f1 = evaluate(x1.reshape(T, d), k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                          p_tgt, g1.reshape(T, d), blocks1, gnb1, gn_eval)
            return True, f1
    return False, f1


@njit(cache=True)
def _line_search(x, step, f, slope, predicted, longer, armijo, halvings, eps, lof, hif, k, u, w, tail, rev, rho_s,
                 a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt, gn_eval, x1, g1, blocks1, gnb1, consts):
    """The Newton kernel's line search along ``clip(x + alpha step)`` (flat, ``(n,)``;
    ``_newton._line_search``): the full step evaluated (with the Gauss-Newton blocks where
    ``gn_eval``) into ``x1``, ``g1 (n,)``, ``blocks1``, ``gnb1 (T, d, d)``; accepted, it may give
    way to a longer one (:func:`_extrapolate`, where ``longer`` and the model ``predicted`` the
    decrease well); rejected, to the halvings. Returns (accepted, the full step accepted, the
    cost of ``x1``)."""
    T, d = blocks1.shape[0], blocks1.shape[1]
    slack = max(consts[C_SLACK_FLOOR], consts[C_SLACK_EPS] * eps) * (1.0 + abs(f))
    _clip_step(x, 1.0, step, lof, hif, x1)
    f1 = evaluate(x1.reshape(T, d), k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                  p_tgt, g1.reshape(T, d), blocks1, gnb1, gn_eval)
    ok = math.isfinite(f1) and f1 <= f + armijo * slope + slack
    full = ok
    if ok and longer and (f - f1) >= consts[C_EXTRAPOLATE_MODEL] * predicted:
        f1 = _extrapolate(x, step, f1, lof, hif, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way,
                          p_rho, p_tgt, gn_eval, x1, g1, blocks1, gnb1, consts)
    if not ok:
        ok, f1 = _halvings(x, step, f, f1, slope, slack, armijo, halvings, lof, hif, k, u, w, tail, rev, rho_s,
                           a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt, gn_eval, x1, g1, blocks1, gnb1)
    return ok, full, f1


@njit(cache=True)
def _next_damping(lam_used, ok, full, ratio, curvature, consts):
    """The next step's least damping (Levenberg-Marquardt control, ``_newton._next_damping``)
    after a step damped by ``lam_used``: relaxed after a full step the model predicted well
    (``ratio``: actual / predicted decrease), raised after a poor or shortened one, zero below
    a floor; scales relative to ``1 + curvature``. ``consts``: see :data:`NEWTON_CONSTANTS`."""
    scale = 1.0 + curvature
    grown = consts[C_GROW] * lam_used  # the damping grown by its factor
    grow = min(max(grown, consts[C_POOR_FLOOR] * scale), consts[C_CAP] * scale)
    shorter = 0.0 if lam_used == 0 else min(max(grown, consts[C_SHORT_FLOOR] * scale), consts[C_CAP] * scale)
    if full and ratio > consts[C_GOOD_MODEL]:
        lam = lam_used / consts[C_RELAX]
    elif full and ratio > consts[C_FAIR_MODEL]:
        lam = consts[C_HALVE] * lam_used
    elif ok and not full:
        lam = shorter
    else:
        lam = grow
    if lam < consts[C_ZERO_BELOW] * scale:
        lam = 0.0
    return lam


@njit(cache=True)
def _retry(lam_used, length, xmax, curvature, consts):
    """After a rejected step damped by ``lam_used`` (its length ``max |step|``; ``xmax = max |x|``):
    returns (whether it is retried: not negligible and the damping not exhausted, the retry's
    damping). Scales relative to ``1 + curvature``; ``consts``: see :data:`NEWTON_CONSTANTS`."""
    scale = 1.0 + curvature
    negligible = length <= consts[C_NEGLIGIBLE] * (1.0 + xmax)
    retry = (not negligible) and lam_used < consts[C_MAX_DAMPING] * scale
    return retry, max(consts[C_RETRY_GROWTH] * lam_used, consts[C_RETRY_FLOOR] * scale)


@njit(cache=True)
def newton_one(x0, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_tgt, orient, p_way,
               p_rho, p_tgt, gn_allowed, tol, max_iters, eps, consts, lc, x_out, g_out):
    """The torch engine's Newton solve (``_newton.newton``) for one problem from ``x0 (T, d)``
    inside ``lo``, ``hi (T, d)``: ``x_out``, ``g_out (T, d)`` written; returns (cost, iterations,
    status, damped, factorisations). ``consts``: the torch engine's constants
    (:data:`NEWTON_CONSTANTS`), ``lc`` the damping ladder's (:data:`LADDER_CONSTANTS`)."""
    T, d = x0.shape
    n = T * d
    armijo, halvings, qp_rounds = consts[C_ARMIJO], int(consts[C_HALVINGS]), int(consts[C_QP_ROUNDS])
    ab = np.empty((n, band.shape[1] * d))
    x = x0.copy().reshape(n)
    lof, hif = lo.reshape(n), hi.reshape(n)
    g = np.empty(n)
    blocks = np.empty((T, d, d))
    gnb = np.empty((T, d, d))
    x1 = np.empty(n)
    g1 = np.empty(n)
    blocks1 = np.empty((T, d, d))
    gnb1 = np.empty((T, d, d))
    step = np.empty(n)
    at_lo = np.zeros(n, dtype=np.bool_)
    at_hi = np.zeros(n, dtype=np.bool_)
    f = evaluate(x.reshape(T, d), k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                 p_tgt, g.reshape(T, d), blocks, gnb, gn_allowed)
    f_prev = np.inf
    has_guess = False
    lam = 0.0
    gn_on = gn_allowed
    status = MAX_ITERS
    iterations = 0
    damped = False
    rounds = 0
    for it in range(max_iters + 1):
        code, pg, xmax, curvature, floor = _convergence(x, g, f, f_prev, lof, hif, band, blocks, tol, eps, consts)
        if code >= 0:
            status = code
            break
        if it == max_iters:
            break
        lam_used, took, used = _newton_step(band, blocks, gnb, g, x, lof, hif, lam, gn_on, has_guess, qp_rounds,
                                            eps, ab, lc, step, at_lo, at_hi, consts)
        has_guess = True
        damped = damped or took or lam_used > 0
        rounds += used
        slope, curv, length = _model(band, gnb if took else blocks, g, step)
        predicted = -(slope + 0.5 * curv)
        longer = lam_used > 0 and (curv <= 0 or -slope >= consts[C_LONGER_STEP] * curv)
        ok, full, f1 = _line_search(x, step, f, slope, predicted, longer, armijo, halvings, eps, lof, hif, k, u, w,
                                    tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt, gn_on, x1,
                                    g1, blocks1, gnb1, consts)
        ratio = (f - f1) / max(predicted, consts[C_RATIO_GUARD]) if ok else 0.0
        if took and ((full and not (ok and ratio >= consts[C_GN_KEEP])) or not ok):  # Gauss-Newton over-predicted: off
            gn_on = False
        lam = _next_damping(lam_used, ok, full, ratio, curvature, consts)
        if ok:
            iterations += 1
            f_prev, f = f, f1
            x[:] = x1
            g[:] = g1
            blocks[:, :, :] = blocks1
            gnb[:, :, :] = gnb1
            continue
        retry, lam = _retry(lam_used, length, xmax, curvature, consts)
        if not retry:
            status = CONVERGED if pg <= 10.0 * floor else LINE_SEARCH_FAILED
            break
    x_out[:, :] = x.reshape(T, d)
    g_out[:, :] = g.reshape(T, d)
    return f, iterations, status, damped, rounds


@njit(cache=True)
def _newton_row(i, x0, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt,
                gn_allowed, tol, max_iters, eps, consts, lc, active_tol, x, g, f, iters, status, rounds, damped, pg,
                active):
    """Problem ``i`` of :func:`newton_batch`, its outputs written in row ``i``."""
    T, d = x0.shape[1], x0.shape[2]
    f[i], iters[i], status[i], damped[i], rounds[i] = newton_one(
        x0[i], lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_tgt[i], orient, p_way, p_rho,
        p_tgt[i], gn_allowed, tol, max_iters, eps, consts, lc, x[i], g[i])
    pg[i] = 0.0
    for t in range(T):
        for j in range(d):
            xv, gv = x[i, t, j], g[i, t, j]
            pg[i] = max(pg[i], abs(xv - min(max(xv - gv, lo[t, j]), hi[t, j])))
            active[i, t, j] = (xv <= lo[t, j] + active_tol and gv > 0) or (xv >= hi[t, j] - active_tol and gv < 0)


@njit(cache=True, nogil=True)
def newton_batch(x0, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                 p_tgt, gn_allowed, tol, max_iters, eps, consts, lc, active_tol, x, g, f, iters, status, rounds,
                 damped, pg, active):
    """:func:`newton_one` for every problem of ``x0 (B, T, d)`` (targets ``a_tgt (B, A, d)``,
    ``p_tgt (B, P, 3)``), one after another, into the outputs (without the GIL: the engine runs
    slices of a batch on several threads): x, gradient ``(B, T, d)``, cost
    ``(B,)``, iterations, status, factorisations ``(B,)`` int64, damped ``(B,)`` bool, the
    projected gradient's infinity norm ``(B,)`` and the active set ``(B, T, d)`` bool (within
    ``active_tol`` of a bound with the gradient pushing outward: ``derivatives.active_set``)."""
    for i in range(x0.shape[0]):
        _newton_row(i, x0, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                    p_tgt, gn_allowed, tol, max_iters, eps, consts, lc, active_tol, x, g, f, iters, status, rounds,
                    damped, pg, active)


# -- Algorithm 1 ----------------------------------------------------------------------------------
@njit(cache=True)
def band_lu_solve(band, blocks, free, r):
    """``A x = r`` by banded LU with partial pivoting and no damping (LAPACK's ``gbsv``; an
    indefinite matrix is fine), ``A`` the free-restricted ``kron(Q, I_d) + blockdiag(blocks)``:
    ``r (n,)`` overwritten with x; returns False where a pivot is exactly zero (singular)."""
    T, d = blocks.shape[0], blocks.shape[1]
    W = band.shape[1]
    n = T * d
    kl = W * d - 1
    width = 3 * kl + 1
    lower = np.empty((n, kl + 1))
    band_matrix(band, blocks, free, 0.0, lower)
    # row-wise band storage: a[i, c] = A[i, i - kl + c], c in [0, 3 kl] (room for the fill-in)
    a = np.zeros((n, width))
    for j in range(n):
        for kk in range(kl + 1):
            i = j + kk
            if i < n:
                a[i, j - i + kl] = lower[j, kk]  # A[i, j], below the diagonal
                a[j, i - j + kl] = lower[j, kk]  # A[j, i], its mirror
    for k in range(n):
        last = min(n - 1, k + kl)
        p = k
        big = abs(a[k, kl])
        for i in range(k + 1, last + 1):
            v = abs(a[i, k - i + kl])
            if v > big:
                big, p = v, i
        if big == 0.0:
            return False
        span = min(n - 1, k + 2 * kl) - k  # columns k + 1 .. k + span of the pivot row
        rk = a[k]
        if p != k:
            rp = a[p]
            for j in range(span + 1):  # columns k .. k + span
                t = rk[j + kl]
                rk[j + kl] = rp[j + k - p + kl]
                rp[j + k - p + kl] = t
            t = r[k]
            r[k] = r[p]
            r[p] = t
        piv = rk[kl]
        src = rk[kl + 1:kl + span + 1]  # the pivot row's columns k + 1 .. k + span
        for i in range(k + 1, last + 1):
            off = k - i + kl  # row i's offset of column k
            l = a[i, off] / piv
            if l != 0.0:
                dst = a[i, off + 1:off + span + 1]
                for j in range(span):  # (0-based loops over views: no negative-index checks, vectorised)
                    dst[j] -= l * src[j]
                r[i] -= l * r[k]
    for k in range(n - 1, -1, -1):
        s = r[k]
        rk = a[k]
        for j in range(1, min(n - 1, k + 2 * kl) - k + 1):
            s -= rk[kl + j] * r[k + j]
        r[k] = s / rk[kl]
    for i in range(n):
        if not math.isfinite(r[i]):
            return False
    return True


@njit(cache=True)
def _achieved(x, k, u, w, tail, rev, parts, out, pos, rot, axes, origins, scratch):
    """The parameter ``x (T, d)`` achieves (``TrajectoryProblem.kernel_achieved``), ``out (m,)``."""
    d = x.shape[1]
    c = 0
    for r in range(parts.shape[0]):
        t = parts[r, 1]
        if parts[r, 0] == 0:
            for j in range(d):
                out[c] = x[t, j]
                c += 1
        else:
            _fk_frames(x[t], k, u, w, tail, rev, pos, rot, axes, origins, scratch)
            for i in range(3):
                out[c] = pos[i]
                c += 1


@njit(cache=True)
def _targets(base, mp, p, out):
    """``out = base + mp p``: ``base (R, width)``, ``mp (R, width, m)``, ``p (m,)``."""
    for r in range(base.shape[0]):
        for i in range(base.shape[1]):
            s = base[r, i]
            for j in range(p.shape[0]):
                s += mp[r, i, j] * p[j]
            out[r, i] = s


@njit(cache=True)
def _reached(p, p_target, tol):
    """Algorithm 1's stop test: whether every entry of ``p (m,)`` is within ``tol`` of
    ``p_target (m,)``."""
    for j in range(p.shape[0]):
        if abs(p_target[j] - p[j]) > tol:
            return False
    return True


@njit(cache=True)
def _adapt_system(x, p, p_target, k, u, w, tail, rev, rho_s, a_way, a_rho, a_base, a_map, orient, p_way, p_rho,
                  p_base, p_map, grad, blocks, rhs):
    """Algorithm 1's linear system ``H(x, p) delta = -C(x, p) (p_target - p)`` at ``x (T, d)``,
    ``p (m,)``: the gradient ``grad (T, d)`` and the Hessian blocks ``blocks (T, d, d)`` of the
    problem at ``p`` (targets ``base + map p``: ``a_base (A, d)``, ``a_map (A, d, m)``,
    ``p_base (P, 3)``, ``p_map (P, 3, m)``), and ``rhs = C dp (T, d)`` (:func:`cross_jvp`), written."""
    T, d = x.shape
    m = p.shape[0]
    a_t = np.empty((a_base.shape[0], d))
    p_t = np.empty((p_base.shape[0], 3))
    _targets(a_base, a_map, p, a_t)
    _targets(p_base, p_map, p, p_t)
    evaluate(x, k, u, w, tail, rev, rho_s, a_way, a_rho, a_t, orient, p_way, p_rho, p_t, grad, blocks,
             np.empty((T, d, d)), False)
    dp = np.empty(m)
    for j in range(m):
        dp[j] = p_target[j] - p[j]
    a_dy = np.empty((a_base.shape[0], d))
    p_dy = np.empty((p_base.shape[0], 3))
    _targets(np.zeros((a_base.shape[0], d)), a_map, dp, a_dy)
    _targets(np.zeros((p_base.shape[0], 3)), p_map, dp, p_dy)
    cross_jvp(x, k, u, w, tail, rev, a_way, a_rho, a_dy, p_way, p_rho, p_dy, rhs)


@njit(cache=True)
def _adapt_direction(x, grad, lo, hi, band, blocks, ignore_bounds, lu, lc, rhs):
    """Algorithm 1's direction from its system (:func:`_adapt_system`): ``rhs (T, d)``
    overwritten with ``delta = -H_FF^{-1} rhs_F`` (zero on the held variables: none with
    ``ignore_bounds``, else those at a bound of ``lo``, ``hi (T, d)`` with the gradient ``grad
    (T, d)`` pushing outward), ``H = kron(Q, I_d) + blockdiag(blocks (T, d, d))``; ``lu``: the
    undamped solve (Cholesky, else LU with pivoting), else the damped Cholesky (ladder ``lc``).
    Returns (stop code: 4 singular, 3 nonfinite, -1 none; damped)."""
    T, d = x.shape
    n = T * d
    free = np.ones(n, dtype=np.bool_)
    ab = np.empty((n, band.shape[1] * d))
    r = rhs.reshape(n)
    xf = x.reshape(n)
    gf = grad.reshape(n)
    for i in range(n):
        if ignore_bounds:
            free[i] = True
        else:
            at = (xf[i] <= lo.reshape(n)[i] + 1e-9 and gf[i] > 0) or (xf[i] >= hi.reshape(n)[i] - 1e-9 and gf[i] < 0)
            free[i] = not at
            if at:
                r[i] = 0.0
    ok = True
    damped = False
    if lu:
        band_matrix(band, blocks, free, 0.0, ab)
        if band_cholesky(ab):
            band_solve(ab, r)
        else:
            ok = band_lu_solve(band, blocks, free, r)
    else:
        ok, lam = factor(band, blocks, free, 0.0, True, ab, lc)
        if ok:
            band_solve(ab, r)
            damped = lam > 0
    if not ok:
        return 4, damped
    finite = True
    for i in range(n):
        r[i] = -r[i] if free[i] else 0.0
        finite = finite and math.isfinite(r[i])
    if not finite:  # (the undamped solve reports a non-finite solution as singular)
        return (4 if lu else 3), damped
    return -1, damped


@njit(cache=True)
def _adapt_line_search(x, delta, f, etas, lo, hi, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tb, orient, p_way,
                       p_rho, p_tb, min_cost, best):
    """Algorithm 1's line search over the ``etas (K,)`` (in order) along ``delta (T, d)`` from
    ``x (T, d)``, every candidate ``clip(x + eta delta)`` scored on the perturbed problem (the
    targets ``a_tb (A, d)``, ``p_tb (P, 3)``): with ``min_cost`` the least-cost candidate, else
    the first that lowers the cost ``f``; ``best (T, d)`` written where it has a finite cost.
    Returns (its cost, inf for none; its eta; the candidates scored)."""
    T, d = x.shape
    fcs = np.empty(etas.shape[0])
    n_sc = line_costs(x, delta, etas, lo, hi, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tb, orient, p_way,
                      p_rho, p_tb, fcs, -np.inf if min_cost else f)
    fb = np.inf
    eb = np.nan
    for e in range(n_sc):
        fc = fcs[e]
        if min_cost:
            if math.isfinite(fc) and fc < fb:
                fb, eb = fc, etas[e]
        elif math.isfinite(fc) and fc < f:
            fb, eb = fc, etas[e]
    if math.isfinite(fb):
        for t in range(T):
            for j in range(d):
                best[t, j] = min(max(x[t, j] + eb * delta[t, j], lo[t, j]), hi[t, j])
    return fb, eb, n_sc


@njit(cache=True)
def _roll_forward(x, best, k, u, w, tail, rev, parts, p):
    """Algorithm 1's step taken: ``x (T, d)`` set to ``best (T, d)``, ``p (m,)`` to the parameter
    it achieves (:func:`_achieved`, ``parts (R, 2)``)."""
    d = x.shape[1]
    x[:, :] = best
    _achieved(x, k, u, w, tail, rev, parts, p, np.empty(3), np.empty((3, 3)), np.empty((d, 3)), np.empty((d, 3)),
              np.empty((7, 3)))


@njit(cache=True)
def adapt_one(x0, p0, p_target, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_base, a_map, orient,
              p_way, p_rho, p_base, p_map, parts, etas, max_iters, tol, min_cost, ignore_bounds, lu, lc,
              eta_hist, cost_hist, x_out, p_out):
    """Algorithm 1 (``adapt``) for one problem from the prior ``x0 (T, d)`` (inside the box)
    achieving ``p0 (m,)``, towards ``p_target (m,)``: ``eta_hist (max_iters,)``,
    ``cost_hist (max_iters + 1,)`` (NaN-filled by the caller), ``x_out (T, d)``, ``p_out (m,)``
    written; returns (cost, iterations, stop code, damped, candidates scored). Stop codes: the
    order of ``modes.STOP_REASONS`` (0 no_decrease, 1 reached, 2 max_iters, 3 nonfinite,
    4 singular). ``min_cost``: the least-cost candidate (else the largest eta that lowers the
    cost); ``ignore_bounds``: the full Hessian (else the active variables held); ``lu``: the
    undamped solve by Cholesky, else LU with pivoting (else the damped Cholesky, ladder ``lc``).
    Each iteration: the stop test, the system, the direction, the line search, the roll forward."""
    T, d = x0.shape
    x = x0.copy()
    p = p0.copy()
    a_tb = np.empty((a_base.shape[0], d))
    p_tb = np.empty((p_base.shape[0], 3))
    _targets(a_base, a_map, p_target, a_tb)
    _targets(p_base, p_map, p_target, p_tb)
    grad = np.empty((T, d))
    blocks = np.empty((T, d, d))
    rhs = np.empty((T, d))
    best = np.empty((T, d))
    f = cost(x, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tb, orient, p_way, p_rho, p_tb)
    cost_hist[0] = f
    damped = False
    scored = 0
    iters = 0
    code = 2
    if not math.isfinite(f):
        code = 3
    else:
        for it in range(max_iters + 1):
            if _reached(p, p_target, tol):
                code = 1
                break
            if it == max_iters:
                break
            _adapt_system(x, p, p_target, k, u, w, tail, rev, rho_s, a_way, a_rho, a_base, a_map, orient, p_way,
                          p_rho, p_base, p_map, grad, blocks, rhs)
            stop, damped_now = _adapt_direction(x, grad, lo, hi, band, blocks, ignore_bounds, lu, lc, rhs)
            damped = damped or damped_now
            if stop >= 0:
                code = stop
                break
            fb, eb, n_sc = _adapt_line_search(x, rhs, f, etas, lo, hi, k, u, w, tail, rev, rho_s, a_way, a_rho,
                                              a_tb, orient, p_way, p_rho, p_tb, min_cost, best)
            scored += n_sc
            if not (math.isfinite(fb) and fb < f):
                code = 0
                break
            _roll_forward(x, best, k, u, w, tail, rev, parts, p)
            f = fb
            eta_hist[it] = eb
            cost_hist[it + 1] = f
            iters += 1
    x_out[:, :] = x
    p_out[:] = p
    return f, iters, code, damped, scored


@njit(cache=True)
def _adapt_row(i, x0, p0, p_target, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_base, a_map, orient,
               p_way, p_rho, p_base, p_map, parts, etas, max_iters, tol, min_cost, ignore_bounds, lu, lc, x, p, f,
               iters, codes, damped, eta_hist, cost_hist, scored):
    """Problem ``i`` of :func:`adapt_batch`, its outputs written in row ``i``."""
    f[i], iters[i], codes[i], damped[i], scored[i] = adapt_one(
        x0[i], p0[i], p_target[i], lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_base[i], a_map,
        orient, p_way, p_rho, p_base[i], p_map, parts, etas, max_iters, tol, min_cost, ignore_bounds, lu, lc,
        eta_hist[i], cost_hist[i], x[i], p[i])


@njit(cache=True, nogil=True)
def adapt_batch(x0, p0, p_target, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_base, a_map, orient,
                p_way, p_rho, p_base, p_map, parts, etas, max_iters, tol, min_cost, ignore_bounds, lu, lc, x, p, f,
                iters, codes, damped, eta_hist, cost_hist, scored):
    """:func:`adapt_one` for every problem of ``x0 (B, T, d)``, one after another (without the
    GIL, as :func:`newton_batch`); the etas in the
    order to try them (largest first for the largest-eta rule). Writes x ``(B, T, d)``, the last
    rolled-forward p ``(B, m)`` (the prior's p where no step was taken), cost, iterations, stop
    codes, damped, the eta and cost histories (NaN-filled by the caller) and the candidates
    scored ``(B,)``."""
    for i in range(x0.shape[0]):
        _adapt_row(i, x0, p0, p_target, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_base, a_map, orient,
                   p_way, p_rho, p_base, p_map, parts, etas, max_iters, tol, min_cost, ignore_bounds, lu, lc, x, p, f,
                   iters, codes, damped, eta_hist, cost_hist, scored)


@njit(cache=True)
def evaluate_repeat(reps, x, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt):
    """:func:`evaluate` ``reps`` times at ``x (T, d)`` (for timing the evaluation alone, without
    the call overhead of Python); returns the sum of the costs."""
    T, d = x.shape
    grad = np.empty((T, d))
    blocks = np.empty((T, d, d))
    gnb = np.empty((T, d, d))
    s = 0.0
    for _ in range(reps):
        s += evaluate(x, k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho, p_tgt, grad, blocks,
                      gnb, False)
    return s


# -- implicit differentiation -----------------------------------------------------------------------
@njit(cache=True, nogil=True)
def hessian_solve_batch(x0, lo, hi, k, u, w, tail, rev, band, rho_s, a_way, a_rho, a_tgt, orient, p_way, p_rho,
                        p_tgt, ignore_bounds, active_tol, lc, rhs, damping, ok):
    """``H_FF^{-1} rhs_F`` (zero on the active variables) at every solution ``x0 (B, T, d)``:
    ``rhs (B, n, K)`` overwritten with the solutions; ``damping``, ``ok (B,)`` written (the
    damping ladder of :func:`factor` where ``H_FF`` is not positive definite; a total failure
    gives zeros and ok False). The free variables: all with ``ignore_bounds``, else those not
    within ``active_tol`` of a bound with the gradient pushing outward
    (``implicit.free_mask``)."""
    b, T, d = x0.shape
    n = T * d
    W = band.shape[1]
    grad = np.empty((T, d))
    blocks = np.empty((T, d, d))
    gnb = np.empty((T, d, d))
    free = np.ones(n, dtype=np.bool_)
    ab = np.empty((n, W * d))
    col = np.empty(n)
    for i in range(b):
        evaluate(x0[i], k, u, w, tail, rev, rho_s, a_way, a_rho, a_tgt[i], orient, p_way, p_rho, p_tgt[i], grad,
                 blocks, gnb, False)
        xf = x0[i].reshape(n)
        gf = grad.reshape(n)
        lf, hf = lo.reshape(n), hi.reshape(n)
        for m in range(n):
            at = (xf[m] <= lf[m] + active_tol and gf[m] > 0) or (xf[m] >= hf[m] - active_tol and gf[m] < 0)
            free[m] = ignore_bounds or not at
        ok[i], damping[i] = factor(band, blocks, free, 0.0, True, ab, lc)
        for c in range(rhs.shape[2]):
            for m in range(n):
                col[m] = rhs[i, m, c] if free[m] else 0.0
            if ok[i]:
                band_solve(ab, col)
            for m in range(n):
                rhs[i, m, c] = col[m] if (free[m] and ok[i]) else 0.0
