"""The settings of :func:`torch_argmin.solve`, checked once at the boundary for every method.

``check(method, tol, max_iters, options, engine, hessian)`` is what ``solve`` and ``ArgminLayer``
both run (the layer at construction). Per method, ``options``:

- ``"newton"`` takes none (its settings are ``tol``, ``max_iters``, ``hessian``, ``engine``): a
  non-empty dict is refused rather than ignored; with ``hessian="matrix-free"`` (its Newton-CG)
  it takes ``cg_max_iters``;
- ``"slsqp"`` / ``"lbfgsb"`` take SciPy's options of that method, the names and types read from
  SciPy's own documentation of them (``scipy.optimize.show_options``); ``maxiter`` is
  ``max_iters``'s other name;
- ``"ipopt"`` takes IPOPT's options in CasADi's naming (``"ipopt.tol"``, or nested as
  ``{"ipopt": {"tol": ...}}``) and CasADi's own (``"jit"``, ...), checked by CasADi and IPOPT on a
  two-variable problem (see :func:`torch_argmin.ipopt.check_options`); ``"ipopt.max_iter"`` is
  ``max_iters``'s other name.

The user's value overrides the baseline's default; ``max_iters`` and its other name given with
different values is an error. Every error is a ``ValueError`` naming the option.
"""
from __future__ import annotations

import functools
import math
import numbers
import re

from . import _checks, modes

# the iteration limit's name among each method's own options
ITERATION_OPTION = {"slsqp": "maxiter", "lbfgsb": "maxiter", "ipopt": "ipopt.max_iter"}
DEFAULT_MAX_ITERS = {"newton": 100, "ipopt": 3000, "slsqp": 600, "lbfgsb": 600}


def check(method="newton", tol=None, max_iters=None, options=None, engine="auto", hessian="auto"):
    """Validate the settings of a solve; returns ``(max_iters, options)`` resolved: the iteration
    limit (``max_iters``, else the method's option of that meaning, else the method's default)
    and the method's options as a flat dict (``{}`` for none)."""
    _checks.choice("method", method, modes.METHODS)
    _checks.choice("hessian", hessian, modes.HESSIANS)
    _checks.choice("engine", engine, modes.ENGINES)
    if engine == "compiled" and method != "newton":
        raise ValueError(f"engine: 'compiled' runs method='newton' only, got method={method!r}")
    if hessian != "auto" and method != "newton":  # IPOPT and SciPy build their own (or none): not ignored silently
        raise ValueError(f"hessian: {hessian!r} chooses the Newton solver's Hessian; method={method!r} takes none "
                         "(leave hessian='auto')")
    if tol is not None:
        _checks.tolerance("tol", tol)
    if max_iters is not None:
        _checks.count("max_iters", max_iters)
    if options is None:
        options = {}
    if not isinstance(options, dict):
        raise ValueError(f"options: expected a dict of solver options, got {type(options).__name__}")
    bad = [k for k in options if not isinstance(k, str)]
    if bad:
        raise ValueError(f"options: expected option names as strings, got {bad[0]!r}")
    if method == "newton":
        return (DEFAULT_MAX_ITERS["newton"] if max_iters is None else max_iters), _newton_options(options, hessian)
    if method == "ipopt":
        from . import ipopt

        options = ipopt.check_options(options)
    else:
        options = scipy_options(method, options)
    return _iteration_limit(method, max_iters, options), options


def _newton_options(options: dict, hessian) -> dict:
    """Newton's options: none, but ``cg_max_iters`` (an int >= 1: CG steps per Newton step) with
    ``hessian="matrix-free"`` (its Newton-CG)."""
    takes = ("cg_max_iters",) if hessian == "matrix-free" else ()
    unknown = sorted(set(options) - set(takes))
    if unknown:
        also = " and, with hessian='matrix-free', cg_max_iters" if hessian != "matrix-free" else ""
        raise ValueError(f"options: method='newton' takes no solver options (its settings are tol, max_iters, hessian "
                         f"and engine{also}), got {unknown}")
    if "cg_max_iters" in options:
        value = options["cg_max_iters"]
        if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"options['cg_max_iters']: expected an int >= 1, got {value!r}")
    return dict(options)


def _iteration_limit(method, max_iters, options) -> int:
    name = ITERATION_OPTION[method]
    if name not in options:
        return DEFAULT_MAX_ITERS[method] if max_iters is None else max_iters
    given = options.pop(name)
    if not (isinstance(given, numbers.Integral) and not isinstance(given, bool) and given >= 0):
        raise ValueError(f"options[{name!r}]: expected an int >= 0, got {given!r}")
    if max_iters is not None and max_iters != given:
        raise ValueError(f"options[{name!r}]: {given} disagrees with max_iters={max_iters} (the same "
                         f"limit); give one of them")
    return int(given)


@functools.lru_cache(maxsize=None)
def scipy_option_types(method: str) -> dict:
    """SciPy's options of ``method`` ("slsqp" or "lbfgsb") -> their documented type, as SciPy's
    ``show_options`` writes them (``"float"``, ``"int, optional"``, ``"None or int"``, ...)."""
    from scipy.optimize import show_options

    text = show_options("minimize", "SLSQP" if method == "slsqp" else "L-BFGS-B", disp=False)
    text = text.split("\nReturns\n")[0]
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^(\w+) : (.+)$", text, re.M)}


def scipy_options(method: str, options: dict) -> dict:
    """``options`` checked against SciPy's documented options of ``method``: names, and the types
    SciPy documents as numbers or booleans."""
    known = scipy_option_types(method)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"options: method={method!r} takes SciPy's options {sorted(known)}, got {unknown}")
    for name, value in options.items():
        _value_of_type(f"options[{name!r}]", value, known[name])
    return dict(options)


def _value_of_type(name: str, value, documented: str) -> None:
    """Check the types SciPy documents plainly: ``bool``, ``float`` and ``int`` first in the
    documented type (None where it says ``optional`` or ``None or``)."""
    kinds = [k.strip() for k in re.split(r",|\bor\b", documented) if k.strip()]
    if value is None and ("None" in kinds or "optional" in kinds):
        return
    integer = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if kinds == ["bool"]:
        ok, expected = isinstance(value, bool), "True or False"
    elif kinds[0] == "float" and "ndarray" not in documented:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
        expected = "a finite number"
    elif kinds[0] == "int" and "callable" not in documented:
        ok, expected = integer, "an int"
    else:
        return
    if not ok:
        raise ValueError(f"{name}: expected {expected} (SciPy documents it as {documented!r}), got {value!r}")
