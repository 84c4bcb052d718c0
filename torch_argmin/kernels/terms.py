"""The compiled form of each term kind of :mod:`torch_argmin.trajectory.terms`: its value, gradient
and Hessian block at one knot (or, for the joint terms, along the whole trajectory). The formulas
are those of the kinds' own modules; :mod:`.evaluate` sums them over a :class:`~.layout.Table`."""
from __future__ import annotations

import math

import numpy as np
from ._cache import kernel  # (first: numba's cache keyed on all the kernels' sources)

from . import kinematics as kin


# -- Smoothness and JointTarget -----------------------------------------------------------------
@kernel
def _adjoint_add(r, scale, extra, extra_scale, out):
    """``out = D_1^T (scale r) + extra_scale extra`` along time for one joint: ``r (L,)`` ->
    ``out (L + 1,)`` (``D_1^T r [t] = r[t - 1] - r[t]``, zero outside), ``extra (L + 1,)``."""
    L = r.shape[0]
    for t in range(L + 1):
        a = scale * r[t - 1] if t >= 1 else 0.0
        b = scale * r[t] if t < L else 0.0
        out[t] = (a - b) + extra_scale * extra[t] if extra.shape[0] else a - b


@kernel
def joint_terms(x, table, a_tgt, grad):
    """Smoothness plus joint targets at ``x (T, d)`` (targets ``a_tgt (A, d)``): value; gradient
    ``(T, d)`` written (or skipped where ``grad`` has no rows). The gradient as
    ``Smoothness.value_and_gradient`` nests it: ``D^T (D^T (D^T (2 rho_j r3) + 2 rho_a r2) + 2
    rho_v r1)``, whose round-off is that of the torch engine (near an optimum the terms cancel)."""
    T, d = x.shape
    rho_s, a_way, a_rho = table.rho_s, table.a_way, table.a_rho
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


# -- Orientation (the paper's roll/pitch form) ------------------------------------------------------
@kernel
def _roll_error(roll, target, wrap):
    e = roll - target
    if wrap:
        two_pi = 2.0 * math.pi
        v = e + math.pi
        return v - two_pi * math.floor(v / two_pi) - math.pi
    return e


@kernel
def orientation(row, orient, grad, hess, gn, want_gn):
    """Value of the roll/pitch term at one knot from the rotation's last row ``(3,)``; its
    gradient ``(3,)``, Hessian ``(3, 3)`` and (``want_gn``) Gauss-Newton part in the row (written).
    The formulas of ``Orientation.derivatives``."""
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


@kernel
def orientation_value(row, orient):
    """The roll/pitch term at one knot (what ``Orientation.per_waypoint_row`` computes)."""
    rho, roll_d, pitch_d, wrap = orient[0], orient[1], orient[2], orient[3] > 0.5
    a, b, c = row[0], row[1], row[2]
    c2 = b * b + c * c
    ok = c2 > 0
    pitch = -math.atan2(a, math.sqrt(c2) if ok else 0.0)
    roll = math.atan2(b, c) if ok else 0.0
    er = _roll_error(roll, roll_d, wrap)
    ep = pitch - pitch_d
    return rho * (er * er + ep * ep)


# -- PositionTarget ------------------------------------------------------------------------------
@kernel
def position_terms(t, pos, table, p_tgt, value, g_pos):
    """The position targets at knot ``t`` (targets ``p_tgt (P, 3)``): ``value`` plus their values,
    each added in turn; their gradient in the position ``g_pos (3,)`` written; returns (value, the
    curvature ``2 sum rho`` of the terms at ``t``). ``pos (3,)``."""
    p_way, p_rho = table.p_way, table.p_rho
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


# -- SphereObstacles -------------------------------------------------------------------------------
OVERLAP_SMOOTHING = 1e-18  # |c - o| = sqrt(|c - o|^2 + this): smooth where centres coincide (1e-9 m)


@kernel
def link_point(s, table, pos, origins, c):
    """The centre ``c (3,)`` of link sphere ``s`` (written) from the joint origins ``(d, 3)`` and the
    end position ``pos (3,)``: ``o_i + f (o_{i+1} - o_i)``; returns ``i``, the last joint moving it."""
    i = table.s_seg[s]
    f = table.s_frac[s]
    d = origins.shape[0]
    for a in range(3):
        a0 = origins[i, a]
        b0 = origins[i + 1, a] if i + 1 < d else pos[a]
        c[a] = a0 + f * (b0 - a0)
    return i


@kernel
def _hinge(c, o, reach):
    """``(h, n, c - o)``: the hinge's depth ``reach - n`` and the distance ``n = |c - o|`` between a
    link sphere's centre ``c (3,)`` and an obstacle's ``o (3,)``."""
    e0, e1, e2 = c[0] - o[0], c[1] - o[1], c[2] - o[2]
    n = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + OVERLAP_SMOOTHING)
    return reach - n, n, e0, e1, e2


@kernel
def obstacle_pair(c, o, rho, reach, g, hc, gnc):
    """One link sphere centred at ``c (3,)`` and one obstacle at ``o (3,)``: the squared hinge
    ``rho max(0, reach - |c - o|)^2``; where it acts, its gradient ``g (3,)``, Hessian ``hc (3, 3)``
    and Gauss-Newton part ``gnc (3, 3)`` in ``c`` written (``-2 rho h u``, ``2 rho ((1 + h / n) u
    u^T - (h / n) I)``, ``2 rho u u^T``; ``u`` the unit vector from the obstacle, ``n`` the
    distance, ``h = reach - n``). Returns (value, acting)."""
    h, n, e0, e1, e2 = _hinge(c, o, reach)
    if not (h > 0.0):
        return 0.0, False
    u0, u1, u2 = e0 / n, e1 / n, e2 / n
    two = 2.0 * rho
    g[0], g[1], g[2] = -two * h * u0, -two * h * u1, -two * h * u2
    r = h / n
    uu = (u0, u1, u2)
    for a in range(3):
        for b in range(3):
            gnc[a, b] = two * uu[a] * uu[b]
            hc[a, b] = gnc[a, b] * (1.0 + r) - (two * r if a == b else 0.0)
    return rho * h * h, True


@kernel
def obstacles_value(table, o_ctr, pos, origins, c):
    """The obstacle terms at one knot from its joint origins and end position (``c (3,)`` scratch)."""
    value = 0.0
    for kk in range(table.o_first.shape[0]):
        for s in range(table.o_first[kk], table.o_last[kk]):
            link_point(s, table, pos, origins, c)
            h = _hinge(c, o_ctr[kk], table.o_reach[kk])[0]
            if h > 0.0:
                value += table.o_rho[kk] * h * h
    return value


@kernel
def obstacles_at_knot(table, o_ctr, pos, axes, origins, rev, grad_t, block, gn_block, want_gn, c, g, hc, gnc, jac):
    """The obstacle terms at one knot: value returned; their gradient added to ``grad_t (d,)``,
    their Hessian to ``block (d, d)`` and (``want_gn``) Gauss-Newton part to ``gn_block (d, d)``.
    Only the acting pairs (within reach) have derivatives."""
    value = 0.0
    d = axes.shape[0]
    for kk in range(table.o_first.shape[0]):
        for s in range(table.o_first[kk], table.o_last[kk]):
            last = link_point(s, table, pos, origins, c)
            v, acting = obstacle_pair(c, o_ctr[kk], table.o_rho[kk], table.o_reach[kk], g, hc, gnc)
            value += v
            if not acting:
                continue
            kin.point_columns(c, last, axes, origins, rev, jac)
            for j in range(d):
                grad_t[j] += jac[j, 0] * g[0] + jac[j, 1] * g[1] + jac[j, 2] * g[2]
            kin.point_blocks(axes, rev, jac, last, g, hc, gnc, want_gn, block, gn_block)
    return value


@kernel
def obstacles_cross(table, o_ctr, o_dy, pos, axes, origins, rev, out_t, c, g, hc, gnc, jac):
    """``C dp`` of the obstacle terms at one knot, the centres moving by ``o_dy (K, 3)``: ``-J^T hc
    dy`` of each acting pair added to ``out_t (d,)`` (the gradient in ``c`` depends on ``c - o``)."""
    d = axes.shape[0]
    for kk in range(table.o_first.shape[0]):
        dy = o_dy[kk]
        for s in range(table.o_first[kk], table.o_last[kk]):
            last = link_point(s, table, pos, origins, c)
            _, acting = obstacle_pair(c, o_ctr[kk], table.o_rho[kk], table.o_reach[kk], g, hc, gnc)
            if not acting:
                continue
            kin.point_columns(c, last, axes, origins, rev, jac)
            for a in range(3):
                hd = hc[a, 0] * dy[0] + hc[a, 1] * dy[1] + hc[a, 2] * dy[2]
                for j in range(d):
                    out_t[j] -= jac[j, a] * hd
