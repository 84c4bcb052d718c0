"""``torch_argmin.adapt``'s argument checks: every bad argument (shapes, dtypes, non-finite values,
unknown options, option combinations) raises a ValueError that names it and says what was
expected, before any work.
"""
from __future__ import annotations

import pytest
import torch

from _adapt_helpers import F64, LinearSolution, perturb
from torch_argmin import adapt


def _bad_cases():
    def nan_target(xi, p, pt):
        pt = pt.clone()
        pt[1, 0] = float("nan")
        return dict(p_target=pt)

    return {
        "p_target batch": (lambda xi, p, pt: dict(p_target=pt[:-1]), "p_target"),
        "p_target width": (lambda xi, p, pt: dict(p_target=pt[:, :2]), "p_target"),
        "p_target nan": (nan_target, "p_target"),
        "p_target 1-d": (lambda xi, p, pt: dict(p_target=pt[0]), "p_target"),
        "p_target dtype": (lambda xi, p, pt: dict(p_target=pt.float()), "p_target"),
        "p_target list": (lambda xi, p, pt: dict(p_target=pt.tolist()), "p_target"),
        "xi_prior 2-d": (lambda xi, p, pt: dict(xi_prior=xi[0]), None),
        "xi_prior T": (lambda xi, p, pt: dict(xi_prior=xi[:, :-1]), None),
        "xi_prior batch": (lambda xi, p, pt: dict(xi_prior=xi[:-1]), None),
        "select": (lambda xi, p, pt: dict(select="least-cost"), "select"),
        "bounds": (lambda xi, p, pt: dict(bounds="box"), "bounds"),
        "max_iters negative": (lambda xi, p, pt: dict(max_iters=-1), "max_iters"),
        "max_iters float": (lambda xi, p, pt: dict(max_iters=2.5), "max_iters"),
        "etas empty": (lambda xi, p, pt: dict(etas=()), "etas"),
        "etas zero": (lambda xi, p, pt: dict(etas=(0.0, 0.5)), "etas"),
        "etas negative": (lambda xi, p, pt: dict(etas=(0.5, -0.1)), "etas"),
        "etas nan": (lambda xi, p, pt: dict(etas=(0.5, float("nan"))), "etas"),
        "polish negative": (lambda xi, p, pt: dict(polish=-1), "polish"),
        "polish unknown word": (lambda xi, p, pt: dict(polish="forever"), "polish"),
        "polish_cap zero": (lambda xi, p, pt: dict(polish="converge", polish_cap=0), "polish_cap"),
        "polish_cap with polish=k": (lambda xi, p, pt: dict(polish=3, polish_cap=1), "polish_cap"),
        "polish_tol nan": (lambda xi, p, pt: dict(polish="converge", polish_tol=float("nan")), "polish_tol"),
        "polish_tol without polish": (lambda xi, p, pt: dict(polish_tol=1e-6), "polish_tol"),
    }


BAD = _bad_cases()


@pytest.mark.parametrize("case", list(BAD))
def test_bad_arguments_raise(adapt_priors, case):
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    make, name = BAD[case]
    kwargs = dict(xi_prior=pr.xi, p_prior=pr.p, p_target=pt)
    kwargs.update(make(pr.xi, pr.p, pt))
    with pytest.raises(ValueError, match=name) as info:
        adapt(pr.problem, **kwargs)
    assert "expected" in str(info.value)


@pytest.mark.parametrize("case", ["xi_prior 2-d", "xi_prior T", "p_prior nan"])
def test_bad_prior_names_the_argument(adapt_priors, case):
    pr = adapt_priors["via-point"]
    pt = perturb("via-point", pr.p, 0.05)
    xi, p = pr.xi, pr.p
    if case == "xi_prior 2-d":
        xi = xi[0]
    elif case == "xi_prior T":
        xi = xi[:, :-1]
    else:
        p = p.clone()
        p[0, 0] = float("nan")
    name = case.split()[0]
    with pytest.raises(ValueError, match=name):
        adapt(pr.problem, xi, p, pt)


@pytest.mark.parametrize("shift", [0.0, 0.1])
def test_bad_hessian_option_raises(shift):
    prob = LinearSolution()
    p0 = torch.tensor([[0.3, -0.2]], dtype=F64)
    xi0 = (p0 @ prob.A.T).reshape(1, 1, 4)
    with pytest.raises(ValueError, match="hessian"):
        adapt(prob, xi0, p0, p0 + shift, hessian="sparse")


def test_a_non_finite_achieved_parameter_stops_that_problem_as_nonfinite():
    """A user ``achieved`` that is NaN for one problem of a batch: that problem says ``nonfinite``
    (it was ``singular``), its neighbours are those of a batch without it."""
    import torch_argmin as ta

    class Quartic:
        lower, upper = -10.0, 10.0

        def cost(self, xi, p):
            return ((xi - p) ** 2).sum(-1) + 0.1 * (xi ** 4).sum(-1)

        def achieved(self, xi):
            out = xi.clone()
            out[xi[:, 0] < -0.5] = float("nan")
            return out

    problem = Quartic()
    p = torch.tensor([[0.0, 0.0], [-1.0, 0.0], [0.2, 0.1]], dtype=torch.float64)
    xi = ta.solve(problem, p, torch.zeros(3, 2, dtype=torch.float64)).xi
    res = ta.adapt(problem, xi, p, p + 0.3)
    alone = ta.adapt(problem, xi[[0, 2]], p[[0, 2]], p[[0, 2]] + 0.3)
    assert res.stop_reason[1] == "nonfinite"
    assert [res.stop_reason[0], res.stop_reason[2]] == alone.stop_reason
    assert torch.equal(res.xi[[0, 2]], alone.xi)
