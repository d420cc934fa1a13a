"""Behaviour pins: the inertial filter on 05/07/10, the fused VIO and the lite VIFT on real and rendered frames
give the trajectories of ``test/pinned/trajectories.json`` (``test/pinned/regenerate.py`` writes it)."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

PINNED = Path(__file__).resolve().parent / 'pinned'
_SPEC = importlib.util.spec_from_file_location('pinned_regenerate', PINNED / 'regenerate.py')
regenerate = importlib.util.module_from_spec(_SPEC)  # the generator is the one definition of every case
_SPEC.loader.exec_module(regenerate)

# |computed - pinned| <= SCALED_TOL * max|pinned| for each array: the float64 filter reproduces to rounding on any
# CPU; the float32 networks differ by ~1e-7 of their scale between AVX2 and AVX-512 kernels. A refactor that changes
# behaviour moves them by orders of magnitude more.
SCALED_TOL = {'inertial': 1e-9, 'fused': 1e-5, 'vift': 1e-5}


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
        expected = np.asarray(expected)
        atol = SCALED_TOL[case.split('/')[0]] * np.abs(expected).max()
        np.testing.assert_allclose(np.asarray(computed[case][key]), expected, rtol=0, atol=atol,
                                   err_msg=f'{case} {key}')
