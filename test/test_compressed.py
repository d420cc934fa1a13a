"""Compressed images on real KITTI frames: vift_kitti_to_bag --image-format jpeg|png, read_bag decoding them, and
vift_replay publishing them over DDS as image_transport's compressed plugin does."""
from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pytest
from ros_harness import DEADLINE_S, console_script
from rosbags.rosbag2 import Writer
from sensor_msgs.msg import CompressedImage
from test_kitti_data import COLOUR10, partial_colour_root

from vift_ros.bag import cli
from vift_ros.bag.compressed import CompressedImageError, compressed_format, decode_image, encode_image
from vift_ros.bag.convert import TYPESTORE, ConversionError, ConversionOptions, convert_kitti
from vift_ros.bag.reader import BagReadError, iter_messages, read_bag, topic_infos

FRAMES = (0, 5)
TOPIC = '/camera/image_raw/compressed'
# JPEG at quality 95 on these frames (measured: grey mean |error| 1.14-1.22, max 9; colour luma mean 0.94-0.96,
# luma max 13-17; the colour channels themselves differ more, 4.5 on average: JPEG's 4:2:0 chroma subsampling).
GREY_MEAN, GREY_MAX, LUMA_MEAN, LUMA_MAX = 1.5, 12, 1.2, 24


def _grey(gray51_root, k: int) -> np.ndarray:
    return cv2.imread(str(gray51_root / 'sequences' / '06' / 'image_0' / f'{k:06d}.png'), cv2.IMREAD_UNCHANGED)


def _colour(k: int) -> np.ndarray:
    bgr = cv2.imread(str(COLOUR10 / 'sequences' / '00' / 'image_2' / f'{k:06d}.png'), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(bgr[:, :, ::-1])


@pytest.fixture(scope='module')
def colour_root(kitti_root, tmp_path_factory):
    return partial_colour_root(kitti_root, tmp_path_factory.mktemp('kitti'))


def _formats(bag) -> set[str]:
    return {m.decode().format for m in iter_messages(bag, [TOPIC])}


def test_png_bag_decodes_exactly_to_the_raw_images(tmp_path, gray51_root, colour_root) -> None:
    grey = convert_kitti(gray51_root, '06', tmp_path / 'grey', ConversionOptions(image_format='png', frames=FRAMES))
    assert grey.message_counts[TOPIC] == 5 and '/camera/image_raw' not in grey.message_counts
    assert 'mono8, png compressed' in grey.format()
    assert topic_infos(grey.path)[TOPIC].msgtype == 'sensor_msgs/msg/CompressedImage'
    assert _formats(grey.path) == {'mono8; png compressed '}
    raw = read_bag(convert_kitti(gray51_root, '06', tmp_path / 'raw', ConversionOptions(frames=FRAMES)).path)
    data = read_bag(grey.path)
    assert data.image_topic == TOPIC and raw.image_topic == '/camera/image_raw'
    assert data.image_encodings == ['mono8'] * 5
    np.testing.assert_array_equal(data.image_stamps, raw.image_stamps)
    np.testing.assert_array_equal(data.camera_info_stamps, raw.camera_info_stamps)
    for k, (got, want) in enumerate(zip(data.images, raw.images)):
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, _grey(gray51_root, k))
    assert read_bag(grey.path, load_images=False).image_encodings == ['mono8'] * 5

    colour = convert_kitti(colour_root, '00', tmp_path / 'colour', ConversionOptions(image_format='png',
                                                                                     frames=(0, 4)))
    assert _formats(colour.path) == {'rgb8; png compressed bgr8'}
    data = read_bag(colour.path)
    assert data.image_encodings == ['rgb8'] * 4
    for k, got in enumerate(data.images):
        np.testing.assert_array_equal(got, _colour(k))


def test_jpeg_bag_is_within_the_stated_tolerance(tmp_path, gray51_root, colour_root) -> None:
    grey = convert_kitti(gray51_root, '06', tmp_path / 'grey', ConversionOptions(image_format='jpeg', frames=FRAMES))
    assert _formats(grey.path) == {'mono8; jpeg compressed '}
    for k, got in enumerate(read_bag(grey.path).images):
        error = np.abs(got.astype(int) - _grey(gray51_root, k))
        assert error.mean() < GREY_MEAN and error.max() <= GREY_MAX, (k, error.mean(), error.max())

    colour = convert_kitti(colour_root, '00', tmp_path / 'colour',
                           ConversionOptions(image_format='jpeg', frames=(0, 4)))
    assert _formats(colour.path) == {'rgb8; jpeg compressed bgr8'}
    data = read_bag(colour.path)
    assert data.image_encodings == ['rgb8'] * 4
    for k, got in enumerate(data.images):
        luma = np.abs(cv2.cvtColor(got, cv2.COLOR_RGB2GRAY).astype(int)
                      - cv2.cvtColor(_colour(k), cv2.COLOR_RGB2GRAY))
        assert luma.mean() < LUMA_MEAN and luma.max() <= LUMA_MAX, (k, luma.mean(), luma.max())
        assert got.shape == (376, 1241, 3)

    low = convert_kitti(gray51_root, '06', tmp_path / 'q50',
                        ConversionOptions(image_format='jpeg', jpeg_quality=50, frames=FRAMES))
    assert low.size_bytes < 0.6 * grey.size_bytes


def test_decoding_other_publishers_and_bad_payloads() -> None:
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red
    rgb[:, :3, 2] = 90
    fmt, data = encode_image(rgb, 'rgb8', 'png')
    assert fmt == compressed_format('rgb8', 'png') == 'rgb8; png compressed bgr8'
    image, encoding = decode_image(fmt, data.tobytes())
    assert encoding == 'rgb8' and np.array_equal(image, rgb)
    bgr_payload = cv2.imencode('.png', rgb[:, :, ::-1])[1]
    image, encoding = decode_image('png', bgr_payload)  # cv_bridge's toCompressedImageMsg: OpenCV's BGR order
    assert encoding == 'bgr8' and np.array_equal(image, rgb[:, :, ::-1])
    image, encoding = decode_image('bgr8; png compressed bgr8', bgr_payload)
    assert encoding == 'bgr8' and np.array_equal(image, rgb[:, :, ::-1])
    rgb_payload = cv2.imencode('.png', rgb)[1]  # a publisher with color_space rgb stores RGB as it is
    image, encoding = decode_image('rgb8; png compressed rgb8', rgb_payload)
    assert encoding == 'rgb8' and np.array_equal(image, rgb)
    with pytest.raises(CompressedImageError, match='compressedDepth is not supported'):
        decode_image('16UC1; compressedDepth png', bgr_payload)
    with pytest.raises(CompressedImageError, match=r"unsupported CompressedImage format 'tiff'"):
        decode_image('tiff', bgr_payload)
    with pytest.raises(CompressedImageError, match='cannot decode 5 bytes as jpeg'):
        decode_image('rgb8; jpeg compressed bgr8', b'\xff\xd8junk'[:5])
    with pytest.raises(CompressedImageError, match='names a colour image but the png data is grey'):
        decode_image('rgb8; png compressed bgr8', cv2.imencode('.png', rgb[..., 0])[1])
    with pytest.raises(CompressedImageError, match="cannot compress 'rgba8' images"):
        encode_image(rgb, 'rgba8', 'png')
    with pytest.raises(CompressedImageError, match=r'mono8 image must be uint8 of shape \(4, 6\)'):
        encode_image(rgb, 'mono8', 'jpeg')


def test_a_bag_with_a_bad_compressed_image_is_refused_by_name(tmp_path) -> None:
    types = TYPESTORE.types
    header = types['std_msgs/msg/Header'](stamp=types['builtin_interfaces/msg/Time'](sec=1, nanosec=0),
                                          frame_id='camera_optical')
    msg = types['sensor_msgs/msg/CompressedImage'](header=header, format='mono8; png compressed ',
                                                   data=np.frombuffer(b'not a png', np.uint8))
    bag = tmp_path / 'bad'
    with Writer(bag, version=9) as writer:
        conn = writer.add_connection(TOPIC, msg.__msgtype__, typestore=TYPESTORE)
        writer.write(conn, 10**9, TYPESTORE.serialize_cdr(msg, conn.msgtype))
    with pytest.raises(BagReadError, match=r"cannot decode 9 bytes as png \(format 'mono8; png compressed '\)"):
        read_bag(bag)


def test_image_format_option_errors(tmp_path, gray51_root, kitti_root, capsys) -> None:
    base = ['--kitti-root', str(gray51_root), '--sequence', '06', '--out', str(tmp_path / 'bag'), '--quiet']
    assert cli.main([*base, '--jpeg-quality', '80']) == 2
    assert 'a JPEG quality applies to image format jpeg only (image format is raw)' in capsys.readouterr().err
    assert cli.main([*base, '--image-format', 'png', '--jpeg-quality', '80']) == 2
    assert 'image format is png' in capsys.readouterr().err
    assert cli.main([*base, '--image-format', 'jpeg', '--jpeg-quality', '101']) == 2
    assert 'JPEG quality must be 0..100, got 101' in capsys.readouterr().err
    assert cli.main([*base, '--image-format', 'png', '--camera', 'none']) == 2
    assert 'image format png needs images, but the camera is none' in capsys.readouterr().err
    with pytest.raises(ConversionError, match=r'image format jpeg needs images, but .*sequences/05 has no image_0'):
        convert_kitti(kitti_root, '05', tmp_path / 'bag', ConversionOptions(image_format='jpeg', frames=(0, 5)))
    assert not (tmp_path / 'bag').exists()


def test_replay_publishes_compressed_images(ros, tmp_path, gray51_root) -> None:
    bag = convert_kitti(gray51_root, '06', tmp_path / 'png', ConversionOptions(image_format='png', frames=(0, 3))).path
    images = ros.subscribe(CompressedImage, TOPIC, 10)
    # No --wait-topics: by default the replay waits for a subscriber on a CompressedImage topic too.
    replay = subprocess.run([console_script('vift_replay'), str(bag), '--topics', TOPIC, '--rate', '5', '--quiet',
                             '--wait-for-subscribers', str(DEADLINE_S)], capture_output=True, text=True,
                            timeout=DEADLINE_S + 60)
    assert replay.returncode == 0, replay.stderr
    assert f'{TOPIC}: 3' in replay.stdout and 'no subscriber matched' not in replay.stdout
    msgs = images.wait_for(3, what='compressed images')
    assert [m.format for m in msgs] == ['mono8; png compressed '] * 3
    for k, msg in enumerate(msgs):
        assert msg.header.frame_id == 'camera_optical'
        image, encoding = decode_image(msg.format, bytes(msg.data))
        assert encoding == 'mono8'
        np.testing.assert_array_equal(image, _grey(gray51_root, k))
