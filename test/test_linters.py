"""The ROS 2 Python linters, as ros2/demos packages carry them: ament_flake8 (setup.cfg [flake8], line length 120)
and ament_pep257 (the ament convention with setup.cfg [pydocstyle]'s additions) over every Python file."""
from __future__ import annotations

import configparser
from pathlib import Path

import pytest
from ament_flake8.main import main_with_errors
from ament_pep257.main import main as pep257_main

REPO = Path(__file__).resolve().parents[1]
PATHS = [str(REPO / name) for name in ('vift_ros', 'analysis', 'tools', 'test', 'launch', 'bench', 'setup.py')]


@pytest.mark.flake8
def test_flake8() -> None:
    rc, errors = main_with_errors(argv=['--config', str(REPO / 'setup.cfg'), *PATHS])
    assert rc == 0, f'{len(errors)} flake8 errors:\n' + '\n'.join(errors)


@pytest.mark.pep257
def test_pep257() -> None:
    config = configparser.ConfigParser()
    config.read(REPO / 'setup.cfg')
    ignore = config['pydocstyle']['add-ignore'].split(',')
    assert pep257_main(argv=[*PATHS, '--add-ignore', *ignore]) == 0, 'pep257 errors (printed above)'
