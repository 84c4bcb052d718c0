"""Shared fixtures for the kinematics tests.

Robots are loaded once per test module: loading parses the URDF with yourdfpy, and the
pytorch-kinematics chain behind ``robot.pk_chain`` is built lazily and cached on the robot, so
reusing the same objects also avoids rebuilding it (the first build pays the slow import of
pytorch_kinematics).
"""
from __future__ import annotations

import pytest
import torch

import robots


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
