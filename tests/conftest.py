"""Shared fixtures for the kinematics tests.

Robots are loaded once per test module: loading parses the URDF with yourdfpy, and the
pytorch-kinematics chain behind ``robot.pk_chain`` is built lazily and cached on the robot, so
reusing the same objects also avoids rebuilding it (the first build pays the slow import of
pytorch_kinematics).
"""
from __future__ import annotations

import pytest

import robots


@pytest.fixture(scope="module")
def panda():
    """The Panda arm (flange ``panda_link8``), float64 on the CPU."""
    return robots.load("panda")


@pytest.fixture(scope="module")
def all_robots():
    """Every robot of ``robots.available()``, float64 on the CPU, keyed by name."""
    return {name: robots.load(name) for name in robots.available()}
