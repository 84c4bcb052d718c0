"""The compiled kernels take the Newton loop's and the damping ladder's constants from their one
source (``_newton.py``, ``derivatives/damping.py``): the arrays they read hold those values, and a
changed constant changes what the compiled engine does.
"""
from __future__ import annotations

import numpy as np
import pytest

import torch_argmin as ta
from torch_argmin import _newton
from torch_argmin import engine as E
from torch_argmin.derivatives import damping, linalg

from _helpers import build, oriented_configurations

def test_the_constants_arrays_hold_the_named_values_at_the_kernels_indices():
    K = pytest.importorskip("torch_argmin._kernels")
    consts, lc = E._newton_constants()
    assert consts.dtype == lc.dtype == np.float64
    assert K.NEWTON_CONSTANTS[-1] == "EXTRAPOLATE" and consts.shape == (len(K.NEWTON_CONSTANTS) + 2,)
    for i, name in enumerate(K.NEWTON_CONSTANTS[:-1]):
        assert getattr(K, "C_" + name) == i
        assert consts[i] == getattr(_newton, name), name
    assert consts[K.C_EXTRAPOLATE:].tolist() == _newton.EXTRAPOLATE.tolist()  # the longer steps' three factors
    assert lc.tolist() == [*linalg.LADDER, linalg.DAMPING_START, linalg.DAMPING_GROWTH, linalg.DAMPING_TRIES,
                           linalg.SAFETY, linalg.RETRY_ABOVE_START, linalg.SCALE_OFFSET]
    assert lc[K.L_LADDER:K.L_LADDER + 3].tolist() == list(linalg.LADDER)
    for name in K.LADDER_CONSTANTS[1:]:
        assert lc[getattr(K, "L_" + name)] == getattr(linalg, name), name


# the damping control's constants changed where they are typed (both engines read them there;
# the kernels through engine._newton_constants, the factorisation's from derivatives.linalg's re-export)
CHANGED = {_newton: {"GOOD_MODEL": 0.9, "RELAX": 10.0, "GROW": 8.0},
           damping: {"RETRY_ABOVE_START": 1000.0}, linalg: {"RETRY_ABOVE_START": 1000.0}}


def _solve(prob, p, xi0, engine):
    r = ta.solve(prob, p, xi0, engine=engine)
    return (r.iterations.tolist(), r.status, r.damped.tolist(), r.info["factorisations"].tolist()), r.cost


def test_changed_damping_constants_reach_the_compiled_engine(panda, monkeypatch):
    """With the damping control's numbers changed in ``_newton`` and ``damping`` the compiled
    engine takes the torch engine's new iterates, not its default ones."""
    if not E.compiled_available():
        pytest.skip("the compiled engine is unavailable")
    q = oriented_configurations(panda, 6, seed=21)
    prob, p, line = build("final-position", panda, q[:3], q[3:], 16)
    default, _ = _solve(prob, p, line, "compiled")
    try:
        for module, values in CHANGED.items():
            for name, v in values.items():
                monkeypatch.setattr(module, name, v)
        E._newton_constants.cache_clear()
        rt, ft = _solve(prob, p, line, "torch")
        rc, fc = _solve(prob, p, line, "compiled")
    finally:
        monkeypatch.undo()
        E._newton_constants.cache_clear()
    assert rc == rt
    np.testing.assert_allclose(fc.numpy(), ft.numpy(), rtol=1e-12, atol=0)
    assert rc != default
