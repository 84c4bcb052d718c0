"""Every method's ``options`` checked before any work: known names, value types, the user's value
over the baseline's default, and an option a method does not take refused (never ignored)."""
from __future__ import annotations

import warnings

import pytest
import torch

import torch_argmin as ta
from torch_argmin import _options

F64 = torch.float64


class Quadratic:
    """``f = 0.5 |xi - p|^2`` in ``[0, 1]^2``."""

    lower, upper = torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64)

    def cost(self, xi, p):
        return 0.5 * (xi - p).square().sum(-1)


def _inputs():
    return torch.full((2, 2), 0.5, dtype=F64), torch.tensor([[0.2, 1.4], [0.3, 0.1]], dtype=F64)


@pytest.mark.parametrize("entry", ["solve", "layer"])
def test_newton_refuses_options_instead_of_ignoring_them(entry):
    xi, p = _inputs()
    with pytest.raises(ValueError, match=r"options: method='newton' takes no solver options .*\['tol'\]"):
        if entry == "solve":
            ta.solve(Quadratic(), p, xi, options={"tol": 1e-3})
        else:
            ta.ArgminLayer(Quadratic(), options={"tol": 1e-3})  # at construction


@pytest.mark.parametrize("method", ["slsqp", "lbfgsb"])
def test_scipy_unknown_option_is_refused_with_the_known_ones(method):
    xi, p = _inputs()
    with pytest.raises(ValueError, match=r"options: method=.* takes SciPy's options \[.*'maxiter'.*\], got \['gtoll'\]"):
        ta.solve(Quadratic(), p, xi, method=method, options={"gtoll": 1e-3})


@pytest.mark.parametrize("method,name,value,match", [
    ("slsqp", "ftol", "1e-8", r"options\['ftol'\]: expected a finite number"),
    ("slsqp", "disp", "yes", r"options\['disp'\]: expected True or False"),
    ("lbfgsb", "maxcor", 2.5, r"options\['maxcor'\]: expected an int"),
    ("lbfgsb", "gtol", float("nan"), r"options\['gtol'\]: expected a finite number"),
    ("slsqp", "maxiter", "10", r"options\['maxiter'\]: expected an int"),
])
def test_scipy_option_of_a_wrong_type_names_the_option(method, name, value, match):
    xi, p = _inputs()
    with pytest.raises(ValueError, match=match):
        ta.solve(Quadratic(), p, xi, method=method, options={name: value})


def test_scipy_maxiter_is_max_iters_other_name():
    xi, p = _inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SciPy's "unknown option" warning would be an error here
        r = ta.solve(Quadratic(), p, xi, method="lbfgsb", options={"maxiter": 1, "gtol": 1e-12})
    assert int(r.iterations.max()) <= 1
    with pytest.raises(ValueError, match=r"options\['maxiter'\]: 1 disagrees with max_iters=5"):
        ta.solve(Quadratic(), p, xi, method="lbfgsb", max_iters=5, options={"maxiter": 1})
    same = ta.solve(Quadratic(), p, xi, method="lbfgsb", max_iters=1, options={"maxiter": 1})
    assert same.status == r.status


def test_option_names_must_be_strings():
    xi, p = _inputs()
    with pytest.raises(ValueError, match=r"options: expected option names as strings, got 1"):
        ta.solve(Quadratic(), p, xi, method="slsqp", options={1: 2})


def test_check_resolves_the_iteration_limit_per_method():
    assert _options.check("newton") == (100, {})
    assert _options.check("slsqp", max_iters=7, options={"ftol": 1e-9}) == (7, {"ftol": 1e-9})
    assert _options.check("lbfgsb", options={"maxiter": 3}) == (3, {})


casadi = pytest.importorskip("casadi", reason="the IPOPT options need the 'baselines' extra (casadi)")


@pytest.mark.parametrize("options,match", [
    ({"ipopt.tol": "1e-8"}, r"options\['ipopt.tol'\]: expected a number, got '1e-8'"),
    ({"ipopt.max_iter": "abc"}, r"options\['ipopt.max_iter'\]: expected an int, got 'abc'"),
    ({"ipopt.mu_init": "small"}, r"options\['ipopt.mu_init'\]: expected a number"),
    ({"ipopt.tol": -1.0}, r"options\['ipopt.tol'\]: .*not a valid setting for Option: tol"),
    ({"ipopt.linear_solver": "bogus"}, r"options\['ipopt.linear_solver'\]: .*not a valid setting"),
    ({"ipopt.no_such_option": 1}, r"options\['ipopt.no_such_option'\]: No such IPOPT option"),
    ({"tolerance": 1e-8}, r"options\['tolerance'\]: Unknown option: tolerance \(IPOPT's own options are named"),
    ({"print_time": "no"}, r"options\['print_time'\]: .*cannot be cast to OT_BOOL"),
    ({"ipopt": {"tol": "x"}}, r"options\['ipopt.tol'\]: expected a number"),
])
def test_ipopt_option_errors_name_the_option_before_any_work(options, match):
    with pytest.raises(ValueError, match=match):
        _options.check("ipopt", options=options)


def test_ipopt_max_iter_option_no_longer_collides_with_the_baseline(panda):
    from _helpers import build

    lo, hi = panda.lower, panda.upper
    q = torch.stack([0.5 * (lo + hi) - 0.2 * (hi - lo), 0.5 * (lo + hi) + 0.2 * (hi - lo)])[:, None]
    prob, p, xi = build("final-configuration", panda, q[0], q[1], 6)
    # ipopt.max_iter is an option the baseline sets itself: it used to fail with
    # "dict() got multiple values for keyword argument"
    r = ta.solve(prob, p, xi, method="ipopt", options={"ipopt.max_iter": 2, "ipopt.tol": 1e-14})
    assert int(r.iterations[0]) <= 2 and r.status == ["max_iters"], r.info["messages"]
    # a user value of an option the baseline also sets wins over the baseline's
    nested = ta.solve(prob, p, xi, method="ipopt", options={"ipopt": {"max_iter": 2, "tol": 1e-14}})
    assert nested.status == r.status and torch.equal(nested.xi, r.xi)
    with pytest.raises(ValueError, match=r"options\['ipopt.max_iter'\]: 2 disagrees with max_iters=9"):
        ta.solve(prob, p, xi, method="ipopt", max_iters=9, options={"ipopt.max_iter": 2})
