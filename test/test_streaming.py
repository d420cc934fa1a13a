"""StreamingVIO and VIFT's offline test protocol: they agree, encode each pair once, and refuse bad input."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from vift_ros.checkpoints import load_model
from vift_ros.data import KittiSequence
from vift_ros.engines.offline import run_streaming, run_vift_protocol, vift_partitions
from vift_ros.engines.vift import StreamingVIO, rolling_poses
from vift_ros.geometry import chain_poses
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.vision.preprocess import preprocess_image


class EncodeCounter:
    """Records the batch size of every encoder pass: every call of the inertial encoder, which ``model.encode`` and
    the engine's own image encoder forms (``vift_ros.engines.precision``) both run once per pass."""

    def __init__(self, model: VIFT) -> None:
        self.batches: list[int] = []
        model.feature_net.inertial_encoder.register_forward_hook(
            lambda module, inputs, output: self.batches.append(inputs[0].shape[0]))


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread: on the shared 2-core test machine, OpenMP threads fighting for cores are several times
    slower (the transformer fast path above all)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def inertial_model(window: int, seed: int = 0) -> VIFT:
    torch.manual_seed(seed)
    return VIFT(VIFTConfig.inertial(window=window)).eval()


@pytest.fixture(scope='module')
def imu_04(kitti_root: Path) -> np.ndarray:
    return KittiSequence(kitti_root, '04').imu


def reference_protocol(model: VIFT, imu: np.ndarray, window: int) -> np.ndarray:
    """VIFT's protocol restated without the history buffer: the first min(window, N-1) outputs come from one pass
    over the first window, every later pose k is the last output of a pass over latents k-window+1 .. k."""
    rows = torch.from_numpy(imu).float()
    windows = rows.unfold(0, 11, 10).transpose(1, 2)
    with torch.inference_mode():
        latents = model.encode(None, windows)
        first = min(window, len(latents))
        out = [model.poses(latents[None, :first])[0]]
        out += [model.poses(latents[None, k - window + 1:k + 1])[0, -1:] for k in range(first, len(latents))]
    return torch.cat(out).double().numpy()


def test_partitions_as_data_partition() -> None:
    assert vift_partitions(51, 10) == [(0, 11), (10, 21), (20, 31), (30, 41), (40, 51)]
    assert vift_partitions(51, 11) == [(0, 12), (11, 23), (22, 34), (33, 45), (44, 51)]  # last one partial
    assert vift_partitions(11, 10) == [(0, 11)]
    assert vift_partitions(12, 10) == [(0, 11), (10, 12)]
    assert vift_partitions(2, 10) == [(0, 2)]
    assert vift_partitions(4541, 10)[-1] == (4530, 4541) and len(vift_partitions(4541, 10)) == 454
    with pytest.raises(ValueError, match='at least 2 frames'):
        vift_partitions(1, 10)


def test_streaming_matches_protocol_on_real_images(gray51_root: Path) -> None:
    """The one expensive test: paper-size model (random weights, window 11), the 51 real frames of 06."""
    seq = KittiSequence(gray51_root, '06', camera='image_0')
    model = load_model('random')
    assert model.config.window == 11 and model.config.modality == 'visual_inertial'
    counter = EncodeCounter(model)
    offline = run_vift_protocol(model, seq, seq.imu)  # lazy loader, grey replicated to RGB
    assert sum(counter.batches) == 50 and max(counter.batches) == 11 and counter.batches[-1] == 6
    counter.batches.clear()
    images = [seq.load_image(i) for i in range(seq.num_frames)]  # raw uint8 arrays
    streamed = run_streaming(model, images, seq.imu, stamps=seq.times)
    assert counter.batches == [1] * 50  # one encoder pass per new frame, never a re-encode
    assert offline.shape == streamed.shape == (50, 6) and offline.dtype == np.float64
    difference = np.abs(offline - streamed).max()
    print(f'streaming vs offline max abs difference: {difference:.3g}')
    assert difference < 1e-5
    assert np.all(np.isfinite(offline)) and np.abs(offline).max() > 1e-3  # not a degenerate output


@pytest.mark.parametrize('window', [10, 11])
@pytest.mark.parametrize('frames', [2, 11, 12, 37, 51])
def test_protocol_windows_and_lengths(imu_04: np.ndarray, window: int, frames: int) -> None:
    model = inertial_model(window)
    imu = imu_04[:10 * (frames - 1) + 1]
    counter = EncodeCounter(model)
    offline = run_vift_protocol(model, None, imu)
    assert offline.shape == (frames - 1, 6) and sum(counter.batches) == frames - 1
    np.testing.assert_allclose(offline, reference_protocol(model, imu, window), atol=1e-5, rtol=0)
    np.testing.assert_allclose(run_streaming(model, None, imu), offline, atol=1e-5, rtol=0)


def test_rolling_poses_from_any_start_and_in_any_chunks(imu_04: np.ndarray) -> None:
    model = inertial_model(5)
    imu = imu_04[:10 * 23 + 1]
    with torch.inference_mode():
        latents = model.encode_sequence(None, torch.from_numpy(imu).float()[None])[0]
        whole = rolling_poses(model, latents, 5).double().numpy()
        np.testing.assert_allclose(whole, reference_protocol(model, imu, 5), atol=1e-6, rtol=0)
        for start, chunk in ((0, 1), (3, 4), (5, 512), (22, 2)):
            np.testing.assert_allclose(rolling_poses(model, latents, 5, start=start, chunk=chunk).double().numpy(),
                                       whole[start:], atol=1e-6, rtol=0)


def test_protocols_follow_the_model_imu_len(imu_04: np.ndarray) -> None:
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.inertial(window=4, imu_len=6)).eval()
    imu = imu_04[:10 * 15 + 1:2]  # 5 rows per frame interval, row 5 i at frame i
    offline = run_vift_protocol(model, None, imu)
    assert offline.shape == (15, 6)
    np.testing.assert_allclose(run_streaming(model, None, imu), offline, atol=1e-5, rtol=0)


def test_window_argument_overrides_config(imu_04: np.ndarray) -> None:
    model = inertial_model(11)
    imu = imu_04[:10 * 30 + 1]
    ten = run_vift_protocol(model, None, imu, window=10)
    np.testing.assert_allclose(ten, reference_protocol(model, imu, 10), atol=1e-5, rtol=0)
    np.testing.assert_allclose(run_streaming(model, None, imu, window=10), ten, atol=1e-5, rtol=0)
    assert np.abs(ten[10:] - run_vift_protocol(model, None, imu)[10:]).max() > 1e-6  # the window matters


def test_streaming_steps_pose_chain_and_reset(imu_04: np.ndarray) -> None:
    model = inertial_model(4)
    model.train()
    engine = StreamingVIO(model)
    assert not model.training and engine.window == 4
    assert engine.push(0.0, imu=imu_04[:11]) is None  # first frame: stored only, its IMU ignored
    results = [engine.push(0.1 * k, imu=imu_04[10 * (k - 1):10 * k + 1]) for k in range(1, 9)]
    assert [r.window_fill for r in results] == [1, 2, 3, 4, 4, 4, 4, 4]
    assert [r.warming_up for r in results] == [True] * 3 + [False] * 5
    assert all(r.latency_s > 0 and r.rel_pose.shape == (6,) and r.pose.shape == (4, 4) for r in results)
    assert results[3].stamp == pytest.approx(0.4)
    chained = chain_poses(np.stack([r.rel_pose for r in results]))
    np.testing.assert_allclose(np.stack([r.pose for r in results]), chained[1:], atol=1e-12)
    np.testing.assert_allclose(engine.pose, chained[-1], atol=1e-12)
    results[-1].pose[0, 0] = 99.0  # results are copies
    assert engine.pose[0, 0] != 99.0
    np.testing.assert_allclose(np.stack([r.rel_pose for r in results]),
                               run_vift_protocol(model, None, imu_04[:81]), atol=1e-5, rtol=0)

    engine.reset()
    assert engine.window_fill == 0 and engine.last_stamp is None and np.array_equal(engine.pose, np.eye(4))
    assert engine.push(0.0) is None  # time may start over after a reset
    again = engine.push(0.1, imu=imu_04[:11])
    np.testing.assert_allclose(again.rel_pose, results[0].rel_pose, atol=1e-6)
    start = chained[5]
    engine.reset(start_pose=start)
    engine.push(5.0)
    np.testing.assert_allclose(engine.push(5.1, imu=imu_04[:11]).pose, start @ chained[1], atol=1e-6)


def test_streaming_image_inputs(gray51_root: Path) -> None:
    """Raw mono, raw 3-channel (as bgr8) and preprocessed tensors give the same poses (paper-size model, 3 frames)."""
    seq = KittiSequence(gray51_root, '06', camera='image_0')
    model = load_model('random')
    frames = [seq.load_image(i) for i in range(3)]
    runs = []
    for kind in ('mono', 'tensor', 'bgr'):
        engine = StreamingVIO(model, window=2)
        steps = []
        for i, grey in enumerate(frames):
            imu = seq.imu_interval(i - 1) if i else None
            if kind == 'mono':
                image, encoding = grey, None
            elif kind == 'tensor':
                image, encoding = preprocess_image(grey, 'mono8'), None
            else:
                image, encoding = np.repeat(grey[:, :, None], 3, axis=2), 'bgr8'
            steps.append(engine.push(seq.times[i], imu=imu, image=image, encoding=encoding))
        runs.append(np.stack([s.rel_pose for s in steps[1:]]))
    for other in runs[1:]:
        np.testing.assert_allclose(other, runs[0], atol=1e-6, rtol=0)
    tensors = [preprocess_image(grey, 'mono8') for grey in frames]  # a list of preprocessed frames, offline
    np.testing.assert_allclose(run_vift_protocol(model, tensors, seq.imu[:21], window=2), runs[0], atol=1e-5, rtol=0)


def test_inertial_model_ignores_images(imu_04: np.ndarray) -> None:
    model = inertial_model(3)
    with_images, without = StreamingVIO(model), StreamingVIO(model)
    junk = np.zeros((4, 4, 3), np.uint8)
    for k in range(4):
        imu = imu_04[10 * (k - 1):10 * k + 1] if k else None
        a, b = with_images.push(k, imu=imu, image=junk), without.push(k, imu=imu)
        if k:
            assert np.array_equal(a.rel_pose, b.rel_pose)


def test_streaming_rejects_bad_input(imu_04: np.ndarray) -> None:
    engine = StreamingVIO(inertial_model(3))
    engine.push(1.0)
    with pytest.raises(ValueError, match=r'imu \(11, 6\) of the interval since the previous frame is required'):
        engine.push(1.1)
    with pytest.raises(ValueError, match=r'imu must have shape \(11, 6\) \[ax, ay, az, wx, wy, wz\], got \(10, 6\)'):
        engine.push(1.1, imu=imu_04[:10])
    bad = imu_04[:11].copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match='imu has a non-finite value in row 7'):
        engine.push(1.1, imu=bad)
    with pytest.raises(ValueError, match='imu must be numeric'):
        engine.push(1.1, imu=np.full((11, 6), 'a'))
    with pytest.raises(ValueError, match=r'stamps must increase: got 1.0 after 1.0'):
        engine.push(1.0, imu=imu_04[:11])
    with pytest.raises(ValueError, match=r'stamps must increase: got 0.5 after 1.0'):
        engine.push(0.5, imu=imu_04[:11])
    with pytest.raises(ValueError, match='stamp must be finite'):
        engine.push(float('nan'), imu=imu_04[:11])
    assert engine.window_fill == 0 and engine.last_stamp == 1.0  # nothing changed by the failed pushes
    assert engine.push(1.1, imu=imu_04[:11]).window_fill == 1
    with pytest.raises(ValueError, match='window must be at least 1'):
        StreamingVIO(inertial_model(3), window=0)
    with pytest.raises(ValueError, match='start_pose must be a'):
        engine.reset(start_pose=np.eye(3))


def test_visual_model_rejects_bad_images(gray51_root: Path) -> None:
    engine = StreamingVIO(VIFT(VIFTConfig.paper()))
    with pytest.raises(ValueError, match='needs an image with every frame, got None'):
        engine.push(0.0)
    with pytest.raises(ValueError, match=r'preprocessed image must be a float tensor of shape \(3, 256, 512\)'):
        engine.push(0.0, image=torch.zeros(3, 128, 256))
    with pytest.raises(ValueError, match='rgb8 image must be uint8, got float64'):
        engine.push(0.0, image=np.zeros((10, 10, 3)))
    with pytest.raises(ValueError, match='image must be a uint8 numpy array or a preprocessed tensor, got list'):
        engine.push(0.0, image=[[0]])
    with pytest.raises(ValueError, match="unsupported image encoding 'yuv422'"):
        engine.push(0.0, image=np.zeros((10, 10, 3), np.uint8), encoding='yuv422')
    assert engine.last_stamp is None


def test_protocol_rejects_bad_input(imu_04: np.ndarray) -> None:
    visual = VIFT(VIFTConfig.paper())
    with pytest.raises(ValueError, match='the visual-inertial model needs images, got None'):
        run_vift_protocol(visual, None, imu_04[:21])
    frames = [np.zeros((8, 8), np.uint8)] * 3
    with pytest.raises(ValueError, match=r'imu of 3 frames \(10\*\(N-1\)\+1 rows\) must have shape \(21, 6\)'):
        run_vift_protocol(visual, frames, imu_04[:31])
    with pytest.raises(ValueError, match=r'preprocessed images must be \(N, 3, 256, 512\)'):
        run_vift_protocol(visual, torch.zeros(3, 3, 8, 8), imu_04[:21])
    with pytest.raises(ValueError, match=r'frame 1 must be a uint8 numpy array or a tensor, got str'):
        run_vift_protocol(visual, [frames[0], 'frame.png', frames[0]], imu_04[:21])
    with pytest.raises(ValueError, match=r'preprocessed frame 0 must be \(3, 256, 512\), got \(3, 8, 8\)'):
        run_vift_protocol(visual, [torch.zeros(3, 8, 8)] * 3, imu_04[:21])
    with pytest.raises(ValueError, match=r'IMU must have 10\*\(N-1\)\+1 rows, got shape \(20, 6\)'):
        run_vift_protocol(inertial_model(3), None, imu_04[:20])
    with pytest.raises(ValueError, match='at least 2 frames'):
        run_vift_protocol(inertial_model(3), None, imu_04[:1])
    with pytest.raises(ValueError, match='2 stamps for 3 frames'):
        run_streaming(inertial_model(3), None, imu_04[:21], stamps=[0.0, 1.0])
