"""The batched block-tridiagonal Cholesky of :class:`~torch_argmin.derivatives.banded.BlockBanded`
matrices in torch (any device; ``BlockBanded.factor(route="blocks")``): way-points grouped into
super-blocks, the damped factorisation (the damping rules: :mod:`torch_argmin.derivatives.damping`)
and its solve."""
from __future__ import annotations

import torch

from .damping import damped_retry, matrix_scale
from .factor import Factor


def _block_tridiagonal_cholesky(dia: torch.Tensor, sub: torch.Tensor):
    """Cholesky of a batch of block-tridiagonal matrices: diagonal blocks ``dia (B, S, g, g)``,
    sub-diagonal blocks ``sub (B, S, g, g)`` (``sub[:, s]`` couples super-blocks s and s-1).
    Returns the diagonal factors ``L(s, s)``, the off-diagonal ``L(s, s-1)`` (zero at s = 0), and
    ``ok (B,)``; where a problem's factorisation fails, its remaining factors are identities."""
    b, S, gd = dia.shape[0], dia.shape[1], dia.shape[2]
    eye = torch.eye(gd, dtype=dia.dtype, device=dia.device)
    ok = torch.ones(b, dtype=torch.bool, device=dia.device)
    ls, offs = [], []
    off = None  # L(s, s-1)
    for s in range(S):
        a = dia[:, s] if off is None else dia[:, s] - off @ off.transpose(1, 2)
        l, info = torch.linalg.cholesky_ex(a)
        ok &= info == 0
        l = torch.where(ok[:, None, None], l, eye)  # failed problems are redone
        ls.append(l)
        offs.append(torch.zeros_like(l) if off is None else off)
        if s + 1 < S:  # L(s+1, s) = E(s+1) L(s, s)^-T
            off = torch.linalg.solve_triangular(l, sub[:, s + 1].transpose(1, 2), upper=False).transpose(1, 2)
    return torch.stack(ls, 1), torch.stack(offs, 1), ok


def _block_tridiagonal_solve(ldiag: torch.Tensor, loff: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``L L^T x = r`` with the factors of :func:`_block_tridiagonal_cholesky`; ``r (B, S, g, k)``:
    forward substitution over the super-blocks, then backward."""
    S = ldiag.shape[1]
    ys = []
    for s in range(S):
        v = r[:, s] if s == 0 else r[:, s] - loff[:, s] @ ys[-1]
        ys.append(torch.linalg.solve_triangular(ldiag[:, s], v, upper=False))
    xs = [None] * S
    for s in range(S - 1, -1, -1):
        v = ys[s] if s == S - 1 else ys[s] - loff[:, s + 1].transpose(1, 2) @ xs[s + 1]
        xs[s] = torch.linalg.solve_triangular(ldiag[:, s].transpose(1, 2), v, upper=True)
    return torch.stack(xs, 1)


def superblocks(h, free, idx, lam):
    """The free-restricted, damped matrix of problems ``idx`` of the ``BlockBanded`` ``h`` as a
    block-tridiagonal matrix of super-blocks of ``g = h.group`` way-points (``g >= W - 1``, so
    only neighbouring super-blocks couple): diagonal ``(b, S, g d, g d)`` and sub-diagonal
    ``(b, S, g d, g d)`` (block (s, s-1); s = 0 is zero). ``T`` is padded with identity
    way-points to ``S g``."""
    T, d, g = h.T, h.d, h.group
    dt, dev = h.blocks.dtype, h.blocks.device
    S = -(-T // g)
    tp = S * g
    q = torch.zeros(tp, tp, dtype=dt, device=dev)  # the scalar T x T band, padded: small
    q[:T, :T] = h.q
    blocks = torch.zeros(idx.numel(), tp, d, d, dtype=dt, device=dev)
    blocks[:, :T] = h.blocks[idx]
    f = torch.zeros(idx.numel(), tp, d, dtype=dt, device=dev)
    f[:, :T] = 1.0 if free is None else free.reshape(h.B, T, d)[idx].to(dt)
    eye = torch.eye(d, dtype=dt, device=dev)
    # (b, S, g, g', d, d'): way-point rows t = s g + i, columns s' g + j of super-block (s, s')
    qd = q.reshape(S, g, S, g)
    sd = torch.arange(S, device=dev)
    diag_q = qd[sd, :, sd, :]  # (S, g, g)
    sub_q = torch.zeros_like(diag_q)
    sub_q[1:] = qd[sd[1:], :, sd[1:] - 1, :]
    fr = f.reshape(-1, S, g, d)
    dia = diag_q[None, :, :, None, :, None] * eye[None, None, None, :, None, :]
    dia = dia.expand(fr.shape[0], S, g, d, g, d).clone()
    gi = torch.arange(g, device=dev)
    dia[:, :, gi, :, gi, :] += blocks.reshape(-1, S, g, d, d).permute(2, 0, 1, 3, 4)
    sub = (sub_q[None, :, :, None, :, None] * eye[None, None, None, :, None, :]).expand_as(dia)
    if free is not None or tp > T:
        dia = dia * fr[:, :, :, :, None, None] * fr[:, :, None, None, :, :]
        fprev = torch.zeros_like(fr)
        fprev[:, 1:] = fr[:, :-1]
        sub = sub * fr[:, :, :, :, None, None] * fprev[:, :, None, None, :, :]
    dia = dia.reshape(-1, S, g * d, g * d)
    dia = dia + torch.diag_embed(1.0 - fr.reshape(-1, S, g * d) + lam[:, None, None])
    return dia, sub.reshape(-1, S, g * d, g * d)


def factor(h, free: torch.Tensor | None = None, damping: torch.Tensor | None = None,
           start: torch.Tensor | None = None) -> Factor:
    """Batched block-banded Cholesky of the free-restricted ``BlockBanded`` ``h``; ``free (B, n)``
    bool.

    Way-points are grouped into super-blocks of ``h.group`` (>= W - 1) so that the matrix is
    block tridiagonal: a handful of batched Cholesky / triangular-solve steps, never the dense
    n x n matrix. Where plain Cholesky fails the matrix is damped (``H_FF + lambda I``) and the
    factor says so; ``damping (B,)`` forces a given damping instead."""
    T, d, B = h.T, h.d, h.B
    dt, dev = h.blocks.dtype, h.blocks.device
    f = None if free is None else free.reshape(B, T, d).to(dt)
    diag = h.blocks.diagonal(dim1=-2, dim2=-1) + h.band[:, 0, None]
    if f is not None:
        diag = diag * f + (1.0 - f)
    scale = matrix_scale(diag.abs().amax(dim=(1, 2)))
    group = h.group
    gd = group * d

    all_idx = torch.arange(B, device=dev)
    base_dia, base_sub = superblocks(h, free, all_idx, torch.zeros(B, dtype=dt, device=dev))

    def attempt(idx, lam):
        everyone = idx.numel() == B and bool((idx == all_idx).all())
        dia = base_dia[idx] if not everyone else base_dia.clone()
        dia.diagonal(dim1=-2, dim2=-1).add_(lam[:, None, None])
        sub = base_sub if everyone else base_sub[idx]
        ldiag, loff, ok = _block_tridiagonal_cholesky(dia, sub)
        return (ldiag, loff), ok

    damping, ok, pieces = damped_retry(scale, attempt, h.damping_guess, fixed=damping, start=start)
    if len(pieces) == 1:
        ldiag, loff = pieces[0][1]
    else:
        S = -(-T // group)
        ldiag = torch.eye(gd, dtype=dt, device=dev).expand(B, S, gd, gd).clone()
        loff = torch.zeros(B, S, gd, gd, dtype=dt, device=dev)
        for idx, (pd, po), good in pieces:
            ldiag[idx[good]] = pd[good]
            loff[idx[good]] = po[good]
    S = ldiag.shape[1]
    tp = S * group
    n = h.n
    mask = f

    def solve(rhs):  # (B, n, k)
        k_rhs = rhs.shape[-1]
        r = torch.zeros(B, tp, d, k_rhs, dtype=dt, device=dev)
        r[:, :T] = rhs.reshape(B, T, d, k_rhs) if mask is None else \
            rhs.reshape(B, T, d, k_rhs) * mask[..., None]
        x = _block_tridiagonal_solve(ldiag, loff, r.reshape(B, S, gd, k_rhs))
        out = x.reshape(B, tp, d, k_rhs)[:, :T]
        out = torch.where(ok[:, None, None, None], out, torch.zeros_like(out))
        if mask is not None:
            out = out * mask[..., None]
        return out.reshape(B, n, k_rhs)

    return Factor(damping, ok, solve)
