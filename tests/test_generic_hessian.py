"""The generic path's Hessians (``torch_argmin.derivatives.dense``): the vectorised products (the
default) and torch.func agree; with "auto", a cost that torch.func cannot transform falls back to
the products. On ``_helpers.LeastSquares``, a user's problem without derivatives of its own (a copy
of the ``bench-generic`` command's, whose test is ``experiments_tests/test_bench_generic.py``)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_argmin as ta
from _helpers import LeastSquares
from torch_argmin.derivatives import dense

F64 = torch.float64


class _Square(torch.autograd.Function):
    """x^2 as an old-style autograd.Function (no setup_context): autograd differentiates it
    (twice), torch.func refuses to transform it."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return x * x

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return 2.0 * x * g


class NumpyCost(LeastSquares):
    """The same cost with a step torch.func cannot transform."""

    def cost(self, xi, p):
        return _Square.apply(torch.tanh(xi @ self.A.T) - p).sum(-1) + self.lam * (xi ** 2).sum(-1)


@pytest.mark.parametrize("shape", [(3, 12), (2, 3, 4)])
def test_both_hessians_agree(shape):
    prob = LeastSquares(int(np.prod(shape[1:])))
    g = torch.Generator().manual_seed(0)
    xi = 0.2 * torch.randn(*shape, generator=g, dtype=F64)
    p = 0.5 * torch.randn(shape[0], int(np.prod(shape[1:])), generator=g, dtype=F64)
    flat = lambda x: x.reshape(shape[0], -1)
    cost = lambda x, q: prob.cost(flat(x), q)
    view = type("View", (), {"cost": staticmethod(cost), "lower": -0.5, "upper": 0.5})()
    with dense.via("func"):
        h_func = dense.hessian(view, xi, p)
    with dense.via("vjp"):
        h_vjp = dense.hessian(view, xi, p)
    assert h_func.shape == (shape[0], xi[0].numel(), xi[0].numel())
    assert torch.allclose(h_func, h_vjp, atol=1e-12, rtol=1e-12)
    assert torch.allclose(h_func, h_func.transpose(1, 2), atol=1e-12)


def test_a_cost_torch_func_cannot_transform_falls_back():
    prob = NumpyCost(10)
    xi = 0.1 * torch.ones(2, 10, dtype=F64)
    p = 0.3 * torch.ones(2, 10, dtype=F64)
    with dense.via("func"), pytest.raises(Exception):
        dense.hessian(prob, xi, p)
    with dense.via("vjp"):
        ref = dense.hessian(prob, xi, p)
    with dense.via("auto"):
        assert torch.allclose(dense.hessian(prob, xi, p), ref)  # "auto": torch.func fails, the products
    assert ta.solve(prob, p).converged.all()
    with pytest.raises(ValueError, match="via: expected"):
        with dense.via("other"):
            pass

