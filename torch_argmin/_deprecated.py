"""Names that moved, served from their new home with a ``DeprecationWarning``."""
from __future__ import annotations

import warnings


def moved_to_modes(module: str, names: tuple):
    """A module ``__getattr__`` that serves ``names`` from :mod:`torch_argmin.modes` (where every
    mode is named once) with a ``DeprecationWarning``, and raises ``AttributeError`` otherwise."""

    def __getattr__(name: str):
        if name in names:
            from . import modes

            warnings.warn(f"{module}.{name} is deprecated: use torch_argmin.modes.{name}", DeprecationWarning,
                          stacklevel=2)
            return getattr(modes, name)
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__
