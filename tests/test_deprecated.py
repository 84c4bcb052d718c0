"""Names that moved keep working with a DeprecationWarning naming their new home."""
from __future__ import annotations

import importlib

import pytest

from torch_argmin import modes

MOVED = [("torch_argmin.solve", "METHODS"), ("torch_argmin.solve", "STATUSES"), ("torch_argmin.adapt", "SELECT"),
         ("torch_argmin.adapt", "STOP_REASONS"), ("torch_argmin.implicit", "BOUNDS"),
         ("torch_argmin.implicit", "LINEAR_SOLVERS"), ("torch_argmin.engine", "ENGINES")]


@pytest.mark.parametrize("module,name", MOVED)
def test_a_moved_mode_name_warns_and_is_the_modes_one(module, name):
    mod = importlib.import_module(module)
    with pytest.warns(DeprecationWarning, match=rf"{module}\.{name} is deprecated: use torch_argmin\.modes\.{name}"):
        value = getattr(mod, name)
    assert value == getattr(modes, name)


def test_an_unknown_name_is_still_an_attribute_error():
    with pytest.raises(AttributeError, match="has no attribute 'NOPE'"):
        importlib.import_module("torch_argmin.solve").NOPE
