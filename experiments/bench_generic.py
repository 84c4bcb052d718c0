"""``python -m experiments bench-generic``: the generic (autograd) path on problems of a user's own.

A box-constrained nonlinear least-squares problem, ``f(xi, p) = |tanh(A xi) - p|^2 + lam |xi|^2``
with ``-0.5 <= xi <= 0.5`` (some variables at a bound), ``n`` variables, a batch of ``B``: what a
user's problem without derivatives of its own gets. For each size, side by side in one run: the
dense Hessian by vectorised vector-Jacobian products row by row (the default) and by
``torch.func`` (forward over reverse, ``vmap``-ed over the basis), then a whole Newton solve with each, and
the layer's backward (one Hessian solve). Times are medians of ``--repeats`` calls after one
warm-up; the two Hessians are checked equal.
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


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments bench-generic", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=_cli.int_list(1), default=[50, 200, 1000],
                    help="variables n, comma-separated, each >= 1 (default 50,200,1000)")
    ap.add_argument("--batches", type=_cli.int_list(1), default=[1, 64],
                    help="batch sizes B, comma-separated, each >= 1 (default 1,64)")
    ap.add_argument("--repeats", type=_cli.positive_int, default=3, help="timed calls per measurement, >= 1 (default 3)")
    return ap


def _case(n: int, b: int, repeats: int) -> list:
    prob = LeastSquares(n)
    g = torch.Generator().manual_seed(1)
    p = 0.9 * torch.tanh(torch.randn(b, n, generator=g, dtype=F64))
    xi = ta.solve(prob, p).xi  # a solution: the Hessians and the backward at it
    row = [n, b]
    hess = {}
    for via in ("func", "vjp"):
        with dense.via(via):
            hess[via] = dense.hessian(prob, xi, p)
            row.append(f"{1e3 * median_time(lambda: dense.hessian(prob, xi, p), repeats):.1f}")
    diff = float((hess["func"] - hess["vjp"]).abs().max() / hess["vjp"].abs().max().clamp(min=1e-300))
    solves = {}
    for via in ("func", "vjp"):
        with dense.via(via):
            t0 = time.perf_counter()
            res = ta.solve(prob, p)
            solves[via] = (time.perf_counter() - t0, res)
    (s_f, r_f), (s_v, r_v) = solves["func"], solves["vjp"]
    row += [f"{1e3 * s_f:.0f}", f"{1e3 * s_v:.0f}", f"{s_v / s_f:.1f}", int(r_f.iterations.max()),
            f"{float(r_f.converged.float().mean()) * 100:.0f}"]
    layer = ta.ArgminLayer(prob)
    for via in ("func", "vjp"):
        with dense.via(via):
            pp = p.clone().requires_grad_(True)
            xi_l = layer(pp, r_f.xi)
            row.append(f"{1e3 * median_time(lambda: torch.autograd.grad(xi_l.sum(), pp, retain_graph=True), repeats):.1f}")
    row.append(f"{diff:.0e}")
    active = float(r_f.active.float().mean()) * 100
    row.append(f"{active:.0f}")
    return row


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    rows = []
    for n in args.sizes:
        for b in args.batches:
            rows.append(_case(n, b, args.repeats))
            print(f"n={n}, B={b}: " + " | ".join(str(c) for c in rows[-1]), flush=True)
    print(f"The generic path (autograd derivatives of a user's cost), float64, {torch.get_num_threads()} torch "
          "thread(s): Hessian ms (torch.func: jvp of grad, vmap-ed over the basis; vjp: vectorised vector-Jacobian "
          "products row by row, the default), a whole Newton solve from zero with each, the layer's backward "
          "(its Hessian and solve), the Hessians' largest relative difference, the share of variables at a bound.")
    print(table(["n", "B", "Hessian ms, func", "Hessian ms, vjp", "solve ms, func", "solve ms, vjp",
                 "solve vjp / func", "Newton iterations", "converged %", "backward ms, func", "backward ms, vjp",
                 "Hessians differ by", "at a bound %"], rows))
    return 0
