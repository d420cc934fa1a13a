"""Camera effects (``vift_ros.render.camera_effects``) on a real KITTI colour frame: what each setting does, the
cameras drawn from the ranges, refusals."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from vift_ros.render.camera_effects import RANGES, CameraEffects


@pytest.fixture(scope='module')
def frame(repo_root) -> np.ndarray:
    bgr = cv2.imread(str(repo_root / 'data' / 'kitti_colour10' / 'sequences' / '00' / 'image_2' / '000000.png'))
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def test_the_default_camera_changes_nothing(frame) -> None:
    assert np.array_equal(CameraEffects().apply(frame, np.random.default_rng(0)), frame)


def test_each_effect_does_what_it_says(frame) -> None:
    grey = CameraEffects(grey=True).apply(frame)
    assert np.array_equal(grey[..., 0], grey[..., 2]) and not np.array_equal(frame[..., 0], frame[..., 2])
    assert CameraEffects(gain=0.6).apply(frame).mean() < 0.7 * frame.mean()
    assert CameraEffects(gamma=1.4).apply(frame).mean() > frame.mean() + 10  # a brighter tone curve
    vignetted = CameraEffects(vignetting=0.4).apply(frame).astype(float) / np.maximum(frame, 1)
    assert vignetted[:20, :20].mean() < 0.7 and vignetted[170:200, 600:640].mean() > 0.95
    blurred = CameraEffects(blur=3).apply(frame).astype(float)
    assert np.abs(np.diff(blurred, axis=0)).mean() < 0.8 * np.abs(np.diff(frame.astype(float), axis=0)).mean()
    jpeg = [np.abs(CameraEffects(jpeg_quality=q).apply(frame).astype(float) - frame).mean() for q in (60, 95)]
    assert 8 > jpeg[0] > jpeg[1] > 0
    noisy = CameraEffects(noise=4.0)
    a, b = noisy.apply(frame, np.random.default_rng(1)), noisy.apply(frame, np.random.default_rng(2))
    assert not np.array_equal(a, b) and abs((a.astype(float) - frame).std() - 4.0) < 1.0
    assert np.array_equal(noisy.apply(frame), frame)  # no generator: no noise


def test_cameras_drawn_from_the_ranges(frame) -> None:
    rng = np.random.default_rng(5)
    cameras = [CameraEffects.sample(rng) for _ in range(200)]
    assert 60 < sum(camera.grey for camera in cameras) < 140
    for name in ('gain', 'gamma', 'noise', 'blur', 'vignetting', 'jpeg_quality'):
        low, high = RANGES[name]
        values = [getattr(camera, name) for camera in cameras]
        assert low <= min(values) and max(values) <= high and max(values) - min(values) > 0.8 * (high - low)
    out = cameras[0].apply(frame, rng)
    assert out.shape == frame.shape and out.dtype == np.uint8


@pytest.mark.parametrize('settings', [{'gain': 0.0}, {'gamma': -1.0}, {'noise': -1.0}, {'vignetting': 1.0},
                                      {'jpeg_quality': 0}])
def test_bad_settings_are_refused(settings) -> None:
    with pytest.raises(ValueError, match='camera effects'):
        CameraEffects(**settings)


def test_only_rgb8_frames_are_taken(frame) -> None:
    with pytest.raises(ValueError, match='rgb8'):
        CameraEffects().apply(frame[..., 0])
    with pytest.raises(ValueError, match='rgb8'):
        CameraEffects().apply(frame.astype(np.float32))
