"""numba's cache of the kernels is keyed on all of their sources (``torch_argmin.kernels._cache``):
numba compiles a kernel's callees into its cached code and judges freshness by the kernel's own
file only, so that an edit to a callee in another file would leave a stale kernel running."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytest.importorskip("numba")

from torch_argmin.kernels import _cache  # noqa: E402

CALLEE = "from numba import njit\n{install}\n\n@njit(cache=True)\ndef value():\n    return {value}\n"
CALLER = ("from numba import njit\n{install}\nfrom {pkg}.callee import value\n\n\n@njit(cache=True)\n"
          "def twice():\n    return 2.0 * value()\n")
INSTALL = "import os\nfrom torch_argmin.kernels import _cache\n_cache.install(os.path.dirname(__file__))"


def test_every_entry_kernel_is_stamped_by_the_hash_of_all_kernel_sources():
    import torch_argmin.kernels as K

    for name in K.ENTRY_KERNELS:
        cache = getattr(K, name)._cache
        assert cache._cache_file._source_stamp == _cache.sources_hash()
        assert isinstance(cache._impl.locator, _cache.KernelsLocator)


def _package(root, name, installed, value):
    pkg = root / name
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    install = INSTALL if installed else ""
    (pkg / "callee.py").write_text(CALLEE.format(install=install, value=value))
    (pkg / "caller.py").write_text(CALLER.format(install=install, pkg=name))


def _run(root, name) -> float:
    code = f"from {name}.caller import twice\nprint(twice())"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), *sys.path]))
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return float(out.stdout.split()[-1])


@pytest.mark.parametrize("installed, after_edit", [(True, 6.0), (False, 2.0)])
def test_an_edit_to_a_callee_in_another_file_is_seen(tmp_path, installed, after_edit):
    """With the folder installed, the caller's cached code is recompiled after the callee's file
    changes (6.0); without it numba's own stamp keeps the stale compilation (2.0: why the kernels
    need it)."""
    name = "k_installed" if installed else "k_plain"
    _package(tmp_path, name, installed, "1.0")
    assert _run(tmp_path, name) == 2.0
    assert _run(tmp_path, name) == 2.0  # from the cache
    (tmp_path / name / "callee.py").write_text(CALLEE.format(install=INSTALL if installed else "", value="3.0"))
    assert _run(tmp_path, name) == after_edit


def test_the_hash_covers_every_source_file(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 1\n")
    before = _cache.sources_hash.__wrapped__(str(tmp_path))
    (tmp_path / "b.py").write_text("y = 2\n")
    assert _cache.sources_hash.__wrapped__(str(tmp_path)) != before
