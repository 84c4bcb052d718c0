"""Fixtures of the ``experiments`` tests: ``reference_run``, the tiny reproduction of
``_reproduction.RUN_ARGS``, run once per test run for every file that reads it."""
from __future__ import annotations

import pytest

from _helpers import shared_folder
from experiments import reproduce

from ._reproduction import run_args


@pytest.fixture(scope="session")
def reference_run(one_thread, tmp_path_factory):
    """One uninterrupted run with both bands and figures (``_reproduction.RUN_ARGS``), shared by
    the test files (and xdist workers) that read it; tests copy it, never change it."""
    def fill(folder):
        assert reproduce.main(run_args(folder / "out")) == 0

    return shared_folder(tmp_path_factory, "reference-run", fill) / "out"
