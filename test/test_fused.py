"""The fused VIO (``vift_ros.engines.fused``): the inertial filter with the speed a visual-only network reads from
the images, as an engine, a checkpoint, in ``vift_eval`` and through the node."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from vift_ros.checkpoints import default_model_path, load_model
from vift_ros.checkpoints.fused import save_fused
from vift_ros.data import KittiSequence
from vift_ros.data.trajectory import read_trajectory
from vift_ros.demo import run_demo
from vift_ros.engines.fused import FusedOdometry, SpeedNoise, VisualInertialFilter, run_fused, visual_cues
from vift_ros.engines.int8 import int8_missing
from vift_ros.engines.vift import StreamingVIO
from vift_ros.eval.evaluate import evaluate_checkpoint
from vift_ros.geometry import chain_poses
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.pipeline.setup import make_engine
from vift_ros.render import render_kitti
from vift_ros.vision.standstill import Disparity, grey_half

TINY = dict(embed_dim=16, num_layers=1, nhead=2, dim_feedforward=32, inertial_dim=16, window=4)
FRAMES = 12


def network(modality: str = 'visual') -> VIFT:
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite(modality=modality, **TINY)).eval()
    model.metadata = {'train_config': {'camera': 'image_2'}}
    return model


def inputs(seed: int = 0) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Stamps, random images and the IMU of a car at rest on a level road (gravity and a little noise)."""
    rng = np.random.default_rng(seed)
    imu = np.zeros((10 * (FRAMES - 1) + 1, 6))
    imu[:, 2] = 9.81
    imu += rng.normal(scale=1e-3, size=imu.shape)
    images = [rng.integers(0, 256, size=(96, 320, 3), dtype=np.uint8) for _ in range(FRAMES)]
    return 0.1 * np.arange(FRAMES), images, imu


def fused(noise: SpeedNoise = SpeedNoise(), gate_probability: float | None = None) -> VisualInertialFilter:
    inertial = load_model('default')
    if gate_probability is not None:
        inertial.config = dataclasses.replace(inertial.config, gate_probability=gate_probability)
    return VisualInertialFilter(inertial, network(), noise, {'source': 'test'})


def test_the_filter_follows_the_visual_speed_measured_every_frame() -> None:
    """With a tight speed noise and the gates off the filter's forward speed is the network's signed translation over
    the interval's duration, frame after frame; with a loose one the IMU (at rest) wins. With the gates on, the tight
    filter rejects the random network's jumps of its own speed and counts them."""
    stamps, images, imu = inputs()
    tight, loose = fused(SpeedNoise(1e-3, 0.0), 0.0).engine(0.0), fused(SpeedNoise(50.0, 0.0), 0.0).engine(0.0)
    gated = fused(SpeedNoise(1e-3, 0.0)).engine(0.0)
    gated.push(stamps[0], image=images[0])
    assert tight.push(stamps[0], image=images[0]) is None and loose.push(stamps[0], image=images[0]) is None
    follows, ignores, visual = [], [], []
    for k in range(1, FRAMES):
        rows = imu[10 * (k - 1):10 * k + 1]
        out = tight.push(stamps[k], rows, image=images[k])
        follows.append(out.speed)
        ignores.append(loose.push(stamps[k], rows, image=images[k]).speed)
        visual.append(tight.last_speed)
        gated.push(stamps[k], rows, image=images[k])
        assert out.rel_cov.shape == (6, 6) and np.all(np.isfinite(out.pose))
    # random weights: some motion that the IMU (at rest) does not see, changing from frame to frame; the tight
    # filter follows it (within the linearisation of a jump), the loose one much less
    assert min(np.abs(visual)) > 0.05 and max(np.abs(visual)) > 1.2 * abs(visual[0])
    np.testing.assert_allclose(follows, visual, rtol=0.05)
    gap_tight, gap_loose = (float(np.mean(np.abs(np.subtract(speeds, visual)))) for speeds in (follows, ignores))
    assert gap_loose > 5 * gap_tight
    assert min(visual) < 0 < max(visual)  # the random network reads some frames backwards: signed speeds
    accepted, rejected = gated.update_counts['visual_speed']
    assert accepted + rejected == FRAMES - 1 and rejected > 0 and tight.update_counts['visual_speed'][1] == 0


def test_visual_cues_carry_the_noise_model_and_the_stop_flag() -> None:
    cues = visual_cues(2.0, SpeedNoise(0.5, 0.1, 0.3))
    assert (cues.speed, cues.speed_sigma, cues.speed_update, cues.p_stop) == (2.0, 0.5 + 0.2, True, 0.0)
    assert visual_cues(0.1, SpeedNoise(0.5, 0.1, 0.3)).p_stop == 1.0
    assert visual_cues(0.1, SpeedNoise(0.5, 0.1, 0.0)).p_stop is None
    with pytest.raises(ValueError, match='base > 0'):
        SpeedNoise(0.0, 0.1)


def test_checkpoint_round_trip_and_engine_protocol(tmp_path) -> None:
    model = fused(SpeedNoise(0.7, 0.05, 0.2))
    path = save_fused(tmp_path / 'fused.pt', model.filter, model.visual, model.noise, {'trained_on': 'test'})
    loaded = load_model(str(path))
    assert isinstance(loaded, VisualInertialFilter) and loaded.noise == model.noise
    assert loaded.metadata['trained_on'] == 'test' and loaded.metadata['train_config'] == {'camera': 'image_2'}
    engine = make_engine(loaded, imu_time_offset=0.0)
    assert isinstance(engine, FusedOdometry) and engine.applies_time_offset
    assert (engine.modality, engine.imu_len, engine.window, engine.precision.name) == ('visual_inertial', 11, 4,
                                                                                       'fp32')
    assert engine.default_threads is None
    if not int8_missing():  # the network's choice of torch threads (StreamingVIO): one beside OpenVINO's
        int8 = make_engine(loaded, imu_time_offset=0.0, precision='int8')
        assert (int8.precision.name, int8.default_threads) == ('int8', 1)
    stamps, images, imu = inputs(1)
    runs = [run_fused(m.engine(0.0), lambda k: images[k], imu, stamps) for m in (model, loaded)]
    np.testing.assert_allclose(runs[0]['rel'], runs[1]['rel'], atol=1e-9)
    np.testing.assert_allclose(runs[0]['visual_speed'], runs[1]['visual_speed'], atol=1e-9)
    with pytest.raises(ValueError, match='keeps its own window'):
        make_engine(loaded, window=5)


def test_bad_inputs_are_refused_and_change_nothing() -> None:
    stamps, images, imu = inputs()
    engine = fused().engine(0.0)
    engine.push(stamps[0], image=images[0])
    with pytest.raises(ValueError, match='imu'):
        engine.push(stamps[1], None, image=images[1])
    with pytest.raises(ValueError, match='stamps must increase'):
        engine.push(stamps[0], imu[:11], image=images[1])
    with pytest.raises(ValueError, match='image'):
        engine.push(stamps[1], imu[:11], image=None)
    with pytest.raises(ValueError, match='stamps must increase'):  # a drop-out step is checked as a frame
        engine.bridge(stamps[0], imu[:11])
    with pytest.raises(ValueError, match='imu'):
        engine.bridge(stamps[1], imu[:5, :4])
    starting = fused().engine(0.0)  # a camera that has not started: the filter starts on the IMU alone
    assert starting.bridge(stamps[0], None) is None and starting.bridge(stamps[1], imu[:11]).rel_pose.shape == (6,)
    reference = fused().engine(0.0)
    reference.push(stamps[0], image=images[0])
    np.testing.assert_allclose(engine.push(stamps[1], imu[:11], image=images[1]).rel_pose,
                               reference.push(stamps[1], imu[:11], image=images[1]).rel_pose, atol=1e-12)
    with pytest.raises(ValueError, match='visual-only'):
        FusedOdometry(load_model('default').engine(), StreamingVIO(network('visual_inertial')), SpeedNoise())
    with pytest.raises(ValueError, match='visual-only'):
        save_fused('/nonexistent/x.pt', load_model('default'), network('visual_inertial'), SpeedNoise(), {})


def test_disparity_is_the_motion_of_tracked_corners(gray51_root) -> None:
    """On real KITTI frames: zero for the same frame twice, the shift (halved: the grey frame is half size) for a
    shifted crop, the car's motion between consecutive frames; no verdict without a previous frame or on a blank
    one; grey_half refuses what it cannot convert."""
    seq = KittiSequence(gray51_root, '06', camera='image_0')
    first, second = seq.load_image(0), seq.load_image(1)
    detector = Disparity()
    assert detector.push(grey_half(first, 'mono8')) is None
    assert detector.push(grey_half(first, 'mono8')) < 0.05
    assert detector.push(grey_half(second, 'mono8')) > 1.0  # 06 starts at about 8 m/s
    crop = first[:, :-8]
    detector.reset()
    detector.push(grey_half(crop, 'mono8'))
    assert detector.push(grey_half(np.ascontiguousarray(first[:, 8:]), 'mono8')) == pytest.approx(4.0, abs=0.2)
    detector.push(None)
    assert detector.push(grey_half(first, 'mono8')) is None  # the frame before is missing
    assert detector.push(np.zeros_like(grey_half(first, 'mono8'))) is None  # nothing to track
    rgb = np.stack([first] * 3, axis=-1)
    np.testing.assert_array_equal(grey_half(rgb, 'rgb8'), grey_half(first, 'mono8'))
    with pytest.raises(ValueError, match='encoding'):
        grey_half(rgb, 'yuv422')
    with pytest.raises(ValueError, match='shape'):
        grey_half(np.zeros((2, 3, 4, 5), np.uint8))


def test_a_standstill_in_the_images_stops_the_filter_whatever_the_network_reads(gray51_root) -> None:
    """The same real frame again and again, the IMU at rest: the network (random weights) reads motion that a
    tight speed noise makes the filter follow; with the standstill detector the filter stands (speed ~0) and the
    network's reading is ignored. Prepared frames (as the node passes them) give the same poses."""
    stamps, _, imu = inputs()
    frame = KittiSequence(gray51_root, '06', camera='image_0').load_image(0)
    speeds = {}
    for still in (0.0, 0.5):
        engine = fused(SpeedNoise(1e-3, 0.0, still_below=still)).engine(0.0)
        prepared = fused(SpeedNoise(1e-3, 0.0, still_below=still)).engine(0.0)
        engine.push(stamps[0], image=frame)
        prepared.push(stamps[0], image=prepared.prepare_image(frame))
        for k in range(1, FRAMES):
            rows = imu[10 * (k - 1):10 * k + 1]
            out = engine.push(stamps[k], rows, image=frame)
            again = prepared.push(stamps[k], rows, image=prepared.prepare_image(frame, 'mono8'))
            np.testing.assert_array_equal(out.pose, again.pose)
        speeds[still] = (abs(out.speed), engine.last_speed, engine.last_disparity)
    moving, standing = speeds[0.0], speeds[0.5]
    assert moving[0] > 0.05 and moving[2] is None
    assert standing[0] < 0.01 and abs(standing[1]) > 0.05 and standing[2] < 0.05
    assert visual_cues(3.0, SpeedNoise(still_below=0.5), 0.2).speed == 0.0
    assert visual_cues(3.0, SpeedNoise(still_below=0.5), 0.8).speed == 3.0
    assert visual_cues(3.0, SpeedNoise(still_below=0.5), None).speed == 3.0


@pytest.fixture(scope='module')
def rendered(kitti_root, tmp_path_factory):
    root = tmp_path_factory.mktemp('rendered') / 'kitti'
    render_kitti(kitti_root, ['05'], root, seed=12, frames=(1000, 1013), progress=False)
    return root


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    model = fused(SpeedNoise(still_below=0.5))  # the detector too: the node passes it prepared frames
    return save_fused(tmp_path_factory.mktemp('fused') / 'fused.pt', model.filter, model.visual, model.noise, {})


def test_vift_eval_scores_the_fused_filter_with_its_covariances(rendered, checkpoint, tmp_path) -> None:
    report = evaluate_checkpoint(checkpoint, rendered, ['05'], tmp_path, baselines=False, plots=False,
                                 progress=False, imu_time_offset=0.0)
    row = report.metrics['sequences']['05']
    assert report.metrics['engine'] == 'visual_ekf' and report.metrics['imu_time_offset_s'] == 0.0
    assert row['nees'] is not None and row['ate'] is not None
    assert 'FusedOdometry = node' in report.table


def test_node_runs_the_fused_filter_as_the_offline_engine(rendered, checkpoint, tmp_path, ros_domain) -> None:
    run_demo('05', rendered, tmp_path / 'demo', str(checkpoint), domain=ros_domain, camera='image_2',
             imu_time_offset=0.0)
    summary = json.loads((tmp_path / 'demo' / 'replay.json').read_text())
    seq = KittiSequence(rendered, '05')
    count = seq.num_frames
    assert (summary['frames'], summary['lockstep_timeouts']) == (count, 0)
    torch.set_num_threads(1)
    run = run_fused(load_model(str(checkpoint)).engine(0.0), seq.load_image, seq.imu, seq.times)
    recorded = read_trajectory(tmp_path / 'demo' / '05_node.txt')
    np.testing.assert_allclose(recorded.poses, chain_poses(run['rel']), atol=1e-4)


def test_packaged_fused_vio_is_the_filter_with_the_visual_only_network_of_rendered_images() -> None:
    path = default_model_path('vio-ekf-rendered')
    assert path.stat().st_size < 8 * 2 ** 20
    model = load_model('vio-ekf-rendered')
    assert isinstance(model, VisualInertialFilter)
    lite, network, config = VIFTConfig.lite(), model.visual.config, model.visual.metadata['train_config']
    assert network.modality == 'visual' and not config['use_imu']
    assert (network.encoder_width, network.img_h, network.img_w) == (lite.encoder_width, lite.img_h, lite.img_w)
    assert not set(config['train_sequences']) & {'05', '07', '10'} and config['select'] == 'val_t_rel'
    assert 'rendered' in model.metadata['trained_on'] and 'validation' in model.metadata['noise_tuned_on']
    assert model.filter.variant == load_model('default').variant and model.visual.metadata['storage'] == 'int4'
    assert model.noise.still_below > 0 and len(config['more_roots']) == 1  # the standstill detector; two worlds


def test_packaged_fused_vio_through_the_node_equals_the_offline_engine(rendered, tmp_path, ros_domain) -> None:
    run_demo('05', rendered, tmp_path / 'demo', 'vio-ekf-rendered', domain=ros_domain, camera='image_2',
             imu_time_offset=0.0)
    seq = KittiSequence(rendered, '05')
    torch.set_num_threads(1)
    engine = load_model('vio-ekf-rendered').engine(0.0)
    assert engine.set_camera(seq.projection[:, :3])  # the node has it from camera_info: the road-plane speed
    run = run_fused(engine, seq.load_image, seq.imu, seq.times)
    assert np.count_nonzero(~np.isnan(run['ground_speed'])) >= seq.num_frames - 2
    recorded = read_trajectory(tmp_path / 'demo' / '05_node.txt')
    np.testing.assert_allclose(recorded.poses, chain_poses(run['rel']), atol=1e-4)


def test_the_accelerometer_corrects_the_scale_of_a_biased_speed_sensor() -> None:
    """A car speeding up and slowing down on a level road, its speed measured 10 % long every frame: with the
    scale as a filter state the accelerometer pins it (the filter's speed is the true one), without it the filter
    believes the sensor."""
    from vift_ros.engines.inertial import InertialOdometry
    from vift_ros.filter.cues import Cues

    t = np.arange(0, 90.001, 0.01)
    speed = 10.0 + 4.0 * np.sin(0.25 * t)
    imu = np.zeros((len(t), 6))
    imu[:, 0], imu[:, 2] = np.gradient(speed, t), 9.81
    stamps = t[::10]
    noise = np.random.default_rng(0).normal(scale=0.3, size=len(stamps))
    ends = {}
    for sigma in (0.0, 0.1):
        config = dataclasses.replace(load_model('default').config, speed_gate=False, visual_scale_sigma=sigma,
                                     visual_scale_walk=0.002 if sigma else 0.0)
        engine = InertialOdometry(config)
        engine.push(stamps[0])
        for k in range(1, len(stamps)):
            measured = 1.1 * speed[10 * k] + noise[k]
            out = engine.push(stamps[k], imu[10 * (k - 1):10 * k + 1],
                              cues=Cues(speed=measured, speed_sigma=1.0, speed_scaled=sigma > 0))
        ends[sigma] = (engine.state.scale, out.speed, speed[-1])
    scale, estimated, true = ends[0.1]
    # the speed corrects neither attitude nor tilt, so the scale converges slowly: 1.056 after these 90 s
    assert abs(scale - 1.1) < 0.05 and abs(estimated - true) < 0.05 * true  # started at 1.0: half the error gone
    scale, estimated, true = ends[0.0]
    assert scale == 1.0 and abs(estimated - 1.1 * true) < 0.03 * true


def test_the_road_plane_noise_fit_recovers_the_noise_errors_were_drawn_with() -> None:
    """Errors drawn with std 0.3 + fit's + 0.04 x speed / contrast (contrasts 0.1-5): the fit gives back the floor and
    the contrast term within 15 %."""
    from analysis.fused_study import fit_road_plane_noise

    rng = np.random.default_rng(3)
    n = 4000
    fit, speed = rng.uniform(0.01, 0.2, n), rng.uniform(3, 15, n)
    contrast = np.exp(rng.uniform(np.log(0.1), np.log(5), n))
    errors = rng.normal(0.0, 0.3 + fit + 0.04 * speed / contrast)
    result = fit_road_plane_noise(errors, fit, speed, contrast)
    assert result['ground_floor'] == pytest.approx(0.3, rel=0.15)
    assert result['ground_contrast'] == pytest.approx(0.04, rel=0.15)
    assert result['steps'] == n and 0.8 < result['mean_inlier_z2'] < 1.2
    with pytest.raises(ValueError, match='contrast'):
        fit_road_plane_noise(errors[:3], fit[:3], speed[:3], np.array([1.0, 0.0, 1.0]))


def test_the_measurement_noise_of_the_real_fused_engine_on_rendered_frames(rendered) -> None:
    """``measurement_noise`` runs the real engine (road plane on) through a drawn camera: both fits and their
    inflation come out finite and positive, and the camera's settings are reported."""
    from analysis.fused_study import measurement_noise

    model = fused(SpeedNoise(ground_scale=1.0, ground_floor=0.5, ground_gate=9.0, ground_contrast=0.05))
    result = measurement_noise(model, [KittiSequence(rendered, '05')], 0.0, camera_seed=1)
    road, speed = result['road_plane'], result['visual_speed']
    assert road['steps'] >= 10 and road['ground_floor'] > 0 and road['ground_contrast'] > 0
    assert road['inflation'] >= 1 and road['filter']['ground_scale'] == road['inflation']
    assert speed['steps'] == 12 and speed['filter']['base'] == pytest.approx(speed['base'] * speed['inflation'])
    assert len(result['cameras']) == 1 and set(result['cameras'][0]) >= {'grey', 'gamma', 'jpeg_quality'}


def test_the_ar1_inflation_of_a_persistent_error() -> None:
    """An AR(1) error with lag-1 correlation 0.8 (two sequences, gaps where nothing was measured): rho within 0.05
    and the long-run factor sqrt(9) = 3; white errors: rho about 0, factor 1."""
    from analysis.fused_study import ar1_inflation

    rng = np.random.default_rng(4)
    runs = []
    for _ in range(2):
        z = np.zeros(3000)
        for k in range(1, len(z)):
            z[k] = 0.8 * z[k - 1] + rng.normal(0.0, 0.6)
        z[rng.random(len(z)) < 0.1] = np.nan
        runs.append(z)
    rho, factor = ar1_inflation(runs)
    assert rho == pytest.approx(0.8, abs=0.05) and factor == pytest.approx(3.0, rel=0.15)
    rho, factor = ar1_inflation([rng.normal(size=3000)])
    assert rho < 0.05 and factor < 1.06
    with pytest.raises(ValueError, match='consecutive'):
        ar1_inflation([np.array([1.0, np.nan, 1.0])])


def test_the_noise_study_replays_the_network_through_the_real_fused_engine(rendered) -> None:
    """``fused_study`` runs the network and the road plane once and replays their steps: the same scores as the fused
    engine running them live; one row per grid setting, the scale walk only with a scale."""
    from analysis.fused_study import disparities, disparity_table, ground_steps, noise_grid, study, visual_steps
    from vift_ros.eval.metrics import evaluate

    seq = KittiSequence(rendered, '05')
    noise = SpeedNoise(0.5, 0.1, 0.0, 0.1, 0.01, still_below=0.5, ground_scale=3.0, ground_floor=0.5, ground_gate=9.0)
    model = fused(noise)
    steps, disparity = visual_steps(model.visual, seq), disparities(seq)
    ground = ground_steps(model.filter, seq, steps, disparity, noise, 0.0)
    assert np.count_nonzero(~np.isnan(ground['ground_speed'])) >= seq.num_frames - 2
    rows = study(model.filter, [('w:05', seq, steps, disparity, ground)], [noise], 0.0)
    live_engine = model.engine(0.0)
    live_engine.set_camera(seq.projection[:, :3])
    live = run_fused(live_engine, seq.load_image, seq.imu, seq.times)
    expected = evaluate(seq.poses, chain_poses(live['rel'], start=seq.poses[0]))
    assert rows[0]['sequences']['w:05']['ate'] == pytest.approx(expected['ate'], rel=1e-9) and expected['ate'] > 0
    assert rows[0]['scale_sigma'] == 0.1 and set(rows[0]) >= {'base', 'per_speed', 'stop_below', 't_rel', 'r_rel'}
    grid = noise_grid([1, 2], [0.1], [0], [0, 0.1], [0, 0.02], [0, 0.5])
    assert len(grid) == 2 * 3 * 2 and all(n.scale_walk == 0 for n in grid if n.scale_sigma == 0)
    grid = noise_grid([1], [0.1], [0], ground_scales=[0, 3], ground_floors=[0, 1, 2], ground_gates=[0, 9])
    assert len(grid) == 1 + 2 * 2 and all(n.ground_floor > 0 for n in grid if n.ground_scale > 0)
    with pytest.raises(ValueError, match='disparities'):
        study(model.filter, [('05', seq, steps, None, ground)], [noise], 0.0)
    with pytest.raises(ValueError, match='ground steps'):
        study(model.filter, [('05', seq, steps, disparity, None)], [noise], 0.0)
    disparity = disparities(seq)
    table = disparity_table([(seq, disparity)])
    assert sum(row['frames'] for row in table) == np.count_nonzero(~np.isnan(disparity[1:])) > 0
    assert all(np.all(np.diff(row['percentiles']) >= 0) and row['speed'][0] >= 5 for row in table)  # 05: driving


def test_the_camera_height_comes_from_the_checkpoint_or_set_camera_and_scales_the_road_speed(rendered) -> None:
    """The road plane's scale is the camera's height: KITTI's by default (checkpoint metadata), set_camera's where
    given (the node's camera_height); the same frames read 10 % faster from a camera said to be 10 % higher."""
    seq = KittiSequence(rendered, '05')
    model = load_model('vio-ekf-rendered')
    assert model.camera_height == 1.65 and model.engine(0.0).camera_height == 1.65
    speeds = {}
    for height in (None, 1.65 * 1.1):
        engine = model.engine(0.0)
        assert engine.set_camera(seq.projection[:, :3], seq.image_size, height)
        speeds[height] = run_fused(engine, seq.load_image, seq.imu, seq.times)['ground_speed']
        assert engine.ground.config.height == pytest.approx(height or 1.65)
    ratio = np.nanmedian(speeds[1.65 * 1.1] / speeds[None])
    assert abs(ratio - 1.1) < 0.03
    for bad in (0.0, -1.0, float('nan'), 50.0):
        with pytest.raises(ValueError, match='camera height'):
            model.engine(0.0).set_camera(seq.projection[:, :3], None, bad)
    assert fused(SpeedNoise()).engine(0.0).camera_height is None  # no road plane: nothing to set


def test_the_calibration_tool_writes_its_json_and_refuses_other_models(repo_root, rendered, tmp_path) -> None:
    """tools/fused_study.py --calibrate-noise on the packaged fused VIO through drawn cameras: the JSON written; a
    VIFT network instead: one error naming the option and the model."""
    out = tmp_path / 'noise.json'
    tool = [sys.executable, str(repo_root / 'tools' / 'fused_study.py')]
    done = subprocess.run([*tool, '--calibrate-noise', 'vio-ekf-rendered', '--camera-effects', '1', '--data',
                           f'{rendered}:05', '--json', str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert set(result) == {'road_plane', 'visual_speed', 'cameras'} and result['visual_speed']['steps'] == 12
    refused = subprocess.run([*tool, '--calibrate-covariance', 'vio-rendered', '--data', f'{rendered}:05'],
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and '--calibrate-covariance vio-rendered: not a fused VIO' in refused.stderr
