"""The cold-cache compilation (``torch_argmin._compile``): its warm-up problem runs every entry
kernel with the types of every problem, so that what it caches is what later calls load."""
from __future__ import annotations

import pytest

pytest.importorskip("numba")

import torch_argmin.kernels as K  # noqa: E402
from torch_argmin import _compile  # noqa: E402
from torch_argmin import engine as E  # noqa: E402


def test_the_warm_up_compiles_the_signatures_a_real_problem_calls(panda):
    from _helpers import build, oriented_configurations

    import torch_argmin as ta

    for part in _compile.PARTS:
        _compile.warm_up(part)
    seen = {name: set(getattr(K, name).signatures) for name in K.ENTRY_KERNELS}
    assert all(seen.values())
    q = oriented_configurations(panda, 4, seed=1)
    prob, p, line = build("via-point", panda, q[:2], q[2:], 9)
    res = ta.solve(prob, p, line, engine="compiled")
    ta.adapt(prob, res.xi, p, p + 0.01, engine="compiled")
    ta.sensitivity(prob, res.xi, p, engine="compiled")
    ta.ArgminLayer(prob, engine="compiled")(p.clone().requires_grad_(True), res.xi).sum().backward()
    for name in K.ENTRY_KERNELS:  # no new specialisation: the warm-up's are the real calls' own
        assert set(getattr(K, name).signatures) == seen[name], name


def test_compile_kernels_in_parallel_returns_with_every_kernel_ready():
    _compile.compile_kernels(parallel=True)
    assert E.cold_cache(K) is None
