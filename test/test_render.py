"""vift_render_kitti on the real poses, times and IMU of data/kitti: byte determinism, seed dependence, camera-2
projection (markers where P2 puts them, native and scaled), the root read back by KittiSequence and converted by
vift_kitti_to_bag, --frames slicing, a path kept clear of objects on the loops of 00, and clear errors."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from vift_ros.bag import cli as bag_cli
from vift_ros.bag.reader import read_bag
from vift_ros.data.kitti import KittiSequence, read_calib, read_imu_mat, read_poses
from vift_ros.processes import console_script
from vift_ros.render import cli
from vift_ros.render.camera_effects import CameraEffects
from vift_ros.render.gl import Renderer, create_context
from vift_ros.render.root import NATIVE_SIZES, RenderError, render_kitti, shipped_calib
from vift_ros.render.world import MARGIN, Material, generate_world, marker_world, road_path

SEQUENCE, FRAMES, SIZE, SEED = '04', (10, 14), (160, 48), 3


def _render(kitti_root: Path, out: Path, seed: int = SEED, **kwargs) -> Path:
    options = {'frames': FRAMES, 'size': SIZE, **kwargs}
    render_kitti(kitti_root, [SEQUENCE], out, seed=seed, **options)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob('*')) if p.is_file()}


@pytest.fixture(scope='module')
def rendered(kitti_root, tmp_path_factory) -> Path:
    return _render(kitti_root, tmp_path_factory.mktemp('render') / 'root')


def test_layout_and_same_seed_same_bytes(rendered, kitti_root, tmp_path) -> None:
    files = _files(rendered)
    images = [f'sequences/04/image_2/{k:06d}.png' for k in range(4)]
    assert sorted(files) == sorted([*images, 'sequences/04/times.txt', 'sequences/04/calib.txt', 'poses/04.txt',
                                    'imus/04.mat'])
    assert _files(_render(kitti_root, tmp_path / 'again')) == files


def test_seed_changes_the_images_never_the_motion(rendered, kitti_root, tmp_path) -> None:
    other = _files(_render(kitti_root, tmp_path / 'other', seed=SEED + 1))
    files = _files(rendered)
    for name, data in files.items():
        if name.endswith('.png'):
            assert other[name] != data, name
        else:
            assert other[name] == data, name


def test_camera_effects_change_the_images_as_their_camera_says_and_repeat(rendered, kitti_root, tmp_path) -> None:
    """``camera_effects``: the same frames seen through a drawn camera (its settings in camera.json), the same bytes
    again for the same seed, the motion untouched."""
    seen = _files(_render(kitti_root, tmp_path / 'camera', camera_effects=2))
    camera = CameraEffects(**json.loads(seen.pop('sequences/04/camera.json')))
    assert camera == CameraEffects.sample(np.random.default_rng([2, 4]))
    plain = _files(rendered)
    assert sorted(seen) == sorted(plain)
    for name, data in plain.items():
        assert (seen[name] != data) == name.endswith('.png'), name
    image = cv2.imread(str(tmp_path / 'camera' / 'sequences' / '04' / 'image_2' / '000000.png'))
    assert np.array_equal(image[..., 0], image[..., 2]) == camera.grey
    again = _files(_render(kitti_root, tmp_path / 'again', camera_effects=2))
    again.pop('sequences/04/camera.json')
    assert again == seen


def test_rendered_root_reads_back_as_a_kitti_sequence(rendered) -> None:
    seq = KittiSequence(rendered, SEQUENCE, camera='image_2')
    seq.validate(require=('images', 'poses', 'imu', 'calib'), decode_images=True)
    assert seq.num_frames == 4 and seq.image_size == SIZE and seq.encoding == 'rgb8'
    image = seq.load_image(0)
    assert image.shape == (SIZE[1], SIZE[0], 3) and image.std() > 10  # a textured picture, not a flat colour


def test_frames_keep_the_real_rows_and_scale_the_intrinsics(rendered, kitti_root) -> None:
    start, stop = FRAMES
    lines = (kitti_root / 'sequences' / SEQUENCE / 'times.txt').read_text().splitlines()
    assert (rendered / 'sequences/04/times.txt').read_text().splitlines() == lines[start:stop]
    lines = (kitti_root / 'poses' / f'{SEQUENCE}.txt').read_text().splitlines()
    assert (rendered / 'poses/04.txt').read_text().splitlines() == lines[start:stop]
    imu = read_imu_mat(rendered / 'imus/04.mat')
    assert imu.shape == (10 * (stop - start - 1) + 1, 6)
    assert np.array_equal(imu, read_imu_mat(kitti_root / 'imus/04.mat')[10 * start:10 * (stop - 1) + 1])
    native, scaled = read_calib(shipped_calib(SEQUENCE)), read_calib(rendered / 'sequences/04/calib.txt')
    factors = np.array([[SIZE[0] / NATIVE_SIZES[SEQUENCE][0]], [SIZE[1] / NATIVE_SIZES[SEQUENCE][1]], [1.0]])
    assert set(scaled) == {'P0', 'P1', 'P2', 'P3'}
    for key in scaled:
        np.testing.assert_allclose(scaled[key], native[key] * factors, rtol=1e-11)


def test_whole_sequence_copies_the_inputs_and_a_selection_renders_its_frames(kitti_root, tmp_path) -> None:
    out = tmp_path / 'whole'
    render_kitti(kitti_root, [SEQUENCE], out, size=(64, 20))
    assert (out / 'imus/04.mat').read_bytes() == (kitti_root / 'imus/04.mat').read_bytes()
    assert (out / 'poses/04.txt').read_text() == (kitti_root / 'poses/04.txt').read_text()
    assert (out / 'sequences/04/times.txt').read_text() == (kitti_root / 'sequences/04/times.txt').read_text()
    assert len(list((out / 'sequences/04/image_2').iterdir())) == 271
    part = tmp_path / 'part'
    render_kitti(kitti_root, [SEQUENCE], part, frames=FRAMES, size=(64, 20))  # the same world: the same pixels
    for k in range(FRAMES[1] - FRAMES[0]):
        assert (part / f'sequences/04/image_2/{k:06d}.png').read_bytes() == \
            (out / f'sequences/04/image_2/{FRAMES[0] + k:06d}.png').read_bytes()
    native = tmp_path / 'native'
    render_kitti(kitti_root, [SEQUENCE], native, frames=(0, 1))
    assert (native / 'sequences/04/calib.txt').read_bytes() == shipped_calib(SEQUENCE).read_bytes()
    assert KittiSequence(native, SEQUENCE).image_size == NATIVE_SIZES[SEQUENCE]


@pytest.mark.parametrize('size', [None, (320, 96)], ids=['native', '320x96'])
def test_markers_land_where_P2_projects_them(kitti_root, size) -> None:
    """Unlit squares in front of the camera of 05 frame 100 at several depths and offsets: the centroid of each
    rendered square is P2's projection of its centre (OpenCV pixel centres; camera 2 is offset from camera 0)."""
    pose = read_poses(kitti_root / 'poses/05.txt')[100]
    width, height = size or NATIVE_SIZES['05']
    scale = np.array([[width / NATIVE_SIZES['05'][0]], [height / NATIVE_SIZES['05'][1]], [1.0]])
    P2 = read_calib(shipped_calib('05'))['P2'] * scale
    rng = np.random.default_rng(7)
    grid = np.stack(np.meshgrid(np.linspace(40, width - 40, 6), np.linspace(15, height - 15, 4)), -1).reshape(-1, 2)
    pixels = np.column_stack([grid + rng.uniform(-0.5, 0.5, grid.shape), np.ones(len(grid))])
    depth = rng.uniform(4, 40, len(grid))
    x_cam0 = np.linalg.solve(P2[:, :3], (pixels * depth[:, None]).T - P2[:, 3:]).T  # markers at those pixels
    side = 7 * depth / P2[0, 0]                                                   # about 7 px wide
    ctx = create_context()
    images = []
    try:
        for sign in (1.0, -1.0):  # the markers, then the same sky with the markers behind the camera
            points = (pose[:3, :3] @ (sign * x_cam0).T).T + pose[:3, 3]
            renderer = Renderer(ctx, marker_world(points, side, pose[:3, 0], pose[:3, 1]), P2, width, height)
            images.append(np.empty((height, width, 3), np.uint8))
            renderer.render(pose)
            renderer.read_into(images[-1])
            renderer.release()
    finally:
        ctx.release()
    mask = np.any(images[0] != images[1], axis=2).astype(np.uint8)
    count, labels, _, centroids = cv2.connectedComponentsWithStats(mask)
    assert count == len(grid) + 1, 'every marker a separate blob'
    projected = (P2 @ np.column_stack([x_cam0, np.ones(len(grid))]).T).T
    projected = projected[:, :2] / projected[:, 2:]
    found = np.array([centroids[labels[int(round(v)), int(round(u))]] for u, v in projected])
    error = found - projected
    assert np.abs(error).max() < 0.75, error                   # a hard-edged square's centroid: within +-0.5 px
    assert np.abs(error.mean(axis=0)).max() < 0.15, error.mean(axis=0)  # no systematic (e.g. half-pixel) offset


def test_nothing_stands_on_the_path_of_the_looping_sequence_00(kitti_root) -> None:
    """Exact horizontal distance from every resampled path point to every object triangle of the world of 00
    (loops, crossings): at least road half width + MARGIN."""
    poses = read_poses(kitti_root / 'poses/00.txt')
    world = generate_world(poses, seed=(0, 0))
    axes = np.stack([world.e1, world.e2])
    path = road_path(poses).points @ axes.T
    objects = ~np.isin(np.round(world.vertices[:, 10]), [Material.ROAD, Material.KERB, Material.SIDEWALK,
                                                         Material.TERRAIN])
    tris = ((world.vertices[objects, :3].astype(float) + world.origin) @ axes.T).reshape(-1, 3, 2)
    assert len(tris) > 10000
    clearance = world.half_width + MARGIN
    centre = tris.mean(axis=1)
    reach = np.linalg.norm(tris - centre[:, None], axis=2).max(axis=1)
    tree = cKDTree(path)
    pairs = [(t, p) for t, near in enumerate(tree.query_ball_point(centre, reach + clearance)) for p in near]
    t, p = np.array(pairs).T
    a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
    q = path[p]

    def segment(u, v):
        d = v - u
        along = np.clip(np.einsum('ij,ij->i', q - u, d) / np.maximum(np.einsum('ij,ij->i', d, d), 1e-12), 0, 1)
        return np.linalg.norm(q - u - along[:, None] * d, axis=1)

    def cross(u, v):
        return (v - u)[:, 0] * (q - u)[:, 1] - (v - u)[:, 1] * (q - u)[:, 0]

    signs = np.stack([cross(a, b), cross(b, c), cross(c, a)])
    inside = np.all(signs >= 0, axis=0) | np.all(signs <= 0, axis=0)
    distance = np.where(inside, 0.0, np.minimum(np.minimum(segment(a, b), segment(b, c)), segment(c, a)))
    assert distance.min() >= clearance - 1e-3, distance.min()


def test_the_other_pass_of_a_loop_that_does_not_close_in_height_is_left_out(kitti_root) -> None:
    """09 ends 3.2 m below where it started (ground truth): near its end the first frames' ground is not drawn, near
    its start the last frames', never the ground around the camera itself."""
    poses = read_poses(kitti_root / 'poses/09.txt')
    world = generate_world(poses, seed=(0, 9))
    path = road_path(poses)
    own = np.searchsorted(world.chunk_ids, np.floor((path.frame_s - path.s[0]) / 40.0))
    assert world.hidden[1582, own[0]] and world.hidden[0, own[-1]] and not world.hidden[800].any()
    assert not world.hidden[np.arange(len(poses)), own].any()


def test_kitti_to_bag_converts_a_rendered_root(rendered, tmp_path) -> None:
    bag = tmp_path / 'bag'
    assert bag_cli.main(['--kitti-root', str(rendered), '--sequence', SEQUENCE, '--out', str(bag), '--quiet']) == 0
    data = read_bag(bag)
    assert len(data.images) == 4 and data.images[0].shape == (SIZE[1], SIZE[0], 3)
    assert data.image_size == SIZE and len(data.imu_stamps) == 31


def _error(argv: list[str], capsys) -> str:
    assert cli.main(argv) == 2
    return capsys.readouterr().err


def test_clear_errors_and_nothing_left_behind(kitti_root, tmp_path, capsys) -> None:
    out = tmp_path / 'out'
    base = ['--kitti-root', str(kitti_root), '--out', str(out), '--quiet']
    assert 'no calibration shipped for sequence \'11\'' in _error([*base, '--sequences', '11'], capsys)
    assert f'times file not found: {kitti_root / "sequences/03/times.txt"}' in _error([*base, '--sequences', '03'],
                                                                                      capsys)
    assert 'inside the 271 frames of sequence 04' in _error([*base, '--sequences', '04', '--frames', '5:3'], capsys)
    assert '0 <= START < STOP <= 271' in _error([*base, '--sequences', '04', '--frames', '0:272'], capsys)
    partial = tmp_path / 'partial'
    shutil.copytree(kitti_root / 'sequences' / '07', partial / 'sequences' / '07')
    shutil.copytree(kitti_root / 'imus', partial / 'imus')
    missing = _error(['--kitti-root', str(partial), '--out', str(out), '--sequences', '07'], capsys)
    assert f'ground-truth poses file not found: {partial / "poses" / "07.txt"}' in missing
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ['partial']
    for bad in ('320', '0x96', 'axb', '9000x10'):
        with pytest.raises(SystemExit):
            cli.build_parser().parse_args(['--sequences', '04', '--out', 'x', '--size', bad])
        assert '--size' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(['--sequences', '04', '--out', 'x', '--frames', '3'])
    assert 'START:STOP' in capsys.readouterr().err


def test_existing_output_is_refused_unless_overwrite(kitti_root, tmp_path) -> None:
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'keep.txt').write_text('mine')
    with pytest.raises(RenderError, match='exists and is not empty'):
        _render(kitti_root, out)
    assert (out / 'keep.txt').read_text() == 'mine'
    _render(kitti_root, out, overwrite=True)
    assert not (out / 'keep.txt').exists() and (out / 'sequences/04/image_2/000003.png').is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out']


def test_console_script_help() -> None:
    result = subprocess.run([console_script('vift_render_kitti'), '--help'], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0 and result.stdout.startswith('usage: vift_render_kitti')
    for option in ('--kitti-root', '--sequences', '--frames', '--seed', '--out', '--size', '--overwrite'):
        assert option in result.stdout
