"""The compiled form of each term kind of :mod:`torch_argmin.trajectory.terms`: its value, gradient
and Hessian block at one knot (or, for the joint terms, along the whole trajectory). The formulas
are those of the kinds' own modules; :mod:`.evaluate` sums them over a :class:`~.layout.Table`."""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from ._cache import kernel, step  # (first: numba's cache keyed on all the kernels' sources)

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


@step
def orientation_parts(row, orient):
    """What the roll/pitch term's derivatives are made of at one knot, from the rotation's last row
    ``(3,)``: ``(pa, rb, rc, er, ep, inv)``, the pitch's derivative in the row's first entry, the
    roll's in its second and third, the roll's and the pitch's errors and ``1 / (b^2 + c^2)`` (the
    term's gradient in the row is ``2 rho (ep pa, er rb, er rc)``)."""
    roll_d, pitch_d, wrap = orient[1], orient[2], orient[3] > 0.5
    a, b, c = row[0], row[1], row[2]
    s2 = b * b + c * c
    ok = s2 > 0
    inv = 1.0 / s2 if ok else 0.0
    s = math.sqrt(s2)
    er = _roll_error(math.atan2(b, c) if ok else 0.0, roll_d, wrap)
    ep = -math.atan2(a, s) - pitch_d
    return -s * inv, c * inv, -b * inv, er, ep, inv


@kernel
def orientation(row, orient, grad, hess, gn, want_gn):
    """Value of the roll/pitch term at one knot from the rotation's last row ``(3,)``; its
    gradient ``(3,)``, Hessian ``(3, 3)`` and (``want_gn``) Gauss-Newton part in the row (written).
    The formulas of ``Orientation.derivatives``."""
    rho = orient[0]
    a, b, c = row[0], row[1], row[2]
    p_a, r_b, r_c, er, ep, inv = orientation_parts(row, orient)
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


@step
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


@step
def segment_out_of_reach(i, pos, origins, o, reach):
    """Whether every point of segment ``i`` (joint origin ``i`` to ``i + 1``, the last to the end
    position) is at least ``reach`` from ``o (3,)``: then none of its link spheres acts (their
    centres lie on it), and they are skipped. (The distance to the segment without a division:
    with ``w = o - a``, ``e = b - a``, inside it ``|w|^2 - (w.e)^2 / |e|^2``.)"""
    last = i + 1 >= origins.shape[0]
    a0, a1, a2 = origins[i, 0], origins[i, 1], origins[i, 2]
    e0 = (pos[0] if last else origins[i + 1, 0]) - a0
    e1 = (pos[1] if last else origins[i + 1, 1]) - a1
    e2 = (pos[2] if last else origins[i + 1, 2]) - a2
    w0, w1, w2 = o[0] - a0, o[1] - a1, o[2] - a2
    ww = w0 * w0 + w1 * w1 + w2 * w2
    num = w0 * e0 + w1 * e1 + w2 * e2
    den = e0 * e0 + e1 * e1 + e2 * e2
    r2 = reach * reach
    if num <= 0.0:
        return ww >= r2
    if num >= den:  # beyond the far end: |o - b|^2 = |w|^2 - 2 w.e + |e|^2
        return ww - 2.0 * num + den >= r2
    return ww * den - num * num >= r2 * den


@step
def spheres_in_reach(table, kk, pos, origins, o, idx):
    """The link spheres of obstacle ``kk`` on segments within its reach of ``o (3,)``, written to
    ``idx (S,)`` (the others are skipped a segment at a time); returns how many."""
    n = 0
    s = table.o_first[kk]
    while s < table.o_last[kk]:
        nxt = table.s_next[s]
        if not segment_out_of_reach(table.s_seg[s], pos, origins, o, table.o_reach[kk]):
            for q in range(s, nxt):
                idx[n] = q
                n += 1
        s = nxt
    return n


@step
def _hinge(c, o, reach):
    """``(h, n, c - o)``: the hinge's depth ``reach - n`` and the distance ``n = |c - o|`` between a
    link sphere's centre ``c (3,)`` and an obstacle's ``o (3,)`` (no square root out of reach: ``h
    = -1`` there)."""
    e0, e1, e2 = c[0] - o[0], c[1] - o[1], c[2] - o[2]
    n2 = e0 * e0 + e1 * e1 + e2 * e2 + OVERLAP_SMOOTHING
    if n2 >= reach * reach:
        return -1.0, reach, e0, e1, e2
    n = math.sqrt(n2)
    return reach - n, n, e0, e1, e2


@step
def obstacle_pair(c, o, rho, reach, g, u):
    """One link sphere centred at ``c (3,)`` and one obstacle at ``o (3,)``: the squared hinge
    ``rho max(0, reach - |c - o|)^2``; where it acts, its gradient ``g (3,)`` in ``c`` (``-2 rho h
    u``) and the unit vector ``u (3,)`` from the obstacle written. Its Hessian in ``c`` is ``alpha u
    u^T - beta I`` (``alpha = 2 rho (1 + h / n)``, ``beta = 2 rho h / n``; ``n`` the distance, ``h =
    reach - n``), its Gauss-Newton part ``2 rho u u^T``. Returns (value, acting, alpha, beta)."""
    h, n, e0, e1, e2 = _hinge(c, o, reach)
    if not (h > 0.0):
        return 0.0, False, 0.0, 0.0
    u[0], u[1], u[2] = e0 / n, e1 / n, e2 / n
    two = 2.0 * rho
    g[0], g[1], g[2] = -two * h * u[0], -two * h * u[1], -two * h * u[2]
    r = h / n
    return rho * h * h, True, two * (1.0 + r), two * r


@step
def obstacles_value(table, o_ctr, pos, origins, c, idx):
    """The obstacle terms at one knot from its joint origins and end position (``c (3,)``, ``idx (S,)``
    scratch)."""
    value = 0.0
    for kk in range(table.o_first.shape[0]):
        for j in range(spheres_in_reach(table, kk, pos, origins, o_ctr[kk], idx)):
            link_point(idx[j], table, pos, origins, c)
            h = _hinge(c, o_ctr[kk], table.o_reach[kk])[0]
            if h > 0.0:
                value += table.o_rho[kk] * h * h
    return value


class Moments(NamedTuple):
    """One knot's acting pairs summed by the segment ``i`` of their link sphere (moved by joints ``0
    .. i``): what the obstacle terms' gradient and Hessian block are made of. With each pair's
    centre ``c``, gradient ``g``, Hessian ``H`` and Gauss-Newton part ``N`` in ``c`` and ``K = [c]x``
    (``K v = c x v``): sums of ``g``, ``c x g`` ``(d, 3)``, ``c . g`` ``(d,)``, ``c g^T``, ``H``, ``H K``,
    ``K^T H K``, ``N``, ``N K``, ``K^T N K`` ``(d, 3, 3)``; then summed from the last segment down
    (a pair of segment ``i`` reaches the block's entries ``a, b <= i``)."""

    g: np.ndarray
    cxg: np.ndarray
    cg: np.ndarray
    cgt: np.ndarray
    h0: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    n2: np.ndarray


MOMENT_FLOATS = 70  # per joint: g, cxg (3 each), cg (1), the seven 3 x 3 sums


@kernel
def moments(buf, d):
    """:class:`Moments` for ``d`` joints as views of ``buf (MOMENT_FLOATS d,)`` (one allocation)."""
    def sq(k):
        return buf[(7 + 9 * k) * d:(16 + 9 * k) * d].reshape(d, 3, 3)

    return Moments(buf[0:3 * d].reshape(d, 3), buf[3 * d:6 * d].reshape(d, 3), buf[6 * d:7 * d], sq(0), sq(1), sq(2),
                   sq(3), sq(4), sq(5), sq(6))


@step
def _clear(mo):
    mo.g[:, :] = 0.0
    mo.cxg[:, :] = 0.0
    mo.cg[:] = 0.0
    for a in (mo.cgt, mo.h0, mo.h1, mo.h2, mo.n0, mo.n1, mo.n2):
        a[:, :, :] = 0.0


@step
def _add_pair(mo, i, c, g, u, alpha, beta, gn_alpha, want_gn):
    """One acting pair of segment ``i`` added to the moments ``mo``: its centre ``c``, gradient ``g``,
    and Hessian ``H = alpha u u^T - beta I`` (Gauss-Newton part ``gn_alpha u u^T``), so that with
    ``K = [c]x`` and ``w = u x c`` (``= K^T u``): ``H K = alpha u w^T - beta K`` and ``K^T H K = alpha
    w w^T - beta (|c|^2 I - c c^T)``."""
    c0, c1, c2 = c[0], c[1], c[2]
    mo.g[i, 0] += g[0]
    mo.g[i, 1] += g[1]
    mo.g[i, 2] += g[2]
    mo.cxg[i, 0] += c1 * g[2] - c2 * g[1]
    mo.cxg[i, 1] += c2 * g[0] - c0 * g[2]
    mo.cxg[i, 2] += c0 * g[1] - c1 * g[0]
    mo.cg[i] += c0 * g[0] + c1 * g[1] + c2 * g[2]
    w0, w1, w2 = u[1] * c2 - u[2] * c1, u[2] * c0 - u[0] * c2, u[0] * c1 - u[1] * c0
    w = (w0, w1, w2)
    cc = c0 * c0 + c1 * c1 + c2 * c2
    for r in range(3):
        for q in range(3):
            mo.cgt[i, r, q] += c[r] * g[q]
            uu, uw, ww = u[r] * u[q], u[r] * w[q], w[r] * w[q]
            eye = 1.0 if r == q else 0.0
            mo.h0[i, r, q] += alpha * uu - beta * eye
            mo.h1[i, r, q] += alpha * uw
            mo.h2[i, r, q] += alpha * ww - beta * (cc * eye - c[r] * c[q])
            if want_gn:
                mo.n0[i, r, q] += gn_alpha * uu
                mo.n1[i, r, q] += gn_alpha * uw
                mo.n2[i, r, q] += gn_alpha * ww
    # H K's - beta K, K = [c]x = ((0, -c2, c1), (c2, 0, -c0), (-c1, c0, 0))
    mo.h1[i, 0, 1] += beta * c2
    mo.h1[i, 0, 2] -= beta * c1
    mo.h1[i, 1, 0] -= beta * c2
    mo.h1[i, 1, 2] += beta * c0
    mo.h1[i, 2, 0] += beta * c1
    mo.h1[i, 2, 1] -= beta * c0


@step
def _suffix(mo):
    """Each segment's moments plus those of the segments after it."""
    d = mo.g.shape[0]
    for i in range(d - 2, -1, -1):
        for r in range(3):
            mo.g[i, r] += mo.g[i + 1, r]
            mo.cxg[i, r] += mo.cxg[i + 1, r]
            for q in range(3):
                for a in (mo.cgt, mo.h0, mo.h1, mo.h2, mo.n0, mo.n1, mo.n2):
                    a[i, r, q] += a[i + 1, r, q]
        mo.cg[i] += mo.cg[i + 1]


@step
def _quad(m0, m1, m2, ua, za, ub, zb):
    """``sum J_a(c)^T M J_b(c)`` over the pairs from their moments, ``J_j(c) = u_j - c x z_j``:
    ``u_a^T M0 u_b - u_a^T M1 z_b - z_a^T M1^T u_b + z_a^T M2 z_b``."""
    s = 0.0
    for r in range(3):
        s += ua[r] * (m0[r, 0] * ub[0] + m0[r, 1] * ub[1] + m0[r, 2] * ub[2])
        s -= ua[r] * (m1[r, 0] * zb[0] + m1[r, 1] * zb[1] + m1[r, 2] * zb[2])
        s -= ub[r] * (m1[r, 0] * za[0] + m1[r, 1] * za[1] + m1[r, 2] * za[2])
        s += za[r] * (m2[r, 0] * zb[0] + m2[r, 1] * zb[1] + m2[r, 2] * zb[2])
    return s


@step
def obstacles_at_knot(table, o_ctr, pos, axes, origins, rev, grad_t, block, gn_block, want_gn, mo, c, g, u, uz,
                      idx):
    """The obstacle terms at one knot: value returned; their gradient added to ``grad_t (d,)``, their
    Hessian to ``block (d, d)`` and (``want_gn``) Gauss-Newton part to ``gn_block (d, d)``.

    A link point's derivative in joint ``j`` is ``J_j(c) = u_j - c x z_j`` (revolute: ``u_j = o_j x
    z_j``; prismatic: ``u_j`` the axis, ``z_j = 0``), affine in ``c``: the acting pairs are summed
    into :class:`Moments` by segment and the block is formed once per knot from them, ``O(d^2)``
    whatever the number of pairs. Its second-order part ``z_a . sum J_b(c) x g`` (revolute ``a``, ``a
    <= b``) is ``z_a . (u_b x G - z_b (c . g) + (c g^T) z_b)`` summed. ``mo``: :func:`moments` scratch;
    ``c``, ``g``, ``u (3,)``, ``uz (2, d, 3)``, ``idx (S,)`` scratch."""
    value = 0.0
    d = axes.shape[0]
    acting_here = False
    for kk in range(table.o_first.shape[0]):
        for j in range(spheres_in_reach(table, kk, pos, origins, o_ctr[kk], idx)):
            last = link_point(idx[j], table, pos, origins, c)
            v, acting, alpha, beta = obstacle_pair(c, o_ctr[kk], table.o_rho[kk], table.o_reach[kk], g, u)
            if not acting:
                continue
            if not acting_here:
                _clear(mo)
                acting_here = True
            value += v
            _add_pair(mo, last, c, g, u, alpha, beta, 2.0 * table.o_rho[kk], want_gn)
    if not acting_here:
        return value
    _suffix(mo)
    u, z = uz[0], uz[1]  # (now the joints' u_j and z_j)
    for j in range(d):
        for r in range(3):
            z[j, r] = axes[j, r] if rev[j] > 0.5 else 0.0
        if rev[j] > 0.5:
            o = origins[j]
            u[j, 0] = o[1] * axes[j, 2] - o[2] * axes[j, 1]
            u[j, 1] = o[2] * axes[j, 0] - o[0] * axes[j, 2]
            u[j, 2] = o[0] * axes[j, 1] - o[1] * axes[j, 0]
        else:
            u[j, 0], u[j, 1], u[j, 2] = axes[j, 0], axes[j, 1], axes[j, 2]
    for b in range(d):
        G, ub, zb = mo.g[b], u[b], z[b]
        grad_t[b] += (ub[0] * G[0] + ub[1] * G[1] + ub[2] * G[2]
                      + zb[0] * mo.cxg[b, 0] + zb[1] * mo.cxg[b, 1] + zb[2] * mo.cxg[b, 2])
        cg, cgt = mo.cg[b], mo.cgt[b]
        v0 = ub[1] * G[2] - ub[2] * G[1] - zb[0] * cg + cgt[0, 0] * zb[0] + cgt[0, 1] * zb[1] + cgt[0, 2] * zb[2]
        v1 = ub[2] * G[0] - ub[0] * G[2] - zb[1] * cg + cgt[1, 0] * zb[0] + cgt[1, 1] * zb[1] + cgt[1, 2] * zb[2]
        v2 = ub[0] * G[1] - ub[1] * G[0] - zb[2] * cg + cgt[2, 0] * zb[0] + cgt[2, 1] * zb[1] + cgt[2, 2] * zb[2]
        for a in range(b + 1):
            h = _quad(mo.h0[b], mo.h1[b], mo.h2[b], u[a], z[a], ub, zb)
            if rev[a] > 0.5:
                h += axes[a, 0] * v0 + axes[a, 1] * v1 + axes[a, 2] * v2
            block[a, b] += h
            if a != b:
                block[b, a] += h
            if want_gn:
                gh = _quad(mo.n0[b], mo.n1[b], mo.n2[b], u[a], z[a], ub, zb)
                gn_block[a, b] += gh
                if a != b:
                    gn_block[b, a] += gh
    return value


@kernel
def obstacles_cross(table, o_ctr, o_dy, pos, axes, origins, rev, out_t, c, g, u, jac, idx):
    """``C dp`` of the obstacle terms at one knot, the centres moving by ``o_dy (K, 3)``: ``-J^T H
    dy`` of each acting pair added to ``out_t (d,)`` (the gradient in ``c`` depends on ``c - o``)."""
    d = axes.shape[0]
    for kk in range(table.o_first.shape[0]):
        dy = o_dy[kk]
        for i in range(spheres_in_reach(table, kk, pos, origins, o_ctr[kk], idx)):
            last = link_point(idx[i], table, pos, origins, c)
            _, acting, alpha, beta = obstacle_pair(c, o_ctr[kk], table.o_rho[kk], table.o_reach[kk], g, u)
            if not acting:
                continue
            kin.point_columns(c, last, axes, origins, rev, jac)
            ud = u[0] * dy[0] + u[1] * dy[1] + u[2] * dy[2]
            for a in range(3):
                hd = alpha * u[a] * ud - beta * dy[a]  # (H dy)
                for j in range(d):
                    out_t[j] -= jac[j, a] * hd
