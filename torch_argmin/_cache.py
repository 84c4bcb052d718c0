"""Values a problem computes once and reuses: the joint terms' band for its weights, the compiled
engine's static arrays, ...

A :class:`Cache` belongs to its problem: the trajectory problems make one at construction
(``problem.cache``), their ``take`` copies share it (the rows of a batch a solver takes each step
reuse it) and ``to`` gives the copy a new one. :func:`of` gives any problem its cache without
writing to it: a problem without one gets one kept beside it (by weak reference, dropped with
the problem).
"""
from __future__ import annotations

import weakref

KEEP = 8  # entries kept per kind: weights being learnt change the keys every step; the newest few stay


class Cache:
    """Entries by kind and key, the newest :data:`KEEP` of each kind."""

    def __init__(self, keep: int = KEEP):
        self.keep = keep
        self._kinds: dict = {}

    def get(self, kind: str, key, make):
        """The entry ``key`` of ``kind``; ``make()`` computes it the first time."""
        entries = self._kinds.setdefault(kind, {})
        if key not in entries:
            if len(entries) >= self.keep:
                entries.pop(next(iter(entries)))
            entries[key] = make()
        return entries[key]


_BESIDE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def of(problem) -> Cache:
    """``problem.cache`` where it is a :class:`Cache`, else one kept beside the problem (a fresh
    one, not kept, for an object that cannot be weakly referenced)."""
    own = getattr(problem, "cache", None)
    if isinstance(own, Cache):
        return own
    try:
        return _BESIDE.setdefault(problem, Cache())
    except TypeError:
        return Cache()
