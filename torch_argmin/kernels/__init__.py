"""The compiled CPU kernels (numba) of trajectory problems: the evaluation of a table of terms,
the banded linear algebra, the batched Newton solve and Algorithm 1.

The kernels take plain arrays and scalars grouped in NamedTuples (:mod:`.layout`), never Python
objects; :mod:`torch_argmin.engine` builds them from a problem's
:class:`~torch_argmin.trajectory.KernelForm` and turns the outputs back into tensors. Which file
holds what:

============================  ====================================================================
:mod:`.layout`                the NamedTuples, the status and stop codes (``IntEnum``)
:mod:`.kinematics`            forward kinematics and its derivatives contracted with a gradient
:mod:`.terms`                 each compiled term kind's value, gradient and Hessian block
:mod:`.evaluate`              a problem's cost, gradient and blocks: the terms of a table summed
:mod:`.linalg`                banded Cholesky / LU, the damping ladder, the box QP
:mod:`.newton`                the Newton solve (and the Hessian solves of implicit differentiation)
:mod:`.algorithm1`            Algorithm 1
:mod:`.backward`              the implicit backward: the Hessian solve and the constants' partials
:mod:`._cache`                numba's cache keyed on all of these files (imported first by each)
============================  ====================================================================

The arithmetic is that of the torch engine (:mod:`torch_argmin._newton`), whose constants the
kernels take by name; every kernel is tested on its own against a numpy / scipy reference
(``tests/test_kernels.py``) and the engines are tested to reach the same optima.
"""
from __future__ import annotations

import importlib

# what the first calls compile: name -> module (``engine.cold_cache`` asks their caches)
ENTRY_KERNELS = {"newton_batch": "newton", "adapt_batch": "algorithm1", "hessian_solve_batch": "newton",
                 "vjp_batch": "backward"}


def __getattr__(name: str):
    """The entry kernels by name (importing this package needs no numba: :mod:`.layout` is numpy)."""
    if name in ENTRY_KERNELS:
        return getattr(importlib.import_module(f".{ENTRY_KERNELS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
