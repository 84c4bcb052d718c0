"""A problem's ``terms`` (or a preset's ``weights`` / ``context``) as a dict whose assigned entries
are checked and honoured (:class:`_Entries`)."""
from __future__ import annotations

import weakref

_ENTRIES = ("weights", "context", "terms")


class _Entries(dict):
    """A problem's ``terms`` (or a preset's ``weights`` / ``context``): a dict whose assigned entries
    are checked as the constructor checks them and honoured (never silently ignored); its names are
    fixed. Holds its problem by weak reference."""

    def __init__(self, owner, kind: str, entries: dict):
        super().__init__(entries)
        self._owner, self._kind = weakref.ref(owner), kind

    def __setitem__(self, name, value):
        owner = self._owner()
        if owner is None:
            return super().__setitem__(name, value)
        super().__setitem__(name, owner._set_entry(self._kind, name, value))
        owner._rebuild()

    def update(self, *args, **kwargs):
        for name, value in dict(*args, **kwargs).items():
            self[name] = value

    def __ior__(self, other):
        self.update(other)
        return self

    def _fixed(self, *args, **kwargs):
        raise TypeError(f"{self._kind}: the names of a problem's {self._kind} are fixed; assign an entry "
                        f"(problem.{self._kind}[name] = value) or build a new problem")

    __delitem__ = pop = popitem = clear = setdefault = _fixed

    def __copy__(self):
        return dict(self)

    def __reduce__(self):
        return (dict, (dict(self),))
