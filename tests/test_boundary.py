"""Argument checks at the public boundary that the review asked for, and their fixes."""
from __future__ import annotations

import pytest
import torch

import robots
import torch_argmin as ta

F64 = torch.float64


class Quadratic:
    """A user problem without ``check``/``take``: ``f = |xi - p|^2`` in a box, ``xi (B, 3)``."""

    lower = torch.full((3,), -1.0, dtype=F64)
    upper = torch.full((3,), 1.0, dtype=F64)

    def cost(self, xi, p):
        return (xi - p).square().sum(-1)


def test_user_problem_inputs_are_checked():
    prob = Quadratic()
    p = torch.zeros(2, 3, dtype=F64)
    with pytest.raises(ValueError, match="^xi0: expected batch size"):
        ta.solve(prob, p, torch.zeros(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="^(xi0|p): expected dtype"):
        ta.solve(prob, p, torch.zeros(2, 3, dtype=torch.float32))
    with pytest.raises(ValueError, match="^p: "):
        ta.sensitivity(prob, torch.zeros(2, 3, dtype=F64), torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="^xi: expected finite"):
        ta.sensitivity(prob, torch.full((2, 3), float("nan"), dtype=F64), p)
    res = ta.solve(prob, torch.full((2, 3), 0.5, dtype=F64), torch.zeros(2, 3, dtype=F64))
    assert res.status == ["converged", "converged"]
    s = ta.sensitivity(prob, res.xi, torch.full((2, 3), 0.5, dtype=F64))
    torch.testing.assert_close(s, torch.eye(3, dtype=F64).expand(2, 3, 3))


def test_infinite_bounds_give_a_finite_default_start(panda):
    lo = panda.lower.clone()
    hi = torch.full_like(lo, float("inf"))
    prob = ta.FinalPosition(panda, x_start=panda.fk(0.5 * (panda.lower + panda.upper)).position, T=6,
                            bounds=(lo, hi))
    xi0 = prob.initial_guess(torch.zeros(1, 3, dtype=F64))
    assert bool(torch.isfinite(xi0).all()) and bool((xi0 >= lo).all())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_unusable_device_is_a_value_error():
    with pytest.raises(ValueError, match="^device: "):
        robots.load("panda", device="cuda")


def test_robot_device_is_normalised(panda):
    assert panda.device == torch.device("cpu") and panda.lower.device == panda.device


def test_layer_backward_uses_the_tensors_of_its_forward(panda):
    """Which tensors require grad may change between forward and backward."""
    rho = torch.tensor(10.0, dtype=F64, requires_grad=True)
    q0 = 0.5 * (panda.lower + panda.upper)[None]
    prob = ta.FinalConfiguration(panda, T=6, rho_o=rho)
    p = torch.cat((q0, q0 + 0.05), 1)
    layer = ta.ArgminLayer(prob)
    xi = layer(p)
    prob.roll.requires_grad_(True)  # after the forward: not one of its inputs
    xi.sum().backward()
    assert rho.grad is not None and torch.isfinite(rho.grad)
    assert prob.roll.grad is None
