"""The compiled kernels take the Newton loop's and the damping ladder's constants from their one
source (``_newton.py``, ``derivatives/damping.py``) by name, and a changed constant changes what the
compiled engine does.
"""
from __future__ import annotations

import numpy as np
import pytest

import torch_argmin as ta
from torch_argmin import _newton
from torch_argmin import engine as E
from torch_argmin.derivatives import damping, linalg

from _helpers import build, oriented_configurations

def test_the_kernels_constants_are_the_named_values():
    """Each field of the kernels' constants is the upper-case name of its module, by name."""
    nc, lc = E.constants()
    for name in type(nc)._fields:
        want = np.ravel(np.asarray(getattr(_newton, name.upper()), dtype=np.float64))
        np.testing.assert_array_equal(np.ravel(getattr(nc, name)), want, err_msg=name)
    for name in type(lc)._fields:
        np.testing.assert_array_equal(np.ravel(getattr(lc, name)), np.ravel(getattr(damping, name.upper())),
                                      err_msg=name)
    assert isinstance(nc.halvings, int) and isinstance(nc.qp_rounds, int) and isinstance(lc.damping_tries, int)


# the damping control's constants changed where they are typed (both engines read them there;
# the kernels through engine.constants, the factorisation's from derivatives.linalg's re-export)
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
        E.constants.cache_clear()
        rt, ft = _solve(prob, p, line, "torch")
        rc, fc = _solve(prob, p, line, "compiled")
    finally:
        monkeypatch.undo()
        E.constants.cache_clear()
    assert rc == rt
    np.testing.assert_allclose(fc.numpy(), ft.numpy(), rtol=1e-12, atol=0)
    assert rc != default
