"""The layer with problems of the user's own: gradients reach every tensor a problem holds,
tensors given with the call, second-order gradients, dtype and device, results that print short.

The problem: box-constrained ridge regression ``f(xi, p) = |A xi - p|^2 + lam |xi|^2`` within
``[-0.3, 0.3]`` (some variables at a bound, some free)."""
from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

import torch_argmin as ta

F64 = torch.float64


class Ridge:
    def __init__(self, A, lam, lower=-0.3, upper=0.3):
        self.A, self.lam, self.lower, self.upper = A, lam, lower, upper

    def cost(self, xi, p):
        return ((xi @ self.A.T - p) ** 2).sum(-1) + self.lam * (xi ** 2).sum(-1)

    def initial_guess(self, p):
        return torch.zeros(p.shape[0], self.A.shape[1], dtype=p.dtype, device=p.device)


class Listed(Ridge):
    """The same with an explicit tensors() that leaves out lam."""

    def tensors(self):
        return {"A": self.A}


class Nested:
    """Its tensors in a dict and a sub-object."""

    def __init__(self, A, lam):
        self.terms = {"fit": A}
        self.reg = type("Reg", (), {})()
        self.reg.lam = lam
        self.lower, self.upper = -0.3, 0.3

    def cost(self, xi, p):
        return ((xi @ self.terms["fit"].T - p) ** 2).sum(-1) + self.reg.lam * (xi ** 2).sum(-1)

    def initial_guess(self, p):
        return torch.zeros(p.shape[0], self.terms["fit"].shape[1], dtype=p.dtype, device=p.device)


class RidgeModule(nn.Module):
    def __init__(self, A):
        super().__init__()
        self.A = A
        self.log_lam = nn.Parameter(torch.tensor(-1.0, dtype=F64))
        self.lower, self.upper = -0.3, 0.3

    def cost(self, xi, p):
        return ((xi @ self.A.T - p) ** 2).sum(-1) + self.log_lam.exp() * (xi ** 2).sum(-1)

    def initial_guess(self, p):
        return torch.zeros(p.shape[0], self.A.shape[1], dtype=p.dtype, device=p.device)


def _data(b=3, n=6, m=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(m, n, generator=g, dtype=F64)
    p = 2.0 * torch.randn(b, m, generator=g, dtype=F64)
    return A, p


def _fd(fn, x, eps=1e-6):
    """Central finite differences of the scalar ``fn`` at ``x``."""
    out = torch.zeros_like(x)
    for i in range(x.numel()):
        e = torch.zeros_like(x).flatten()
        e[i] = eps
        e = e.reshape(x.shape)
        out.view(-1)[i] = (fn(x + e) - fn(x - e)) / (2 * eps)
    return out


def _loss(xi):
    return (xi[:, :3] * torch.arange(1.0, 4.0, dtype=F64)).sum()


def test_a_tensor_attribute_gets_its_gradient_without_tensors():
    A, p = _data()
    lam = torch.tensor(0.5, dtype=F64, requires_grad=True)
    layer = ta.ArgminLayer(Ridge(A, lam))
    xi = layer(p)
    assert bool((xi.abs() >= 0.3 - 1e-9).any()) and bool((xi.abs() < 0.3 - 1e-3).any())  # active and free
    _loss(xi).backward()
    fd = _fd(lambda l: _loss(ta.solve(Ridge(A, l), p).xi), lam.detach())
    assert lam.grad is not None and torch.allclose(lam.grad, fd, atol=1e-6, rtol=1e-6)


def test_nested_tensors_are_found():
    A, p = _data()
    A = A.clone().requires_grad_(True)
    lam = torch.tensor(0.5, dtype=F64, requires_grad=True)
    xi = ta.ArgminLayer(Nested(A, lam))(p)
    _loss(xi).backward()
    assert A.grad is not None and lam.grad is not None
    fd = _fd(lambda l: _loss(ta.solve(Ridge(A.detach(), l), p).xi), lam.detach())
    assert torch.allclose(lam.grad, fd, atol=1e-6, rtol=1e-6)


def test_an_explicit_tensors_that_leaves_a_learnable_tensor_out_warns():
    A, p = _data()
    A = A.clone().requires_grad_(True)
    lam = torch.tensor(0.5, dtype=F64, requires_grad=True)
    with pytest.warns(RuntimeWarning, match=r"Listed.tensors\(\) leaves out \['lam'\]"):
        xi = ta.ArgminLayer(Listed(A, lam))(p)
    _loss(xi).backward()
    assert A.grad is not None and lam.grad is None  # as the explicit list says; the warning told


def test_an_nn_module_problem_uses_its_parameters():
    A, p = _data()
    prob = RidgeModule(A)
    layer = ta.ArgminLayer(prob)
    assert [q is prob.log_lam for q in layer.parameters()] == [True]
    _loss(layer(p)).backward()
    assert prob.log_lam.grad is not None
    fd = _fd(lambda l: _loss(ta.solve(Ridge(A, l.exp()), p).xi), prob.log_lam.detach())
    assert torch.allclose(prob.log_lam.grad, fd, atol=1e-6, rtol=1e-6)


def test_tensors_through_the_call_replace_the_problems_for_that_call_only():
    A, p = _data()
    own = torch.tensor(0.5, dtype=F64)
    prob = Ridge(A, own)
    layer = ta.ArgminLayer(prob)
    lam = torch.tensor(2.0, dtype=F64, requires_grad=True)
    xi = layer(p, params={"lam": lam})
    assert prob.lam is own  # not mutated
    assert torch.allclose(xi, ta.solve(Ridge(A, lam.detach()), p).xi)
    _loss(xi).backward()
    fd = _fd(lambda l: _loss(ta.solve(Ridge(A, l), p).xi), lam.detach())
    assert torch.allclose(lam.grad, fd, atol=1e-6, rtol=1e-6)
    assert torch.allclose(layer(p), ta.solve(prob, p).xi)  # the next call: the problem's own again
    with pytest.raises(ValueError, match=r"params: 'mu' is not a tensor of the Ridge problem"):
        layer(p, params={"mu": lam})
    with pytest.raises(ValueError, match=r"params: expected shape \(\) for 'lam'"):
        layer(p, params={"lam": torch.ones(2, dtype=F64)})
    with pytest.raises(ValueError, match="params: expected a dict"):
        layer(p, params=[lam])


def test_tensors_through_the_call_of_a_module_problem():
    A, p = _data()
    prob = RidgeModule(A)
    ll = torch.tensor(0.3, dtype=F64, requires_grad=True)
    xi = ta.ArgminLayer(prob)(p, params={"log_lam": ll})
    assert isinstance(prob.log_lam, nn.Parameter) and float(prob.log_lam.detach()) == -1.0  # restored
    _loss(xi).backward()
    fd = _fd(lambda l: _loss(ta.solve(Ridge(A, l.exp()), p).xi), ll.detach())
    assert torch.allclose(ll.grad, fd, atol=1e-6, rtol=1e-6) and prob.log_lam.grad is None


def test_second_order_gradients_through_params_of_a_module_problem():
    """``params=`` on an ``nn.Module`` problem with ``create_graph=True`` (it was a RecursionError
    from copying the swapping view, whose message named an internal class)."""
    A, p = _data(b=2)
    layer = ta.ArgminLayer(RidgeModule(A))
    p = p.clone().requires_grad_(True)
    ll = torch.tensor(0.3, dtype=F64, requires_grad=True)
    fn = lambda p, ll: layer(p, params={"log_lam": ll})  # noqa: E731
    assert torch.autograd.gradcheck(fn, (p, ll))
    assert torch.autograd.gradgradcheck(fn, (p, ll))


def test_tensors_through_the_call_of_a_trajectory_problem(panda):
    from torch_argmin import tasks

    q0 = tasks.reference_configuration(panda)[None]
    x0 = panda.fk(q0).position
    prob = ta.FinalPosition(panda, x_start=x0, T=8)
    p = x0 + torch.tensor([[0.05, 0.02, -0.03]], dtype=F64)
    w = torch.tensor(300.0, dtype=F64, requires_grad=True)
    xi = ta.ArgminLayer(prob)(p, params={"weight:rho_x": w})
    ref = ta.solve(ta.FinalPosition(panda, x_start=x0, T=8, rho_x=300.0), p)
    assert torch.allclose(xi, ref.xi, atol=1e-8)
    xi[:, -1].sum().backward()
    assert w.grad is not None and float(prob.weights["rho_x"]) != 300.0


# ---- second order ----------------------------------------------------------------------------

@pytest.mark.parametrize("bounds_active", [False, True])
def test_second_order_gradients_match_gradgradcheck(bounds_active):
    A, p = _data(b=2, n=4, m=5, seed=1)
    p = p * (1.0 if bounds_active else 0.05)  # small targets: every variable free
    prob = Ridge(A, torch.tensor(0.5, dtype=F64))
    layer = ta.ArgminLayer(prob, tol=1e-12)
    xi = layer(p)
    at_bound = bool((xi.abs() >= 0.3 - 1e-9).any())
    assert at_bound == bounds_active
    lam = torch.tensor(0.5, dtype=F64, requires_grad=True)
    fn = lambda pp, ll: layer(pp, params={"lam": ll})
    assert torch.autograd.gradcheck(fn, (p.clone().requires_grad_(True), lam), atol=1e-6)
    assert torch.autograd.gradgradcheck(fn, (p.clone().requires_grad_(True), lam), atol=1e-5)


def test_a_gradient_penalty_is_not_dropped():
    # the case: a penalty on d xi / d p, backpropagated to p
    A, p0 = _data(b=1, n=4, m=5, seed=2)
    prob = Ridge(A, torch.tensor(0.5, dtype=F64))
    layer = ta.ArgminLayer(prob, tol=1e-12)

    def total(p):
        p = p.clone().requires_grad_(True)
        xi = layer(p)
        (g,) = torch.autograd.grad(xi[:, 1].sum(), p, create_graph=True)
        return g.square().sum() + xi.square().sum(), p

    loss, p = total(p0)
    loss.backward()
    fd = _fd(lambda q: total(q)[0].detach(), p0, eps=1e-5)
    assert torch.allclose(p.grad, fd, atol=1e-5, rtol=1e-5), (p.grad, fd)


# ---- dtype, device, printing -----------------------------------------------------------------

def test_a_dtype_mismatch_is_named():
    A, p = _data()
    prob = Ridge(A, torch.tensor(0.5, dtype=F64))
    with pytest.raises(ValueError, match=r"p: torch.float32 on cpu, but the Ridge problem holds \[.A., .lam.\] as "
                                         r"torch.float64"):
        ta.ArgminLayer(prob)(p.float())
    with pytest.raises(ValueError, match="p: torch.float32"):
        ta.solve(prob, p.float())


def test_layer_to_converts_a_custom_problems_tensors():
    A, p = _data()
    prob = Ridge(A, torch.tensor(0.5, dtype=F64))
    layer = ta.ArgminLayer(prob).float()
    assert layer.problem.A.dtype == torch.float32 and layer.problem.lam.dtype == torch.float32
    assert prob.A.dtype == F64  # the caller's problem unchanged
    xi = layer(p.float())
    assert xi.dtype == torch.float32 and torch.allclose(xi.double(), ta.solve(prob, p).xi, atol=1e-3)
    learnable = Ridge(A, torch.tensor(0.5, dtype=F64, requires_grad=True))
    with pytest.warns(RuntimeWarning, match=r"\['lam'\] require grad; they are converted to new tensors"):
        ta.ArgminLayer(learnable).float()
    module = ta.ArgminLayer(RidgeModule(A)).float()  # an nn.Module problem: converted as a submodule
    assert module.problem.log_lam.dtype == torch.float32


def test_results_print_in_one_line():
    A, p = _data(b=40)
    res = ta.solve(Ridge(A, torch.tensor(0.5, dtype=F64)), p)
    text = repr(res)
    assert "\n" not in text and len(text) < 300 and text.startswith("SolveResult(xi=(40, 6) float64, status={")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
    prob = type("P", (Ridge,), {"achieved": lambda self, xi: xi @ self.A.T})(A, torch.tensor(0.5, dtype=F64))
    ad = ta.adapt(prob, res.xi, p, p + 0.01)
    text = repr(ad)
    assert "\n" not in text and len(text) < 300 and text.startswith("AdaptResult(xi=(40, 6) float64, stop_reason={")


def test_the_walk_finds_tensors_by_path_once_and_skips_robots_caches_and_cycles(panda):
    from torch_argmin import _tensors

    t1, t2, t3 = (torch.ones(2, dtype=F64) * k for k in (1, 2, 3))
    obj = type("Obj", (), {})()
    obj.a, obj.again = t1, t1  # the same tensor twice: found once
    obj.terms = {"x": t2, "list": [t3, 4.0, "s"]}
    obj.robot = panda  # not walked
    obj.band_cache = {"k": torch.zeros(1)}  # not walked
    obj.me = obj  # a cycle
    found = _tensors.walk(obj)
    assert list(found) == ["a", "terms.x", "terms.list.0"] and found["terms.x"] is t2
    new = _tensors.replace(obj, "terms.list.0", t1)
    assert new.terms["list"][0] is t1 and obj.terms["list"][0] is t3  # a copy along the path only
    assert new.a is obj.a and new.robot is obj.robot


def test_sensitivity_names_a_bad_hessian():
    A, p = _data(b=1)
    prob = Ridge(A, torch.tensor(0.5, dtype=F64))
    xi = ta.solve(prob, p).xi
    with pytest.raises(ValueError, match=r"hessian: expected one of \['auto', 'structured', 'dense', 'matrix-free'\], got 'fast'"):
        ta.sensitivity(prob, xi, p, hessian="fast")
