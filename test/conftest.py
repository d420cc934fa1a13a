"""Shared fixtures: paths to the real KITTI data shipped in data/, and DDS isolation for ROS tests.

Every test (and every process it starts) sees its own empty precision table: ``precision:=auto`` then follows the
hardware rule, whatever ``vift_bench`` measured on the machine (``vift_ros.engines.precision.table_path``).
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from vift_ros.processes import claim_domain, isolated_ros_env

os.environ['VIFT_ROS_PRECISION_TABLE'] = str(Path(tempfile.mkdtemp(prefix='vift_ros_tests_')) / 'precision.json')

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / 'data'


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """The repository root."""
    return REPO


@pytest.fixture(scope='session')
def kitti_root() -> Path:
    """KITTI layout with full IMU, poses and times of 00-10 (no 03), no images."""
    return DATA / 'kitti'


@pytest.fixture(scope='session')
def gray51_root() -> Path:
    """KITTI layout with frames 0-50 of 06 and 01: image_0, times, calib, poses, IMU rows 0-500."""
    return DATA / 'kitti_gray51'


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Give the test a DDS domain no other run on the machine uses (held for the test), with localhost-only
    discovery; child processes inherit it."""
    with claim_domain() as claim:
        for name, value in isolated_ros_env(claim.domain, {}).items():
            monkeypatch.setenv(name, value)
        monkeypatch.delenv('ROS_LOCALHOST_ONLY', raising=False)
        yield claim.domain


@pytest.fixture
def ros(ros_domain: int):
    """A spinning rclpy context on the test's own domain, with collecting subscribers (test/ros_harness.py)."""
    from ros_harness import Harness  # imports rclpy: only for the tests that use it

    harness = Harness()
    yield harness
    harness.close()
