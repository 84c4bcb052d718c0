"""numba's cache for the kernels, keyed on all of their sources.

numba caches each ``@njit(cache=True)`` function with the code of every kernel it calls compiled
in, and judges the cache fresh by the stamp of the function's own file. The kernels span several
files of this folder, so an edit to a callee in one file would leave its callers' cached code
stale in the others. :class:`KernelsLocator` stamps every kernel's cache with one hash of all the
sources of this folder instead: an edit anywhere recompiles every kernel that could contain it.
It is put first in numba's list of cache locators and answers for the files of this folder only
(numba's own locators serve every other file, unchanged). The cache goes where numba's would:
``NUMBA_CACHE_DIR`` if set, else this folder's ``__pycache__`` if writable, else the user's cache
folder.

Every kernel module imports this one before its first ``@njit`` (the import installs it).
"""
from __future__ import annotations

import functools
import hashlib
import os

from numba import njit
from numba.core import caching, config

HERE = os.path.dirname(os.path.abspath(__file__))
_FOLDERS: set = set()  # the folders whose kernels are stamped by their folder's hash (install)


@functools.lru_cache(maxsize=None)
def sources_hash(folder: str = HERE) -> str:
    """sha256 of the names and bytes of every ``.py`` file of ``folder``, in name order (read once per
    process: an edit is seen by the next process, as numba's own stamps are)."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        if name.endswith(".py"):
            h.update(name.encode())
            with open(os.path.join(folder, name), "rb") as f:
                h.update(f.read())
    return h.hexdigest()


class KernelsLocator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
    """A cache locator for the functions of the installed folders, stamped by :func:`sources_hash`."""

    def __init__(self, py_func, py_file, path):
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._cache_path = path
        self._folder = os.path.dirname(os.path.abspath(py_file))

    def get_cache_path(self):
        return self._cache_path

    def get_source_stamp(self):
        return sources_hash(self._folder)

    @classmethod
    def from_function(cls, py_func, py_file):
        folder = os.path.dirname(os.path.abspath(py_file))
        if folder not in _FOLDERS:
            return None
        for path in _candidates(folder):
            self = cls(py_func, py_file, path)
            try:
                self.ensure_cache_path()
            except OSError:
                continue
            return self
        return None


def _candidates(folder: str):
    name = "kernels-" + hashlib.sha256(folder.encode()).hexdigest()[:12]
    if config.CACHE_DIR:
        yield os.path.join(config.CACHE_DIR, name)
    yield os.path.join(folder, "__pycache__")
    from numba.misc.appdirs import AppDirs

    yield os.path.join(AppDirs(appname="numba", appauthor=False).user_cache_dir, name)


def install(folder: str = HERE) -> None:
    """Stamp the kernels of ``folder`` by its sources' hash: :class:`KernelsLocator` first among numba's
    cache locators (once), answering for ``folder``."""
    _FOLDERS.add(os.path.dirname(os.path.join(os.path.abspath(folder), "")))
    classes = caching.CacheImpl._locator_classes
    if KernelsLocator not in classes:
        classes.insert(0, KernelsLocator)


install()


# The kernels' compilation settings, defined once: cached (stamped by the hash above), numpy's error
# model (a division by zero gives inf or NaN, which the kernels report as nonfinite, instead of
# Python's exception, whose raising code would be compiled into every kernel: a third of the cold
# compile), and the entry kernels without the GIL (the engine runs slices of a batch on threads).
kernel = njit(cache=True, error_model="numpy")
entry = njit(cache=True, error_model="numpy", nogil=True)
# A step of one kernel's loop (called from that kernel only): inlined into it by numba, so that it is
# not compiled and optimised on its own with everything it calls (numba optimises each kernel's code
# with its callees' linked in: a chain of small kernels re-optimises the same code at every link).
step = njit(cache=True, error_model="numpy", inline="always")
