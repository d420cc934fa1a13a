"""The real-snippet report (``vift_eval --real-snippets``): every model on the real KITTI frames that ship with
vift_ros, scored against the ground truth.

Snippets (:data:`SNIPPETS`): 06 and 01 grey (frames 0-50 of ``data/kitti_gray51``, ``image_0`` copied to three
channels and ``P2 := P0``, as a colour model sees a grey camera), 00 and 08 colour (frames 0-9 of
``data/kitti_colour10``, ``image_2`` as is), each with the real ``.mat`` IMU and ground truth of ``data/kitti``.
:func:`build_snippet` lays each out as a KITTI root; :func:`score_snippet` streams a model through its engine from
frame 0 as the node does (the filters with the ``.mat`` data's IMU time offset, VIFT networks with none) and
reports ATE, end error, path-length ratio, the worst per-frame rotation error, NEES (``None`` without covariances),
the filter's accepted / rejected updates per cue and, for the fused VIO, how far its network's and its road plane's
speeds read from the ground truth's. Each snippet also checks its ground truth: over how many of
its first intervals it turns at one constant rate (:func:`constant_motion_intervals`: KITTI's poses do so over the
first 13 intervals of 00 and 11 of 06, where the gyro sees the rate change by up to 1 degree/s) and how far above
the camera's optical axis it travels (:func:`travel_above_axis`: within 2.6 degrees on 99 % of the frames of 00,
01, 05 and 06, 13-18 degrees over the first frames of 08), so that errors and NEES against it are read as what
they are.
"""
from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import scipy.io
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from vift_ros.checkpoints import kind_of, load_model, make_engine
from vift_ros.data import KittiSequence, read_calib, read_poses, read_times
from vift_ros.data.kitti import IMU_KEY, IMU_ROWS_PER_FRAME, KITTI_MAT_IMU_TIME_OFFSET_S, read_imu_mat
from vift_ros.engines.fused import FusedOdometry, run_fused
from vift_ros.engines.offline import run_engine
from vift_ros.eval.metrics import ate, interval_speeds, nees, update_counts
from vift_ros.geometry import chain_poses, relative_poses, rotation_angle

MODELS = ('inertial', 'vio-ekf-rendered', 'vio-rendered')
CUE_NAMES = {'visual_speed': 'the network', 'road_plane': 'the road plane'}
TRAVEL_OFF_AXIS_DEG = 5.0  # a camera on a car moves within 2.6 degrees of its optical axis (p99, KITTI 00 01 05 06)


@dataclass(frozen=True)
class Snippet:
    """Frames ``0 .. frames-1`` of ``sequence`` from the image folder ``camera`` of ``data/<images>``."""

    sequence: str
    images: str
    camera: str
    frames: int

    @property
    def name(self) -> str:
        return f"{self.sequence} {'grey' if self.camera in ('image_0', 'image_1') else 'colour'}"


SNIPPETS = (Snippet('06', 'kitti_gray51', 'image_0', 51), Snippet('01', 'kitti_gray51', 'image_0', 51),
            Snippet('00', 'kitti_colour10', 'image_2', 10), Snippet('08', 'kitti_colour10', 'image_2', 10))


def build_snippet(data: Path, snippet: Snippet, out: Path) -> Path:
    """A KITTI root under ``out`` with the snippet's frames as ``image_2`` (grey copied to three channels,
    ``P2 := P0``), its times, ground truth and IMU rows; returns the root."""
    seq, n = snippet.sequence, snippet.frames
    source = data / snippet.images / 'sequences' / seq
    root = out / f'{seq}_{snippet.camera}'
    if root.exists():
        shutil.rmtree(root)
    target = root / 'sequences' / seq
    (target / 'image_2').mkdir(parents=True)
    for k in range(n):
        png = source / snippet.camera / f'{k:06d}.png'
        if snippet.camera == 'image_2':
            shutil.copyfile(png, target / 'image_2' / png.name)
        else:
            grey = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
            if grey is None:
                raise ValueError(f'cannot read {png}')
            cv2.imwrite(str(target / 'image_2' / png.name), cv2.merge([grey, grey, grey]))
    calib = read_calib(source / 'calib.txt')
    if snippet.camera != 'image_2':
        calib['P2'] = calib[f'P{snippet.camera[-1]}']
    (target / 'calib.txt').write_text(''.join(f'{key}: ' + ' '.join(f'{v:.12e}' for v in matrix.ravel()) + '\n'
                                              for key, matrix in calib.items()))
    times = read_times(source / 'times.txt')[:n]
    (target / 'times.txt').write_text(''.join(f'{t:.6e}\n' for t in times))
    poses = read_poses(data / 'kitti' / 'poses' / f'{seq}.txt')[:n]
    (root / 'poses').mkdir()
    (root / 'poses' / f'{seq}.txt').write_text(''.join(' '.join(f'{v:.9e}' for v in pose[:3].ravel()) + '\n'
                                                       for pose in poses))
    imu = read_imu_mat(data / 'kitti' / 'imus' / f'{seq}.mat')[:IMU_ROWS_PER_FRAME * (n - 1) + 1]
    (root / 'imus').mkdir()
    scipy.io.savemat(root / 'imus' / f'{seq}.mat', {IMU_KEY: imu})
    return root


def constant_motion_intervals(poses: np.ndarray, tolerance_deg: float = 5e-3) -> int:
    """How many leading frame intervals of ``poses`` (N, 4, 4) turn by one rotation: each relative rotation within
    ``tolerance_deg`` of the one before (a real car's changes by 0.03-0.4 degrees from one 0.1 s interval to the
    next); 1 where the rotation rate changes from the start."""
    rel = relative_poses(poses)[:, :3, :3]
    change = Rotation.from_matrix(np.swapaxes(rel[:-1], 1, 2) @ rel[1:]).magnitude()  # accurate near 0, unlike arccos
    moved = np.flatnonzero(np.degrees(change) > tolerance_deg)
    return int(moved[0]) + 1 if len(moved) else len(rel)


def travel_above_axis(poses: np.ndarray, min_step: float = 0.3) -> float:
    """The largest angle (degrees) by which a frame interval of ``poses`` (N, 4, 4; camera axes, y down) moves above
    (or below: negative) the camera's optical axis, over intervals longer than ``min_step`` m; NaN without one."""
    t = relative_poses(poses)[:, :3, 3]
    moved = np.linalg.norm(t, axis=1) > min_step
    if not moved.any():
        return float('nan')
    angles = np.degrees(np.arctan2(-t[moved, 1], t[moved, 2]))
    return float(angles[np.argmax(np.abs(angles))])


def _path_length(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def score_snippet(model: Any, root: Path, sequence: str) -> dict[str, Any]:
    """One model streamed over one snippet root (module docstring): the metrics of the report."""
    uses_images = model.modality != 'inertial'
    seq = KittiSequence(root, sequence, camera='image_2' if uses_images else None)
    is_filter = kind_of(model).is_filter
    engine = make_engine(model, imu_time_offset=KITTI_MAT_IMU_TIME_OFFSET_S if is_filter else 0.0)
    if uses_images:
        width, height = seq.image_size
        engine.set_camera(seq.projection[:, :3], (width, height))
    fused = isinstance(engine, FusedOdometry)
    run = (run_fused(engine, seq.load_image, seq.imu, seq.times) if fused
           else run_engine(engine, seq.times, seq.imu, seq.load_image if uses_images else None))
    gt = seq.poses
    est = chain_poses(run['rel'], start=gt[0])
    rotation_error = np.degrees(rotation_angle(relative_poses(gt), relative_poses(est)))
    nees_rel, nees_pose = (None, None) if run['rel_cov'] is None else nees(gt, est, run['rel_cov'], run['pos_cov'])
    length = _path_length(gt)
    return {'frames': len(gt), 'path_m': length, 'ate_m': ate(gt, est),
            'end_error_m': float(np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3])),
            'length_ratio': _path_length(est) / length if length > 0 else None,
            'ate_pct_of_path': 100.0 * ate(gt, est) / length if length > 0 else None,
            'max_rotation_error_deg': float(rotation_error.max()), 'nees': nees_rel, 'nees_pose': nees_pose,
            'update_counts': update_counts(engine),
            'cue_speed_error': _cue_speed_errors(run, gt, seq.times) if fused else {}}


def _cue_speed_errors(run: dict[str, np.ndarray], gt: np.ndarray, times: Sequence[float]) -> dict[str, dict]:
    """How far the fused VIO's two speed measurements read from the ground truth's speed (where it moves faster than
    0.5 m/s): per cue the frames it measured (the road plane: those with a contrast above 0, the ones it gives the
    filter) and the median of (measured - true) / true."""
    true = interval_speeds(gt, times)
    measured = {'visual_speed': (run['visual_speed'], np.isfinite(run['visual_speed'])),
                'road_plane': (run['ground_speed'],
                               np.isfinite(run['ground_speed']) & (np.nan_to_num(run['ground_contrast']) > 0))}
    out = {}
    for cue, (speed, valid) in measured.items():
        used = valid & (true > 0.5)
        relative = (speed[used] - true[used]) / true[used]
        out[cue] = {'frames': int(used.sum()),
                    'median_relative_error': float(np.median(relative)) if used.any() else None}
    return out


def real_snippets(data: str | Path, out: str | Path, models: Sequence[str] = MODELS,
                  progress: bool = True) -> dict[str, Any]:
    """The report: ``{'snippets': {name: {'sequence', 'camera', 'frames', 'path_m', 'models': {model: metrics}}}}``
    for every snippet of :data:`SNIPPETS` under ``data`` (the repository's ``data/``) and every model of
    ``models`` (packaged names or checkpoint paths); the snippet roots are built under ``out``."""
    data, out = Path(data), Path(out)
    loaded = {name: load_model(name) for name in models}
    report: dict[str, Any] = {'models': list(models), 'snippets': {}}
    for snippet in tqdm(SNIPPETS, desc='snippets', unit='snippet', disable=not progress):
        root = build_snippet(data, snippet, out)
        gt = KittiSequence(root, snippet.sequence, camera=None).poses
        entry = {'sequence': snippet.sequence, 'camera': snippet.camera, 'frames': snippet.frames, 'models': {},
                 'constant_gt_intervals': constant_motion_intervals(gt),
                 'gt_travel_above_axis_deg': travel_above_axis(gt)}
        for name, model in loaded.items():
            entry['models'][name] = score_snippet(model, root, snippet.sequence)
        entry['path_m'] = next(iter(entry['models'].values()))['path_m']
        report['snippets'][snippet.name] = entry
    return report


def format_report(report: dict[str, Any]) -> str:
    """Markdown: one row per snippet and model, then a line for each snippet whose ground truth turns at a constant
    rate over more than one interval or travels more than 5 degrees off the camera's optical axis."""
    def cell(value: Any, digits: int = 2) -> str:
        return 'n/a' if value is None else f'{value:.{digits}f}'

    lines = ['| snippet | path (m) | model | ATE (m) | ATE (% of path) | end error (m) | length ratio | worst frame '
             'rotation error (°) | NEES | updates rejected / accepted |', '|' + '---|' * 10]
    notes = []
    for name, entry in report['snippets'].items():
        for model, m in entry['models'].items():
            counts = ', '.join(f"{cue} {c['rejected']}/{c['accepted']}" for cue, c in m['update_counts'].items())
            lines.append(f"| {name} | {cell(entry['path_m'], 1)} | {model} | {cell(m['ate_m'])} | "
                         f"{cell(m['ate_pct_of_path'], 1)} | {cell(m['end_error_m'])} | {cell(m['length_ratio'])} | "
                         f"{cell(m['max_rotation_error_deg'])} | {cell(m['nees'])} | {counts or 'n/a'} |")
        said = []
        if entry['constant_gt_intervals'] > 1:
            said.append(f"turns at one constant rate over the first {entry['constant_gt_intervals']} of its "
                        f"{entry['frames'] - 1} intervals")
        if abs(entry['gt_travel_above_axis_deg']) > TRAVEL_OFF_AXIS_DEG:
            said.append(f"travels up to {entry['gt_travel_above_axis_deg']:.1f}° above the camera's optical axis")
        if said:
            notes.append(f"- {name}: the ground truth {' and '.join(said)}.")
        for model, m in entry['models'].items():
            cues = m.get('cue_speed_error') or {}
            read = [f"{CUE_NAMES[cue]} {c['median_relative_error'] * 100:+.0f} % ({c['frames']} frames)"
                    for cue, c in cues.items() if c['median_relative_error'] is not None]
            if read:
                notes.append(f"- {name}, {model}: median speed error against the ground truth's: {', '.join(read)}.")
    return '\n'.join(lines) + '\n' + ('\n' + '\n'.join(notes) + '\n' if notes else '')


__all__ = ['MODELS', 'SNIPPETS', 'TRAVEL_OFF_AXIS_DEG', 'Snippet', 'build_snippet', 'constant_motion_intervals',
           'format_report', 'real_snippets', 'score_snippet', 'travel_above_axis']
