"""Compiling the compiled engine's kernels on a cold cache, on two processes at once.

numba compiles a kernel at its first call and caches it on disk (``torch_argmin.kernels._cache``).
On a machine with more than one core, :func:`compile_kernels` compiles the Newton kernels here
while a second Python process compiles Algorithm 1's, the Hessian solves' and the backward's (whose code numba
compiles apart: nothing is shared between the two but the callees, which each compiles): the
first use then waits for the longer of the two instead of their sum. Both warm up on the same
small problem (every compiled term kind, T = 4), whose arrays have the types of every problem's
(the kernels' signatures depend on the arrays' dtypes and dimensions only), and store their code
in the cache; where the second process fails (no cache to write, say) this process compiles what
it has not loaded at its first call, as without it.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import torch

PARTS = ("newton", "adapt")


def _problem():
    import robots

    from . import tasks
    from . import trajectory as tr

    panda = robots.load("panda")
    q0 = tasks.reference_configuration(panda)[None]
    x0 = panda.fk(q0).position
    problem = tr.TrajectoryProblem(panda, T=4, terms={
        "smooth": tr.Smoothness(), "start": tr.JointTarget(knot=0, target=q0), "orient": tr.Orientation(),
        "via": tr.PositionTarget(knot=2, p=slice(0, 3)), "obstacle": tr.SphereObstacles(p=slice(3, 6))})
    p = torch.cat((x0, x0 + 0.05), 1)
    return problem, p


def warm_up(part: str) -> None:
    """Run (so compile, or load) the entry kernels of ``part``: ``"newton"`` (the Newton solve),
    ``"adapt"`` (Algorithm 1, the Hessian solves and the layer's backward)."""
    from . import engine as E
    from .derivatives import ACTIVE_TOL

    problem, p = _problem()
    form = problem.kernel_form(p)
    x0 = np.ascontiguousarray(problem.initial_guess(p).numpy())
    if part == "newton":
        E.newton_arrays(form, x0, form.targets, 1e-6, 2, False, 2.2e-16, ACTIVE_TOL)
        return
    E.hessian_solve(form, torch.from_numpy(x0), torch.zeros(1, x0[0].size, 1, dtype=torch.float64), "active",
                    ACTIVE_TOL)
    E.vjp(form, torch.from_numpy(x0), torch.zeros(x0.shape, dtype=torch.float64), "active", ACTIVE_TOL)
    E.Prepared(problem, form, p).algorithm1(x0, E.arrays(p), E.arrays(p + 0.01), np.array([1.0, 0.5]), 2, 1e-6,
                                            "min-cost", "ignore", "lu")


def compile_kernels(parallel: bool | None = None) -> None:
    """Compile every entry kernel (or load it from the cache), the two parts on two processes where
    ``parallel`` (default: where the machine has more than one core)."""
    parallel = (os.cpu_count() or 1) > 1 if parallel is None else parallel
    helper = None
    if parallel:
        code = "from torch_argmin import _compile; _compile.warm_up('adapt')"
        try:
            helper = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONWARNINGS="ignore"))
        except OSError:
            helper = None
    warm_up("newton")
    if helper is None:
        return
    try:
        helper.wait(timeout=600)
    except subprocess.TimeoutExpired:
        helper.kill()
