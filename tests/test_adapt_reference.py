"""``torch_argmin.adapt``'s default (the authors' Algorithm 1: LU, no damping) against an
independent dense implementation written here (autograd Hessian and cross-Hessian, the full system
solved by ``torch.linalg.solve``, candidates scored one by one), on the Panda priors of the three
benchmarks, also where the Hessian is indefinite.
"""
from __future__ import annotations

import torch

from _adapt_helpers import B, F64, NAMES, perturb
from torch_argmin import PAPER_ETAS, adapt, derivatives


def _dense_algorithm1(problem, xi, p_prior, p_target, etas, max_iters):
    """An independent Algorithm 1 on one problem: dense autograd Hessian and cross-Hessian, the
    full system solved by torch.linalg.solve (LU), the candidates scored one by one."""
    from torch_argmin import derivatives as Dv

    lo, hi = problem.lower, problem.upper
    x = torch.maximum(torch.minimum(xi.clone(), hi), lo)
    p_k = p_prior.clone()
    f = problem.cost(x, p_target)
    indefinite = False
    for _ in range(max_iters):
        h = Dv.hessian(problem, x, p_k, method="dense").to_dense()[0]
        indefinite |= bool(torch.linalg.eigvalsh(h)[0] < 0)
        c = Dv.cross_hessian(problem, x, p_k, method="dense").to_dense()[0]
        delta = -torch.linalg.solve(h, c @ (p_target - p_k)[0]).reshape(x.shape)
        costs = []
        for e in etas:
            cand = torch.maximum(torch.minimum(x + e * delta, hi), lo)
            costs.append((float(problem.cost(cand, p_target)), cand))
        fmin, cand = min(costs, key=lambda t: t[0])
        if not fmin < float(f):
            break
        x, f = cand, torch.tensor([fmin], dtype=x.dtype)
        p_k = problem.achieved(x)
    return x, indefinite


def test_faithful_default_matches_an_independent_dense_algorithm1(adapt_priors):
    """The default (LU, no damping) is the authors' Algorithm 1, also where H is indefinite: to
    1e-9 wherever the Hessian's condition number is <= 1e7 (among them at least four runs that
    meet indefinite Hessians); on worse conditioned ones (final position, ~1e8) to the round-off
    bound of a linear solve, 4 eps cond |x|: the structured and the dense Hessian differ by
    round-off, which a solve amplifies by the condition number."""
    strict_indefinite, cases = [], []
    for name in NAMES:
        pr = adapt_priors[name]
        p_target = perturb(name, pr.p, {"final-configuration": 1.5, "via-point": 0.3}.get(name, 0.2), seed=3)
        for i in range(B):
            idx = torch.tensor([i])
            prob = pr.problem.take(idx)
            # 8 steps: enough to meet indefinite Hessians, few enough that the round-off of two
            # different factorisations of ill-conditioned matrices stays within the bounds
            ref, indef = _dense_algorithm1(prob, pr.xi[idx], pr.p[idx], p_target[idx], PAPER_ETAS, 8)
            res = adapt(prob, pr.xi[idx], pr.p[idx], p_target[idx], max_iters=8)
            assert not bool(res.damped.any())
            ev = torch.linalg.eigvalsh(derivatives.hessian(prob, pr.xi[idx], pr.p[idx]).to_dense()[0]).abs()
            cond = float(ev.max() / ev.min())
            err = float((res.xi - ref).abs().max())
            cases.append((name, i, indef, f"cond {cond:.1e}", f"error {err:.1e}"))
            if cond <= 1e7:
                assert err <= 1e-9, cases[-1]
                if indef:
                    strict_indefinite.append((name, i))
            else:
                assert err <= 4 * torch.finfo(F64).eps * cond * float(ref.abs().max()), cases[-1]
    # (measured: 5 such runs, final configuration and via point, errors <= 1.3e-12)
    assert len(strict_indefinite) >= 4, f"the 1e-9 comparison should include indefinite Hessians, got {cases}"
