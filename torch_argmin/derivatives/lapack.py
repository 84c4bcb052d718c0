"""LAPACK through SciPy for :class:`~torch_argmin.derivatives.banded.BlockBanded` matrices on the
CPU: their lower band storage, the damped banded Cholesky (``dpbtrf`` / ``dpbtrs``, problem by
problem, float64; the damping rules: :mod:`torch_argmin.derivatives.damping`) and the undamped
banded solve (``dpbtrf``, else ``dgbsv``). SciPy is imported on first use."""
from __future__ import annotations

import functools

import numpy as np
import torch

from .damping import damped_retry, matrix_scale
from .factor import Factor


@functools.lru_cache(maxsize=32)
def _band_layout(T: int, d: int, W: int):
    """Index maps into LAPACK's lower band storage ``ab (W d, n)``, ``ab[i - j, j] = A[i, j]``,
    flattened: where the lower triangles of the way-point blocks ``(T, d, d)`` go (source and
    destination flat indices), and where ``kron(Q, I_d)`` goes (its entries ``Q[t, t - L]`` from
    the lower band ``(T, W)``: source and destination; they only fill the rows ``k = L d``)."""
    t, a, b = np.meshgrid(np.arange(T), np.arange(d), np.arange(d), indexing="ij")
    keep = a >= b
    t, a, b = t[keep], a[keep], b[keep]
    n = T * d
    src = (t * d + a) * d + b
    dst = (a - b) * n + t * d + b
    lag, col = [], []
    for L in range(W):
        j = np.arange(n - L * d)
        lag.append(np.full(j.shape, L))
        col.append(j)
    lag, col = np.concatenate(lag), np.concatenate(col)
    q_src = (lag + col // d) * W + lag  # band[t, L] with t = L + (column's way-point)
    q_dst = lag * d * n + col
    with torch.inference_mode(False), torch.no_grad():  # cached: ordinary constants, also in a solve
        return tuple(torch.as_tensor(x, dtype=torch.long) for x in (src, dst, q_src, q_dst))


def band_storage(h, free: torch.Tensor | None = None) -> torch.Tensor:
    """The free-restricted matrix ``h`` (a ``BlockBanded``) in LAPACK's lower band storage,
    float64 on the CPU: ``(B, W d, n)``; fixed variables get an identity row and column."""
    T, d, W, n = h.T, h.d, h.W, h.n
    src, dst, q_src, q_dst = _band_layout(T, d, W)
    const = torch.zeros(W * d * n, dtype=torch.float64)
    const[q_dst] = h.band.detach().to("cpu", torch.float64).reshape(-1)[q_src]
    ab = const.expand(h.B, -1).clone()
    ab.index_add_(1, dst, h.blocks.detach().to("cpu", torch.float64).reshape(h.B, -1)[:, src])
    ab = ab.reshape(h.B, W * d, n)
    if free is not None:
        f = free.reshape(h.B, n).to("cpu", torch.float64)
        if not bool(f.all()):
            # entry (k, j) is A[j + k, j]: kept where both variables are free; f shifted by k
            # for every k at once (a strided view; zero past the end, where ab is zero anyway)
            shifted = torch.nn.functional.pad(f, (0, W * d - 1)).unfold(1, W * d, 1).transpose(1, 2)
            ab.mul_(f[:, None, :]).mul_(shifted)  # in place: ab is our own copy (no 14 MB temporaries at B=180)
            ab[:, 0] += 1.0 - f
    return ab


def solve_lu(h, rhs: torch.Tensor, free: torch.Tensor | None = None):
    """``A x = rhs`` exactly, no damping, for a ``BlockBanded`` ``h`` on the CPU: LAPACK's banded
    Cholesky (``pbtrf``, half the work) for each problem where the undamped matrix is positive
    definite, else banded LU with partial pivoting (``gbsv``) -- the same solution to rounding.
    ``rhs (B, n)`` -> x ``(B, n)`` and singular ``(B,)`` bool (x = 0 there)."""
    from scipy.linalg import lapack

    low = band_storage(h, free).numpy()  # (B, kd + 1, n) per problem, lower storage
    kd, n = low.shape[1] - 1, h.n
    r = rhs.detach().to("cpu", torch.float64).numpy()
    if free is not None:
        r = r * free.reshape(h.B, n).to("cpu", torch.float64).numpy()
    out = np.zeros_like(r)
    singular = np.zeros(h.B, dtype=bool)
    indefinite = []
    for i in range(h.B):
        chol, info = lapack.dpbtrf(low[i], lower=1)
        if info == 0:
            out[i], _ = lapack.dpbtrs(chol, r[i], lower=1)
        else:
            indefinite.append(i)
    if indefinite:
        # general band storage for gbsv (kd rows of workspace on top): full[2kd + i - j, j] = A[i, j]
        sub = low[indefinite]
        full = np.zeros((len(indefinite), 3 * kd + 1, n))
        for k in range(kd + 1):
            full[:, 2 * kd + k, :n - k] = sub[:, k, :n - k]
            full[:, 2 * kd - k, k:] = sub[:, k, :n - k]
        for row, i in enumerate(indefinite):
            _, _, x, info = lapack.dgbsv(kd, kd, full[row], r[i])
            if info == 0:
                out[i] = x
            else:
                singular[i] = True
    bad = singular | ~np.isfinite(out).all(1)
    out[bad] = 0.0
    return torch.from_numpy(out).to(dtype=h.blocks.dtype, device=rhs.device), torch.from_numpy(bad)


def factor(h, free, damping, start=None) -> Factor:
    """The damped banded Cholesky of the free-restricted ``BlockBanded`` ``h`` by ``dpbtrf``,
    problem by problem (``BlockBanded.factor(route="lapack")``): the ladder sequential, every
    factorisation of a (problem, damping) computed once."""
    from scipy.linalg import lapack

    ab = band_storage(h, free)
    abn = ab.numpy()

    done = {}  # factors already computed, by (problem, damping)

    def one(i: int, lam: float):
        if (i, lam) not in done:
            a = abn[i]
            if lam:
                a = a.copy()
                a[0] += lam
            done[(i, lam)] = lapack.dpbtrf(a, lower=1)
        return done[(i, lam)]

    def attempt(idx, lam):
        ok = torch.zeros(idx.numel(), dtype=torch.bool)
        out = np.empty((idx.numel(),) + abn.shape[1:])
        for k, (i, lam_k) in enumerate(zip(idx.tolist(), lam.detach().to("cpu", torch.float64).tolist())):
            out[k], info = one(i, lam_k)
            ok[k] = info == 0
        return torch.from_numpy(out), ok

    dev = h.blocks.device
    if damping is None:
        # the common case first: every problem at its starting damping (none without
        # ``start``), no bookkeeping; where some fail, the damped retry below reuses these
        lam0 = [0.0] * h.B if start is None else start.detach().to("cpu", torch.float64).tolist()
        first = [one(i, lam) for i, lam in enumerate(lam0)]
        if all(info == 0 for _, info in first):
            return _factor_from(h, np.stack([c for c, _ in first]),
                                torch.tensor(lam0, dtype=h.blocks.dtype, device=dev),
                                np.ones(h.B, dtype=bool), free)
    guess = lambda idx: h.damping_guess(idx.to(dev)).to("cpu", torch.float64)
    scale = matrix_scale(ab[:, 0].abs().amax(1))
    damping, ok, pieces = damped_retry(scale, attempt, guess,
                                        fixed=None if damping is None else damping.to("cpu", torch.float64),
                                        start=None if start is None else start.to("cpu", torch.float64),
                                        sequential=True)
    if len(pieces) == 1:
        chol = pieces[0][1].numpy()
    else:
        chol = np.zeros_like(abn)
        for idx, c, good in pieces:
            chol[idx[good].numpy()] = c[good].numpy()
    return _factor_from(h, chol, damping.to(dtype=h.blocks.dtype, device=dev), ok.numpy(), free)


def _factor_from(h, chol, damping, ok_np, free) -> Factor:
    """A :class:`Factor` from LAPACK band factors ``chol (B, W d, n)`` of ``h``."""
    from scipy.linalg import lapack

    B, n = h.B, h.n
    mask = None if free is None else free.reshape(B, n).to("cpu", torch.float64).numpy()
    dt = h.blocks.dtype

    def solve(rhs):  # (B, n, k)
        r = rhs.detach().to("cpu", torch.float64).numpy()
        if mask is not None:
            r = r * mask[:, :, None]
        out = np.zeros_like(r)
        for i in range(B):
            if ok_np[i]:
                out[i], _ = lapack.dpbtrs(chol[i], r[i], lower=1)
        if mask is not None:
            out *= mask[:, :, None]
        return torch.from_numpy(out).to(dtype=dt, device=rhs.device)

    return Factor(damping, torch.from_numpy(ok_np).to(damping.device), solve)
