"""Every engine make_engine builds implements the one interface (vift_ros.engines.base.OdometryEngine), and its
members answer as documented on real frames of KITTI 06: the node and the tools call nothing else."""
from __future__ import annotations

import numpy as np
import pytest

from vift_ros.checkpoints import PACKAGED, kind_of, load_model, make_engine
from vift_ros.data import KittiSequence
from vift_ros.engines.base import EngineResult, OdometryEngine
from vift_ros.engines.offline import run_engine


@pytest.fixture(scope='module')
def seq06(gray51_root) -> KittiSequence:
    return KittiSequence(gray51_root, '06', camera='image_0')


@pytest.mark.parametrize('name', sorted(PACKAGED))
def test_every_packaged_engine_implements_the_interface(name, seq06) -> None:
    model = load_model(name)
    engine = make_engine(model)
    assert isinstance(engine, OdometryEngine)
    assert engine.modality == model.modality and engine.imu_len == 11
    assert engine.applies_time_offset == kind_of(model).is_filter
    assert (engine.network_engine is None) == (kind_of(model).network(model) is None)
    frame = seq06.load_image(0)
    prepared = engine.prepare_image(frame, 'mono8')
    assert engine.push(seq06.times[0], image=prepared) is None  # the first frame has no motion yet
    result = engine.push(seq06.times[1], seq06.imu[:11], image=engine.prepare_image(seq06.load_image(1), 'mono8'))
    assert isinstance(result, EngineResult)
    assert result.rel_pose.shape == (6,) and result.pose.shape == (4, 4)
    assert (result.rel_cov is None) == (not kind_of(model).is_filter)
    assert isinstance(engine.set_camera(seq06.projection[:, :3], (frame.shape[1], frame.shape[0])), bool)
    if engine.bridges_dropouts:
        bridged = engine.bridge(seq06.times[2], seq06.imu[10:21])
        assert np.all(np.isfinite(bridged.rel_pose))
    else:
        with pytest.raises(NotImplementedError, match='does not bridge'):
            engine.bridge(seq06.times[2], seq06.imu[10:21])


def test_run_engine_gives_each_engine_its_own_uncertainty_or_none(seq06) -> None:
    stamps, imu = seq06.times[:6], seq06.imu[:51]
    filtered = run_engine(make_engine(load_model('inertial')), stamps, imu)
    assert filtered['rel'].shape == (5, 6) and filtered['rel_cov'].shape == (5, 6, 6)
    assert filtered['pos_cov'].shape == (5, 3, 3)
    network = run_engine(make_engine(load_model('vift-inertial')), stamps, imu)
    assert network['rel'].shape == (5, 6) and network['rel_cov'] is None and network['pos_cov'] is None
