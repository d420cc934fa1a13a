"""Write a KITTI odometry root of synthetic camera-2 images rendered along real ground-truth paths.

Input (``kitti_root``): ``poses/XX.txt``, ``sequences/XX/times.txt``, ``imus/XX.mat``; the calibration comes from
the package (``vift_ros/data/calib``). Output: ``sequences/XX/{image_2/NNNNNN.png, times.txt, calib.txt}``,
``poses/XX.txt``, ``imus/XX.mat``. Times and pose lines are copied verbatim (a frame selection keeps their values,
renumbers the images from 0), the IMU rows are the real ones (the whole file byte for byte, or rows ``10 A`` ..
``10 (B - 1)`` of a selection ``A:B``). With ``camera_effects`` (a seed) every sequence is seen through a camera drawn
by :meth:`~vift_ros.render.camera_effects.CameraEffects.sample` (grey, exposure, gamma, noise, blur, vignetting,
JPEG; its settings in ``sequences/XX/camera.json``). The root is built in a hidden ``.NAME.*.partial`` folder next
to ``out`` and renamed when complete; a failure leaves nothing.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import moderngl
import numpy as np
import scipy.io
from tqdm import tqdm

from vift_ros.data.kitti import (
    IMU_KEY,
    IMU_ROWS_PER_FRAME,
    KittiDataError,
    KittiSequence,
    parse_frame_range,
    read_calib,
    select_frames,
)
from vift_ros.render.camera_effects import CameraEffects
from vift_ros.render.gl import Renderer, create_context
from vift_ros.render.world import generate_world

CALIB_DIR = Path(__file__).resolve().parents[1] / 'data' / 'calib'
# Image size (width, height) of the KITTI odometry sequences, by their calibration.
NATIVE_SIZES = {**dict.fromkeys(('00', '01', '02'), (1241, 376)), '03': (1242, 375),
                **dict.fromkeys(('04', '05', '06', '07', '08', '09', '10'), (1226, 370))}
MAX_SIZE = 8192
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
PNG_WORKERS = 2


class RenderError(ValueError):
    """A missing or malformed input, a bad option, or an output that would be overwritten."""


@dataclass(frozen=True)
class SequenceSummary:
    sequence: str
    frames: range
    size: tuple[int, int]
    seconds: float

    @property
    def frames_per_s(self) -> float:
        return len(self.frames) / self.seconds if self.seconds > 0 else float('inf')


def parse_size(text: str) -> tuple[int, int]:
    """``WxH`` -> (width, height), both 1..MAX_SIZE."""
    width, sep, height = text.lower().partition('x')
    try:
        if not sep:
            raise ValueError
        size = int(width), int(height)
    except ValueError:
        raise RenderError(f'--size must be WIDTHxHEIGHT (e.g. 320x96), got {text!r}') from None
    if not all(1 <= v <= MAX_SIZE for v in size):
        raise RenderError(f'--size {text}: width and height must be 1..{MAX_SIZE}')
    return size


def parse_frames(text: str) -> tuple[int | None, int | None]:
    """``START:STOP`` (either may be empty) -> (start, stop); checked against the sequence by :func:`select`."""
    try:
        return parse_frame_range(text)
    except ValueError as err:
        raise RenderError(str(err)) from None


def shipped_calib(sequence: str) -> Path:
    """The packaged official ``calib.txt`` of a sequence (00-10)."""
    path = CALIB_DIR / sequence / 'calib.txt'
    if sequence not in NATIVE_SIZES or not path.is_file():
        raise RenderError(f'no calibration shipped for sequence {sequence!r} (shipped: '
                          f'{", ".join(sorted(NATIVE_SIZES))}, in {CALIB_DIR})')
    return path


def scaled_calib(path: Path, scale_x: float, scale_y: float) -> tuple[str, dict[str, np.ndarray]]:
    """``calib.txt`` text and matrices with rows 0 and 1 of every matrix scaled by ``scale_x`` / ``scale_y``
    (the intrinsics of images resized by those factors); unscaled, the file's own text."""
    calib = read_calib(path)
    if (scale_x, scale_y) == (1.0, 1.0):
        return path.read_text(), calib
    scaled = {key: P * np.array([[scale_x], [scale_y], [1.0]]) for key, P in calib.items()}
    text = ''.join(f'{key}: ' + ' '.join(f'{v:.12e}' for v in P.ravel()) + '\n' for key, P in scaled.items())
    return text, scaled


def _lines(path: Path, what: str) -> list[str]:
    if not path.is_file():
        raise RenderError(f'{what} file not found: {path}')
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def _imu_bytes(path: Path, imu: np.ndarray, rows: range, whole: bool) -> bytes:
    """The input ``.mat`` itself, or the selected rows under the same variable name (MATLAB 5, fixed header)."""
    if whole:
        return path.read_bytes()
    stream = io.BytesIO()
    scipy.io.savemat(stream, {IMU_KEY: imu[rows.start:rows.stop]}, do_compression=True)
    data = bytearray(stream.getvalue())
    header = f'MATLAB 5.0 MAT-file, vift_render_kitti: rows {rows.start}-{rows.stop - 1} of {path.name}'
    data[:116] = header.encode('ascii')[:116].ljust(116)  # the text header holds a timestamp: keep bytes stable
    return bytes(data)


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image, PNG_PARAMS):
        raise RenderError(f'cannot write {path}')


def _check_out(out: Path, overwrite: bool) -> None:
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise RenderError(f'{out} exists and is not a folder')
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise RenderError(f'{out} exists and is not empty; pass --overwrite (overwrite=True) to replace it')


@dataclass(frozen=True)
class _Input:
    sequence: str
    seq: KittiSequence
    times: list[str]
    poses: list[str]
    frames: range
    calib: Path


def _load(root: Path, sequence: str, frames: tuple[int | None, int | None] | None) -> _Input:
    calib = shipped_calib(sequence)
    times = _lines(root / 'sequences' / sequence / 'times.txt', 'times')
    poses = _lines(root / 'poses' / f'{sequence}.txt', 'ground-truth poses')
    imu = root / 'imus' / f'{sequence}.mat'
    if not imu.is_file():
        raise RenderError(f'IMU file not found: {imu}')
    try:
        seq = KittiSequence(root, sequence, camera=None, imu_path=imu)
    except KittiDataError as err:
        raise RenderError(str(err)) from None
    try:
        selected = select_frames(frames, seq.num_frames, sequence)
    except KittiDataError as err:
        raise RenderError(f'--{err}') from None
    return _Input(sequence, seq, times, poses, selected, calib)


def _render_sequence(ctx: moderngl.Context, item: _Input, root: Path, seed: int, size: tuple[int, int] | None,
                     bar: tqdm, camera_effects: int | None = None) -> SequenceSummary:
    started = time.perf_counter()
    native = NATIVE_SIZES[item.sequence]
    width, height = size or native
    calib_text, calib = scaled_calib(item.calib, width / native[0], height / native[1])
    folder = root / 'sequences' / item.sequence
    (folder / 'image_2').mkdir(parents=True)
    (root / 'poses').mkdir(exist_ok=True)
    (root / 'imus').mkdir(exist_ok=True)
    frames = item.frames
    whole = len(frames) == item.seq.num_frames
    (folder / 'times.txt').write_text('\n'.join(item.times[frames.start:frames.stop]) + '\n')
    (folder / 'calib.txt').write_text(calib_text)
    (root / 'poses' / f'{item.sequence}.txt').write_text('\n'.join(item.poses[frames.start:frames.stop]) + '\n')
    rows = range(IMU_ROWS_PER_FRAME * frames.start, IMU_ROWS_PER_FRAME * (frames.stop - 1) + 1)
    (root / 'imus' / f'{item.sequence}.mat').write_bytes(_imu_bytes(item.seq.imu_path, item.seq.imu, rows, whole))

    camera = None
    if camera_effects is not None:
        noise = np.random.default_rng([camera_effects, int(item.sequence)])
        camera = CameraEffects.sample(noise)
        (folder / 'camera.json').write_text(json.dumps(asdict(camera), indent=2) + '\n')
    world = generate_world(item.seq.poses, seed=(seed, int(item.sequence)))
    renderer = Renderer(ctx, world, calib['P2'], width, height)
    ring = 2 * PNG_WORKERS + 1
    buffers = [np.empty((height, width, 3), np.uint8) for _ in range(ring)]
    pending: list[Future | None] = [None] * ring
    try:
        with ThreadPoolExecutor(PNG_WORKERS) as pool:
            for k, frame in enumerate(frames):
                slot = k % ring
                if pending[slot] is not None:
                    pending[slot].result()
                renderer.render(item.seq.poses[frame], world.hidden[frame])
                renderer.read_into(buffers[slot])
                if camera is not None:  # the buffer is BGR, as PNG writing takes it
                    buffers[slot][...] = camera.apply(buffers[slot][..., ::-1], noise)[..., ::-1]
                pending[slot] = pool.submit(_write_png, folder / 'image_2' / f'{k:06d}.png', buffers[slot])
                bar.update(1)
            for job in pending:
                if job is not None:
                    job.result()
    finally:
        renderer.release()
    return SequenceSummary(item.sequence, frames, (width, height), time.perf_counter() - started)


def render_kitti(kitti_root: str | Path, sequences: list[str], out: str | Path, *, seed: int = 0,
                 frames: tuple[int | None, int | None] | None = None, size: tuple[int, int] | None = None,
                 overwrite: bool = False, progress: bool = False, camera_effects: int | None = None
                 ) -> list[SequenceSummary]:
    """Render ``sequences`` of ``kitti_root`` into the KITTI root ``out`` (see the module docstring). ``frames``
    = (start, stop) applies to every sequence; ``size`` = (width, height), default each sequence's own."""
    root, out = Path(kitti_root), Path(out)
    if not sequences:
        raise RenderError('no sequence given')
    if len(set(sequences)) != len(sequences):
        raise RenderError(f'a sequence is given twice: {" ".join(sequences)}')
    if size is not None and not all(isinstance(v, int) and 1 <= v <= MAX_SIZE for v in size):
        raise RenderError(f'size must be two integers 1..{MAX_SIZE}, got {size}')
    _check_out(out, overwrite)
    inputs = [_load(root, sequence, frames) for sequence in sequences]
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', suffix='.partial', dir=out.parent))
    ctx = create_context()
    try:
        built = staging / 'root'
        built.mkdir()
        with tqdm(total=sum(len(i.frames) for i in inputs), unit='frame', disable=not progress,
                  desc=f'render -> {out.name}') as bar:
            summaries = [_render_sequence(ctx, item, built, seed, size, bar, camera_effects) for item in inputs]
        if out.exists():
            os.replace(out, staging / 'previous')
        os.replace(built, out)
    finally:
        ctx.release()
        shutil.rmtree(staging, ignore_errors=True)
    return summaries
