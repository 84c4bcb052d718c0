"""``python -m experiments bench-generic``: the generic (autograd) path on problems of a user's own.

A box-constrained nonlinear least-squares problem, ``f(xi, p) = |tanh(A xi) - p|^2 + lam |xi|^2``
with ``-0.5 <= xi <= 0.5`` (some variables at a bound), ``n`` variables, a batch of ``B``: what a
user's problem without derivatives of its own gets. For each size, side by side in one run: the
dense Hessian by vectorised vector-Jacobian products row by row (the default) and by
``torch.func`` (forward over reverse, ``vmap``-ed over the basis), then a whole Newton solve with each, and
the layer's backward (one Hessian solve); and the matrix-free Newton-CG (``hessian="matrix-free"``:
Hessian-vector products, no Hessian formed) with its CG backward, also where the dense Hessians
are too large to build. Times are medians of ``--repeats`` calls after one warm-up (the solves:
one call each); the two Hessians are checked equal, the two solves' costs compared.
"""
from __future__ import annotations

import argparse
import time

import torch

import torch_argmin as ta
from torch_argmin.derivatives import dense

from . import _cli
from ._timing import median_time, table

F64 = torch.float64


class LeastSquares:
    """``f(xi, p) = |tanh(xi A^T) - p|^2 + lam |xi|^2`` within ``[-0.5, 0.5]``; ``xi (B, n)``, ``p (B, n)``."""

    def __init__(self, n: int, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.A = torch.randn(n, n, generator=g, dtype=F64) * (2.0 / n ** 0.5)
        self.lam = torch.tensor(0.05, dtype=F64)
        self.lower, self.upper = -0.5, 0.5

    def cost(self, xi, p):
        return ((torch.tanh(xi @ self.A.T) - p) ** 2).sum(-1) + self.lam * (xi ** 2).sum(-1)

    def initial_guess(self, p):
        return torch.zeros(p.shape[0], self.A.shape[0], dtype=p.dtype, device=p.device)


DENSE_LIMIT = 20_000_000  # B n^2 Hessian entries: n = 1000, B = 64 (6.4e7) takes the dense Newton past 20 minutes here


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments bench-generic", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", action=_cli.Extend, type=_cli.int_list(1), default=[50, 200, 1000],
                    help="variables n, comma-separated, each >= 1 (default 50,200,1000)")
    ap.add_argument("--batches", action=_cli.Extend, type=_cli.int_list(1), default=[1, 64],
                    help="batch sizes B, comma-separated, each >= 1 (default 1,64)")
    ap.add_argument("--repeats", type=_cli.positive_int, default=3, help="timed calls per measurement, >= 1 (default 3)")
    ap.add_argument("--dense-limit", type=_cli.positive_int, default=DENSE_LIMIT,
                    help=f"largest B * n * n for which the dense Hessians are built (default {DENSE_LIMIT}: "
                         "n = 1000, B = 64 is left to the matrix-free path)")
    return ap



def _timed_solve(prob, p, **kw):
    t0 = time.perf_counter()
    res = ta.solve(prob, p, **kw)
    return time.perf_counter() - t0, res


def _backward_ms(prob, p, xi, repeats: int, **kw) -> str:
    layer = ta.ArgminLayer(prob, **kw)
    pp = p.clone().requires_grad_(True)
    out = layer(pp, xi)
    return f"{1e3 * median_time(lambda: torch.autograd.grad(out.sum(), pp, retain_graph=True), repeats):.1f}"


def _dense(prob, p, xi, repeats: int) -> tuple:
    """The dense columns: the two Hessians' times, the solves with each, the backward, their difference."""
    hess, row = {}, []
    for via in ("func", "vjp"):
        with dense.via(via):
            hess[via] = dense.hessian(prob, xi, p)
            row.append(f"{1e3 * median_time(lambda: dense.hessian(prob, xi, p), repeats, warmup=0):.1f}")  # (warm: just built)
    diff = float((hess["func"] - hess["vjp"]).abs().max() / hess["vjp"].abs().max().clamp(min=1e-300))
    solves = {}
    for via in ("func", "vjp"):
        with dense.via(via):
            solves[via] = _timed_solve(prob, p)
    (s_f, r_f), (s_v, r_v) = solves["func"], solves["vjp"]
    row += [f"{1e3 * s_f:.0f}", f"{1e3 * s_v:.0f}", f"{s_v / s_f:.1f}", int(r_v.iterations.max()),
            f"{float(r_v.converged.float().mean()) * 100:.0f}"]
    for via in ("func", "vjp"):
        with dense.via(via):
            row.append(_backward_ms(prob, p, r_f.xi, repeats))
    return row, diff, min(s_f, s_v), r_v


def _case(n: int, b: int, repeats: int, dense_limit: int) -> list:
    prob = LeastSquares(n)
    g = torch.Generator().manual_seed(1)
    p = 0.9 * torch.tanh(torch.randn(b, n, generator=g, dtype=F64))
    ta.solve(prob, p[:1], hessian="matrix-free", max_iters=2)  # warm-up: the first call's one-time costs
    s_cg, r_cg = _timed_solve(prob, p, hessian="matrix-free")
    row = [n, b]
    if b * n * n <= dense_limit:
        cols, diff, s_dense, r_d = _dense(prob, p, r_cg.xi, repeats)
        gap = float(((r_cg.cost - r_d.cost) / (1 + r_d.cost.abs())).abs().max())
        row += cols
    else:
        diff = s_dense = gap = None
        row += ["-"] * len(DENSE_COLUMNS)
    row += [f"{1e3 * s_cg:.0f}", int(r_cg.iterations.max()), f"{float(r_cg.info['hessian_products'].float().mean()):.0f}",
            f"{float(r_cg.converged.float().mean()) * 100:.0f}", _backward_ms(prob, p, r_cg.xi, repeats, hessian="matrix-free"),
            "-" if s_dense is None else f"{s_dense / s_cg:.1f}", "-" if gap is None else f"{gap:.0e}",
            "-" if diff is None else f"{diff:.0e}", f"{float(r_cg.active.float().mean()) * 100:.0f}"]
    return row


DENSE_COLUMNS = ("Hessian ms, func", "Hessian ms, vjp", "solve ms, func", "solve ms, vjp", "solve vjp / func",
                 "Newton iterations", "converged %", "backward ms, func", "backward ms, vjp")
HEADERS = ["n", "B", *DENSE_COLUMNS, "Newton-CG solve ms", "Newton-CG iterations", "Hessian-vector products",
           "Newton-CG converged %", "Newton-CG backward ms", "dense solve / Newton-CG", "cost gap",
           "Hessians differ by", "at a bound %"]


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    rows = []
    for n in args.sizes:
        for b in args.batches:
            rows.append(_case(n, b, args.repeats, args.dense_limit))
            print(f"n={n}, B={b}: " + " | ".join(str(c) for c in rows[-1]), flush=True)
    print(f"The generic path (autograd derivatives of a user's cost), float64, {torch.get_num_threads()} torch "
          "thread(s): Hessian ms (torch.func: jvp of grad, vmap-ed over the basis; vjp: vectorised vector-Jacobian "
          "products row by row, the default), a whole Newton solve from zero with each, the layer's backward "
          "(its Hessian and solve); beside them the matrix-free Newton-CG (solve(hessian='matrix-free'): "
          "Hessian-vector products, no Hessian formed; its products per problem, its layer backward by CG), the "
          "faster dense solve over it, the largest relative cost gap between the two solves, the Hessians' largest "
          f"relative difference, the share of variables at a bound. '-': the dense Hessians (B n^2 > {args.dense_limit}) "
          "are not built.")
    print(table(HEADERS, rows))
    return 0
