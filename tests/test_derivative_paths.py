"""The derivatives' paths and linear algebra: one function decides a problem's path, a Factor is
replaced and never changed, ``linalg`` is the public home of the damping constants."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from torch_argmin import FinalConfiguration
from torch_argmin import derivatives as D
from torch_argmin.derivatives import damping, linalg

F64 = torch.float64


class _Generic:
    """A problem with no structure: cost, bounds."""

    lower = torch.tensor(-1.0, dtype=F64)
    upper = torch.tensor(1.0, dtype=F64)

    def cost(self, xi, p):
        return ((xi - p) ** 2).sum(1)


class _Own(_Generic):
    """A problem with derivatives of its own."""

    def derivatives(self, xi, p):
        r = xi - p
        return (r ** 2).sum(1), 2.0 * r, 2.0 * torch.eye(xi.shape[1], dtype=F64).expand(xi.shape[0], -1, -1)


def test_one_function_decides_the_path(panda):
    class Stronger(FinalConfiguration):  # a redefined term: no closed form, structured autograd
        def pose_terms(self, pos, rot, p):
            return {"orientation": 3.0 * super().pose_terms(pos, rot, p)["orientation"]}

    closed, structured = FinalConfiguration(panda, T=6), Stronger(panda, T=6)
    assert D._path(closed, "auto") == "closed-form" and D.autograd_free(closed)
    assert D._path(structured, "auto") == "structured" and not D.autograd_free(structured)
    assert D._path(closed, "dense") == "dense" and D._path(_Generic(), "auto") == "dense"
    assert D._path(_Own(), "auto") == "own" and D._path(_Own(), "auto", own=False) == "dense"
    assert D._path(_Own(), "dense") == "dense" and not D.autograd_free(_Own())
    with pytest.raises(ValueError, match="method"):
        D._path(closed, "nonsense")
    with pytest.raises(ValueError, match="structured"):
        D._path(_Generic(), "structured")
    xi = torch.zeros(2, 3, dtype=F64)
    p = torch.ones(2, 3, dtype=F64)
    cost, grad, hess = D.evaluate(_Own(), xi, p)  # the problem's own derivatives
    torch.testing.assert_close(hess.to_dense(), 2.0 * torch.eye(3, dtype=F64).expand(2, 3, 3))


def test_a_factor_is_replaced_not_changed():
    a = torch.tensor([[[2.0, 0.0], [0.0, 3.0]], [[1.0, 0.0], [0.0, -1.0]]], dtype=F64)
    fac = D.DenseSymmetric(a).factor(damping=torch.zeros(2, dtype=F64))
    assert fac.ok.tolist() == [True, False]
    with pytest.raises(dataclasses.FrozenInstanceError):
        fac.damping = torch.ones(2, dtype=F64)
    marked = fac.failed_where(~fac.ok)
    assert marked is not fac and fac.damping.tolist() == [0.0, 0.0]
    assert marked.damping.tolist() == [0.0, float("inf")] and marked.ok is fac.ok
    torch.testing.assert_close(marked.solve(torch.ones(2, 2, dtype=F64)), fac.solve(torch.ones(2, 2, dtype=F64)))


def test_linalg_is_the_public_home_of_the_names():
    for name in ("DAMPING_START", "DAMPING_GROWTH", "DAMPING_TRIES", "LADDER", "SAFETY", "RETRY_ABOVE_START",
                 "SCALE_OFFSET"):
        assert getattr(linalg, name) == getattr(damping, name)
    assert linalg.BlockBanded is D.BlockBanded and linalg.DenseSymmetric is D.DenseSymmetric
    assert linalg.Factor is D.Factor and callable(linalg.dense_band)
