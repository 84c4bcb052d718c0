"""IPOPT through CasADi: the re-solve a robotics user would reach for, as a baseline.

``solve(problem, p, xi0, method="ipopt")`` runs this. The paper's three trajectory problems are
written as CasADi expressions (SX, so IPOPT gets the exact Hessian by automatic differentiation)
from the robot's folded chain (:meth:`robots.Robot.folded_chain`, the same URDF data as the fast
FK) and the problem's weights, targets and bounds. One NLP is built per problem structure (class,
robot, T, weights, targets, via way-point) and cached; ``p`` and the context (start
configuration, fixed end-effector points) are its parameters, so a batch reuses it.

Settings (chosen so that IPOPT stops at the optimum Newton reaches, and warm starts as a user
would): exact Hessian, MUMPS, ``tol`` 1e-10, ``dual_inf_tol`` 1e-8 (IPOPT's unscaled gradient
test; its default of 1 stops far too early here) and ``compl_inf_tol`` 1e-8 (the unscaled
complementarity of the bound multipliers; default 1e-4), warm start from ``xi0`` with
the bound multipliers estimated from the gradient there (``-g`` on variables at a bound),
``mu_init`` 1e-6 and all warm-start pushes 1e-9. Needs the ``baselines`` extra
(``pip install -e '.[baselines]'``). The statuses "Solved_To_Acceptable_Level" and
"Search_Direction_Becomes_Too_Small" are reported as converged (IPOPT's own message is kept in
``info["messages"]``).
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import sys
import tempfile
import threading
import time

import numpy as np
import torch

from . import protocols as P
from .trajectory.symbolic import Symbolic, chain_frames

_CACHE: dict = {}
# IPOPT's returns that mean "no further progress possible at this tolerance": with tol 1e-10 it
# says so at the optimum (its cost agrees with Newton's to ~1e-12 there), so they count as converged
_AT_OPTIMUM = ("Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small")

OPTIONS = {
    "ipopt.hessian_approximation": "exact",
    "ipopt.linear_solver": "mumps",
    "ipopt.tol": 1e-10,
    "ipopt.dual_inf_tol": 1e-8,
    "ipopt.compl_inf_tol": 1e-8,
    "ipopt.mu_init": 1e-6,
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-9,
    "ipopt.warm_start_bound_frac": 1e-9,
    "ipopt.warm_start_slack_bound_push": 1e-9,
    "ipopt.warm_start_slack_bound_frac": 1e-9,
    "ipopt.warm_start_mult_bound_push": 1e-9,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
}

# CasADi's compiled functions (cost, gradient and Hessian as generated C, built with the system's
# C compiler; ``solve(..., method="ipopt", options=JIT)``): measured here on the via-point
# problem, T = 50, 1.1 ms an IPOPT iteration against 2.9 ms interpreted, after ~45 s of
# compilation per problem structure (the flags: -O1; -O3 compiles longer for little more)
JIT = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}}


_JIT_DIRECTORY: list = []
_CWD_LOCK = threading.Lock()


def jit_directory() -> str:
    """Where CasADi's JIT writes its C files and libraries, unless the caller gives
    ``jit_options["directory"]``: a folder of this process under the system's temporary folder,
    removed at exit. (CasADi writes the generated C into the current directory whatever its
    options say, and a killed process left it there: the solvers are built from this folder, one
    build at a time; while a JIT build compiles, the process's working directory is this folder,
    which other threads resolving relative paths then see.)"""
    if not _JIT_DIRECTORY:
        import atexit
        import shutil

        folder = tempfile.mkdtemp(prefix="torch_argmin-casadi-jit-")

        def remove():  # the solvers first (CasADi removes its files, by relative names), then the rest
            with _building_in(folder):
                _CACHE.clear()
                import gc

                gc.collect()
            shutil.rmtree(folder, ignore_errors=True)

        atexit.register(remove)
        _JIT_DIRECTORY.append(folder)
    return _JIT_DIRECTORY[0]


@contextlib.contextmanager
def _building_in(folder: str | None):
    """The current directory is ``folder`` inside (nothing changes for None); one thread at a time."""
    if folder is None:
        yield
        return
    with _CWD_LOCK:
        here = os.getcwd()
        os.chdir(folder)
        try:
            yield
        finally:
            os.chdir(here)


def jit_available() -> bool:
    """Whether CasADi's JIT can build here (a C compiler on the PATH)."""
    import shutil

    return any(shutil.which(c) for c in ("gcc", "cc", "clang"))


# for a start without multipliers (a straight line, say): IPOPT's own defaults for the barrier
# start and no warm start, over OPTIONS (``solve(..., method="ipopt", options=COLD_START)``)
COLD_START = {"ipopt.mu_init": 0.1, "ipopt.warm_start_init_point": "no"}


def _casadi():
    try:
        import casadi
    except ImportError:
        raise ValueError("method: 'ipopt' needs CasADi, the optional 'baselines' extra: "
                         "pip install -e '.[baselines]' (or pip install casadi)") from None
    return casadi


def check_options(options: dict) -> dict:
    """The user's IPOPT ``options`` as one flat dict (``{"ipopt": {"tol": t}}`` becomes
    ``{"ipopt.tol": t}``), checked by CasADi and IPOPT themselves on a two-variable problem with
    :data:`OPTIONS` under them, before any work: an unknown name, a value of the wrong type or one
    IPOPT refuses is a ``ValueError`` naming the option and saying what CasADi or IPOPT said.
    (``jit`` is taken as False for the check, so nothing is compiled.)"""
    flat = {}
    for name, value in options.items():
        if name == "ipopt" and isinstance(value, dict):
            flat.update({f"ipopt.{k}": v for k, v in value.items()})
        else:
            flat[name] = value
    key = repr(sorted(flat.items(), key=lambda kv: kv[0]))
    if key in _CHECKED:
        return dict(flat)
    together = _refusal(flat)
    if together is not None:
        for name, value in flat.items():  # the first option refused on its own is the one to name
            said = _refusal({name: value})
            if said is not None:
                raise ValueError(f"options[{name!r}]: {said}, got {value!r}")
        raise ValueError(f"options: CasADi refuses these options together: {together}")
    _CHECKED.add(key)
    return dict(flat)


_CHECKED: set = set()


def _refusal(options: dict) -> str | None:
    """What CasADi / IPOPT say against ``options`` over :data:`OPTIONS` (None: accepted)."""
    ca = _casadi()
    x = ca.SX.sym("x", 2)
    trial = dict(OPTIONS, **options)
    if trial.get("jit"):
        trial["jit"] = False
    # IPOPT writes the documentation of a refused value through CasADi to Python's sys.stdout (or,
    # without CasADi's redirection, to C's): keep it for the message, show nothing
    sys.stdout.flush()
    out = os.dup(1)
    with tempfile.TemporaryFile(mode="w+") as printed, contextlib.redirect_stdout(io.StringIO()) as echoed:
        os.dup2(printed.fileno(), 1)
        try:
            ca.nlpsol("check_options", "ipopt", {"x": x, "f": ca.sumsqr(x)}, trial)
            said = None
        except RuntimeError as e:
            said = str(e)
        finally:
            _flush_c_stdout()  # (C's stdout is buffered: flush it while it still goes to the file)
            os.dup2(out, 1)
            os.close(out)
        printed.seek(0)
        text = printed.read() + echoed.getvalue()
    if said is None:
        return None
    for test, kind in _EXPECTED.items():
        if f'"{test}()" failed' in said:
            return f"expected {kind}"
    said = re.sub(r"\.\.\./\S+:\d+:\s*|Error calling \w+::\w+ for 'check_options':\s*|Assertion \"[^\"]*\" failed:\s*",
                  "", said + " " + text)
    said = " ".join(said.split())
    if "Did you mean" in said:  # CasADi's suggestions: their names only
        said = said.split(" Did you mean")[0] + " (IPOPT's own options are named 'ipopt.<name>'; near: " + \
            ", ".join(re.findall(r'> "(\w+)"', said)) + ")"
    return said[:600]


def _flush_c_stdout() -> None:
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to ask: IPOPT's text may then reach the terminal
        pass


_EXPECTED = {"is_double": "a number", "is_int": "an int", "is_string": "a string", "is_bool": "True or False"}


def fk(ca, chain, q):
    """End-link position ``(3, 1)`` and rotation ``(3, 3)`` of the folded chain at ``q`` (CasADi)."""
    _, pos, rot = chain_frames(ca, chain, q)
    return pos, rot


def _key(problem):
    """The solver's structure and constants by value: the problem's class, the robot's kinematics
    (never ``id(robot)``: a freed robot's id is reused), its terms' values (the problem's
    ``static_key`` without the bounds, which the solver takes at each call) and the constants' widths."""
    robot = problem.robot
    chain = robot.folded_chain()
    kinematics = tuple(np.asarray(a, dtype=np.float64).tobytes() for a in (chain.k, chain.u, chain.w, chain.tail,
                                                                           chain.revolute))
    terms = tuple((k, t.key(targets=False)) for k, t in problem.terms.items())  # constant targets: parameters
    return (type(problem).__name__, getattr(robot, "name", None), kinematics, getattr(robot, "ee_link", None),
            problem.T, problem.dof, terms, tuple(problem.context_sizes().items()))


def check_problem(problem, offers: P.Offers | None = None) -> None:
    """A ``ValueError`` naming ``method`` where ``problem`` has no CasADi form: a trajectory problem
    (``symbolic_cost``, ``context_sizes``) whose cost is the library's (``library_cost``;
    :attr:`~torch_argmin.protocols.Offers.casadi`)."""
    if not (P.offers(problem) if offers is None else offers).casadi:
        raise ValueError("method: 'ipopt' needs a problem with a CasADi form (a TrajectoryProblem or one of its "
                         f"presets, the cost not redefined), got {type(problem).__name__}")


def symbolic_cost(ca, problem, x, p, context: dict):
    """The problem's cost as a CasADi expression: ``x (T, d)``, ``p (m, 1)`` and the constant
    targets (name -> column) symbolic; the terms' own CasADi forms
    (:meth:`~torch_argmin.trajectory.TrajectoryProblem.symbolic_cost`)."""
    return problem.symbolic_cost(ca, Symbolic(ca, problem, x, p, context))


def _build(problem, max_iters: int = 3000, options: dict | None = None):
    """(solver, cost function, names) for the problem's structure and options, cached.
    ``options``: IPOPT options over :data:`OPTIONS` (CasADi names, e.g. ``"ipopt.tol"``)."""
    opts = {**OPTIONS, "ipopt.max_iter": int(max_iters), **(options or {})}  # the user's value wins
    key = _key(problem) + (tuple(sorted((k, str(v)) for k, v in opts.items())),)
    if key in _CACHE:
        return _CACHE[key]
    if opts.get("jit"):  # CasADi's generated C and its objects in a folder of ours, not the caller's
        jit_options = dict(opts.get("jit_options") or {})
        opts["jit_options"] = jit_options
    ca = _casadi()
    check_problem(problem)
    sizes = problem.context_sizes()
    names = list(sizes)
    T, d, m = problem.T, problem.dof, problem.param_dim
    xv = ca.SX.sym("xi", T * d)
    x = ca.reshape(xv, d, T).T  # time-major: x[t, j] = xi[t * d + j]
    p = ca.SX.sym("p", m)
    ctx = {n: ca.SX.sym(n, sizes[n]) for n in names}
    f = symbolic_cost(ca, problem, x, p, ctx)
    params = ca.vertcat(p, *[ctx[n] for n in names])
    with _building_in(jit_directory() if opts.get("jit") and "directory" not in opts["jit_options"] else None):
        solver = ca.nlpsol("ipopt_" + key[0], "ipopt", {"x": xv, "p": params, "f": f}, opts)
    cost = ca.Function("cost", [xv, params], [f, ca.gradient(f, xv)])
    _CACHE[key] = (solver, cost, names)
    return _CACHE[key]


def cost_and_gradient(problem, xi: torch.Tensor, p: torch.Tensor):
    """The CasADi cost ``(B,)`` and gradient ``(B, T, d)`` (float64), for checking the
    expressions against the torch ones."""
    _, fn, names = _build(problem)
    vals, grads = [], []
    for i in range(xi.shape[0]):
        par = _params(problem, p, names, i)
        fv, gv = fn(xi[i].detach().cpu().double().numpy().reshape(-1), par)
        vals.append(float(fv))
        grads.append(np.asarray(gv).reshape(xi.shape[1:]))
    return torch.tensor(vals, dtype=torch.float64), torch.from_numpy(np.stack(grads))


def _params(problem, p, names, i):
    cols = [p[i].detach().cpu().double().numpy()]
    constants = problem.symbolic_constants()
    for n in names:
        v = constants[n]
        cols.append(v[i if v.shape[0] > 1 else 0].detach().cpu().double().numpy())
    return np.concatenate(cols)


def solve_batch(problem, p, xi, lo, hi, max_iters: int, options: dict):
    """IPOPT on every problem of the batch, one at a time, warm-started at ``xi``.

    The bound-multiplier estimate comes from the cost's gradient at ``xi``, and the solutions'
    costs and gradients (for their projected gradient and active set) from the same CasADi
    function (cost and gradient in one call, float64 NumPy): no torch autograd around IPOPT.
    Returns the solutions ``(B, T, d)``, iterations, statuses, per problem IPOPT's wall time (the
    solver call, without building the NLP) and messages, and the solutions' costs ``(B,)`` and
    gradients ``(B, T, d)`` (in ``xi``'s dtype and device)."""
    solver, fn, names = _build(problem, max_iters, options)
    b = xi.shape[0]
    shape = xi.shape[1:]
    lo_np = lo.expand(shape).reshape(-1).cpu().double().numpy()
    hi_np = hi.expand(shape).reshape(-1).cpu().double().numpy()
    out, cost, grad = np.empty((b,) + tuple(shape)), np.empty(b), np.empty((b,) + tuple(shape))
    iters, status, seconds, messages = [], [], [], []
    xi_np = xi.detach().cpu().double().numpy().reshape(b, -1)
    for i in range(b):
        par = _params(problem, p, names, i)
        on = (xi_np[i] <= lo_np) | (xi_np[i] >= hi_np)
        lam = np.zeros_like(xi_np[i])
        if on.any():  # a start at a bound: its multipliers from the gradient there (else they are zero)
            g0 = np.asarray(fn(xi_np[i], par)[1]).reshape(-1)
            at_bound = (xi_np[i] <= lo_np) & (g0 > 0) | (xi_np[i] >= hi_np) & (g0 < 0)
            lam = np.where(at_bound, -g0, 0.0)
        args = dict(x0=xi_np[i], p=par, lbx=lo_np, ubx=hi_np, lam_x0=lam)
        t0 = time.perf_counter()
        sol = solver(**args)
        seconds.append(time.perf_counter() - t0)
        st = solver.stats()
        x = np.minimum(np.maximum(np.asarray(sol["x"]).reshape(-1), lo_np), hi_np)
        out[i] = x.reshape(shape)
        fv, gv = fn(x, par)
        cost[i], grad[i] = float(fv), np.asarray(gv).reshape(shape)
        iters.append(int(st.get("iter_count", 0)))
        ret = st.get("return_status", "")
        messages.append(ret)
        status.append("converged" if st.get("success", False) or ret in _AT_OPTIMUM else
                      "max_iters" if ret == "Maximum_Iterations_Exceeded" else "failed")
    t = lambda a: torch.from_numpy(a).to(dtype=xi.dtype, device=xi.device)  # noqa: E731
    return t(out), iters, status, seconds, messages, t(cost), t(grad)
