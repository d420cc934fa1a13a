"""make_engine: one streaming protocol for VIFT (StreamingVIO) and the packaged inertial filter (InertialOdometry)."""
from __future__ import annotations

import numpy as np
import pytest

from vift_ros.checkpoints import load_model
from vift_ros.engines.inertial import InertialOdometry
from vift_ros.engines.vift import StreamingVIO
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.pipeline.setup import make_engine


def _rows(k: int) -> np.ndarray:
    rows = np.zeros((11, 6))
    rows[:, 0] = 0.5  # gentle forward acceleration
    rows[:, 2] = 9.81
    rows[:, 5] = 0.01 * np.sin(k)
    return rows


def _drive(engine, frames: int = 6) -> list:
    out = [engine.push(0.1 * k, None if k == 0 else _rows(k), image=None) for k in range(frames)]
    assert out[0] is None
    return out[1:]


def test_make_engine_filter():
    engine = make_engine(load_model('default'))
    assert isinstance(engine, InertialOdometry)
    assert (engine.modality, engine.imu_len, engine.window) == ('inertial', 11, None)
    steps = _drive(engine)
    for step in steps:
        assert step.rel_pose.shape == (6,) and step.pose.shape == (4, 4) and not step.warming_up
        assert step.rel_cov.shape == (6, 6) and step.pose_cov.shape == (6, 6) and step.latency_s >= 0
        assert np.all(np.linalg.eigvalsh(step.pose_cov) > 0)
    engine.reset()
    again = _drive(engine)
    np.testing.assert_allclose(again[-1].pose, steps[-1].pose)
    with pytest.raises(ValueError, match='stamps must increase'):
        engine.push(0.0, _rows(0))
    with pytest.raises(ValueError, match='no window'):
        make_engine(load_model('default'), window=10)


def test_make_engine_vift():
    model = VIFT(VIFTConfig.inertial(window=4, embed_dim=32, num_layers=1, nhead=2, dim_feedforward=32))
    engine = make_engine(model, window=3)
    assert isinstance(engine, StreamingVIO)
    assert (engine.modality, engine.imu_len, engine.window) == ('inertial', 11, 3)
    steps = _drive(engine)
    assert [s.warming_up for s in steps] == [True, True, False, False, False]
    assert all(s.rel_cov is None and s.pose_cov is None for s in steps)
    with pytest.raises(ValueError, match='stamps must increase'):
        engine.push(0.0, _rows(0))


def test_make_engine_packaged_vift_inertial():
    engine = make_engine(load_model('vift-inertial'))
    assert isinstance(engine, StreamingVIO) and engine.modality == 'inertial'
