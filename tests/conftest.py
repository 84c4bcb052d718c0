"""Shared fixtures of the whole suite.

- ``one_thread``: torch on one thread for the whole run (autouse).
- ``panda``, ``all_robots``: robots loaded once per test module: loading parses the URDF with
  yourdfpy, and the pytorch-kinematics chain behind ``robot.pk_chain`` is built lazily and cached on
  the robot, so reusing the same objects also avoids rebuilding it (the first build pays the slow
  import of pytorch_kinematics).
- ``priors``: the Panda priors of the ``test_adapt_*.py`` files (``_adapt_helpers.py``), solved
  once per test run.
- :func:`shared_folder`: a folder filled once per test run and shared by every pytest-xdist worker,
  for fixtures that are expensive to compute and used by several test files (the suite runs with
  ``--dist loadfile``: a module-scoped fixture is computed once per file, a session-scoped one once
  per worker).
"""
from __future__ import annotations

import os
import shutil

import pytest
import torch
from filelock import FileLock

import robots


def shared_folder(tmp_path_factory, name: str, fill):
    """The folder ``name``, filled by ``fill(folder)`` once per test run: the first pytest-xdist
    worker to ask fills it (the others wait for it, under a file lock) and every worker gets the same
    folder. Without workers (``-n 0``), a fresh temporary folder filled at once. Users read it,
    never change it (copy it first)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        folder = tmp_path_factory.mktemp(name)
        fill(folder)
        return folder
    folder = tmp_path_factory.getbasetemp().parent / name  # the run's temporary folder, shared by its workers
    with FileLock(str(folder) + ".lock"):
        if not (folder / ".done").is_file():
            if folder.exists():  # a worker that failed to fill it
                shutil.rmtree(folder)
            folder.mkdir()
            fill(folder)
            (folder / ".done").touch()
    return folder


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """Torch on one thread for the whole suite: the tiny batched factorisations here run 10-100x
    slower with a second intra-op thread on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def panda():
    """The Panda arm (flange ``panda_link8``), float64 on the CPU."""
    return robots.load("panda")


@pytest.fixture(scope="module")
def all_robots():
    """Every robot of ``robots.available()``, float64 on the CPU, keyed by name."""
    return {name: robots.load(name) for name in robots.available()}


@pytest.fixture(scope="session")
def priors(tmp_path_factory, one_thread):
    """``{benchmark: Prior}``: B = 4 Panda prior optima per benchmark, T = 10 (``_adapt_helpers``),
    solved once per test run and shared by the ``test_adapt_*.py`` files."""
    from _adapt_helpers import load_priors, save_priors

    robot = robots.load("panda")
    folder = shared_folder(tmp_path_factory, "adapt-priors", lambda f: save_priors(robot, f / "priors.pt"))
    return load_priors(robot, folder / "priors.pt")
