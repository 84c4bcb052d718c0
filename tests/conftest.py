"""Shared fixtures of the whole suite.

- ``one_thread``: torch on one thread for the whole run (autouse).
- ``panda``, ``all_robots``: robots loaded once per test module: loading parses the URDF with
  yourdfpy, and the pytorch-kinematics chain behind ``robot.pk_chain`` is built lazily and cached on
  the robot, so reusing the same objects also avoids rebuilding it (the first build pays the slow
  import of pytorch_kinematics).
- ``adapt_priors``: the Panda priors of the ``test_adapt_*.py`` files (``_adapt_helpers.py``), solved
  once per test run.

Fixtures that are expensive and used by several test files are session-scoped over
``_helpers.shared_folder`` (the suite runs with ``--dist loadfile``: a module-scoped fixture is
computed once per file, a session-scoped one once per worker, a shared folder once per run).
"""
from __future__ import annotations

import pytest
import torch

import robots
from _helpers import shared_folder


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
def adapt_priors(tmp_path_factory, one_thread):
    """``{benchmark: Prior}``: B = 4 Panda prior optima per benchmark, T = 10 (``_adapt_helpers``),
    solved once per test run and shared by the ``test_adapt_*.py`` files."""
    from _adapt_helpers import load_priors, save_priors

    robot = robots.load("panda")
    folder = shared_folder(tmp_path_factory, "adapt-priors", lambda f: save_priors(robot, f / "priors.pt"))
    return load_priors(robot, folder / "priors.pt")
