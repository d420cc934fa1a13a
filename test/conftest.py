"""Shared fixtures: paths to the real KITTI data shipped in data/, and DDS isolation for ROS tests."""
from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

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
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """Give the test its own DDS domain with localhost-only discovery; child processes inherit it."""
    domain = random.Random(os.getpid() ^ id(monkeypatch)).randint(100, 230)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.delenv('ROS_LOCALHOST_ONLY', raising=False)
    monkeypatch.setenv('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    return domain
