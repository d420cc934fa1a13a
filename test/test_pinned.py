"""Behaviour pins: the inertial filter on 05/07/10, the fused VIO and the lite VIFT on real and rendered frames
give the trajectories of ``test/pinned/trajectories.json`` (``test/pinned/regenerate.py`` writes it)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

PINNED = Path(__file__).resolve().parent / 'pinned'
sys.path.insert(0, str(PINNED))
import regenerate  # noqa: E402 - the generator is the one definition of every case

RTOL, ATOL = 1e-9, 1e-12


@pytest.fixture(scope='module')
def pinned() -> dict:
    return json.loads((PINNED / 'trajectories.json').read_text())


@pytest.fixture(scope='module')
def computed(pinned, tmp_path_factory) -> dict:
    assert pinned['render'] == json.loads(json.dumps(regenerate.RENDER))
    return regenerate.all_cases(regenerate.render_world(tmp_path_factory.mktemp('pinned') / 'kitti'))


def test_every_pinned_case_is_computed(pinned, computed) -> None:
    assert sorted(computed) == sorted(pinned['cases'])


@pytest.mark.parametrize('case', ['inertial/05', 'inertial/07', 'inertial/10', 'fused/kitti_gray51/06',
                                  'fused/kitti_gray51/01', 'vift/kitti_gray51/06', 'vift/kitti_gray51/01',
                                  'fused/rendered/05', 'vift/rendered/05'])
def test_trajectory_equals_the_pinned_one(pinned, computed, case) -> None:
    for key, expected in pinned['cases'][case].items():
        np.testing.assert_allclose(np.asarray(computed[case][key]), np.asarray(expected), rtol=RTOL, atol=ATOL,
                                   err_msg=f'{case} {key}')
