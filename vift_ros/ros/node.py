"""vift_node: VIFT visual-inertial odometry as a ROS 2 node.

Callbacks only buffer: images go to a bounded frame queue, IMU samples to an :class:`ImuBuffer`. One worker thread
takes frames in order, waits (bounded) until the IMU covers each frame interval, resamples the interval to the model's
11 samples, runs :class:`StreamingVIO` and publishes ``nav_msgs/Odometry``, ``~/path``, TF and ``/diagnostics``.

Window and trajectory rules:

- The model needs consecutive frames. A dropped frame (queue overflow, IMU timeout), an IMU gap, or a frame gap
  larger than ``max_frame_gap`` or than 1.6 times the usual interval (a frame lost upstream) starts a new window;
  the published pose carries on from the last one (``odom`` stays continuous, REP-105), only the window restarts.
- ``~/reset`` and a backwards jump of the input time (a looping bag) also restart the trajectory at identity.
- Duplicate and slightly out-of-order stamps are dropped and counted.

Covariance (row-major 6x6, REP-103 order x, y, z, roll, pitch, yaw, in ``base_frame`` axes): the pose covariance is
``pose_covariance_diagonal * n`` with ``n`` the frames since the trajectory started (per-frame variances add up like
a random walk), the twist covariance ``twist_covariance_diagonal``; both times ``warmup_covariance_scale`` while the
window is still filling. VIFT gives no uncertainty, so these are documented priors, never zero or NaN.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import Image, Imu
from std_srvs.srv import Trigger

from vift_ros.geometry import (T_BASE_CAMERA_KITTI, camera_to_base, invert_se3, matrix_to_quaternion, pose6_to_matrix,
                               quaternion_to_matrix)
from vift_ros.inference.imu import ImuBuffer, ImuBufferConfig, ImuCoverageError, ImuError, NS_PER_S
from vift_ros.ros.conversions import (UnsupportedEncodingError, body_twist, extrinsic_to_matrix,
                                      image_to_numpy, imu_to_numpy, ns_to_stamp, odometry_message, pose_stamped,
                                      stamp_to_ns, transform_stamped)

NODE_NAME = 'vift_node'
QOS_CHOICES = ('sensor_data', 'reliable')
DEVICES = ('auto', 'cpu', 'cuda')
STALE_INPUT_S = 5.0
SKIPPED_FRAME_RATIO = 1.6  # an interval this much above the usual one means a frame was lost upstream

_KITTI_CAMERA_EXTRINSIC = [0.0, 0.0, 0.0, *matrix_to_quaternion(T_BASE_CAMERA_KITTI[:3, :3]).tolist()]


def _param(default: Any, description: str) -> Any:
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={'description': description})
    return field(default=default, metadata={'description': description})


@dataclass
class NodeConfig:
    """Every ROS parameter of vift_node (name, default, description); declared and logged at start-up."""

    model_path: str = _param('default', "checkpoint: 'default' (the packaged model), a file path, or 'random' "
                                        "(seeded random paper-size weights: tests and benchmarks only)")
    device: str = _param('auto', "torch device: 'auto' (cuda if available), 'cpu' or 'cuda'")
    num_threads: int = _param(0, 'torch CPU threads for inference; 0 = torch default (all cores)')
    image_topic: str = _param('/camera/image_raw', 'sensor_msgs/Image input (mono8, rgb8, bgr8, rgba8, bgra8)')
    imu_topic: str = _param('/imu/data', 'sensor_msgs/Imu input (linear_acceleration with gravity, angular_velocity)')
    odom_topic: str = _param('/odom', 'nav_msgs/Odometry output, one per processed frame after the first')
    odom_frame: str = _param('odom', 'header.frame_id of the odometry (the base frame at the first frame)')
    base_frame: str = _param('base_link', 'child_frame_id of the odometry (REP-103: x forward, y left, z up)')
    camera_extrinsic: list = _param(_KITTI_CAMERA_EXTRINSIC,
                                    'pose of the camera optical frame in base_frame, [x, y, z, qx, qy, qz, qw]; '
                                    'default: camera at the base origin looking forward (KITTI)')
    imu_orientation: list = _param([0.0, 0.0, 0.0, 1.0],
                                   'rotation of the IMU frame in the body frame VIFT was trained in (x forward, '
                                   'y left, z up, as KITTI OXTS), [qx, qy, qz, qw]; applied to every IMU sample')
    image_qos: str = _param('sensor_data', "image subscription reliability: 'sensor_data' (best effort, receives "
                                           "from any publisher) or 'reliable'")
    image_queue_depth: int = _param(5, 'image subscription KEEP_LAST depth')
    imu_qos: str = _param('reliable', "IMU subscription reliability: 'reliable' or 'sensor_data' (needed for "
                                      "best-effort IMU publishers)")
    imu_queue_depth: int = _param(1000, 'IMU subscription KEEP_LAST depth (covers seconds of IMU)')
    window_size: int = _param(0, 'latents in the rolling window; 0 = the checkpoint value (11 ours, 10 official)')
    imu_buffer_sec: float = _param(10.0, 'IMU history kept [s]')
    max_imu_wait: float = _param(0.5, 'longest wait for the IMU to cover an image [s, wall time]; then it is dropped')
    max_imu_gap: float = _param(0.05, 'largest IMU gap interpolated across inside a frame interval [s]; larger gaps '
                                      'restart the window')
    max_frame_gap: float = _param(0.5, 'frame interval above which the window restarts, and backwards time jump '
                                       'above which the trajectory restarts [s]')
    imu_samples_per_step: int = _param(10, 'inertial-only models: one step per this many IMU messages (10 = 10 Hz '
                                           'frames from a 100 Hz IMU, as trained)')
    min_frame_interval: float = _param(0.0, 'images closer than this to the last used one are skipped [s]; VIFT '
                                            'was trained on 10 Hz frames, so use ~0.09 for faster cameras')
    max_queue: int = _param(5, 'frames waiting for inference; beyond it the oldest are dropped and the window restarts')
    pose_covariance_diagonal: list = _param([1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5],
                                            'pose variance added per frame [m^2 x3, rad^2 x3] (x y z roll pitch yaw)')
    twist_covariance_diagonal: list = _param([0.04, 0.04, 0.04, 1e-3, 1e-3, 1e-3],
                                             'twist variance [(m/s)^2 x3, (rad/s)^2 x3]')
    warmup_covariance_scale: float = _param(100.0, 'covariance multiplier while the window is filling')
    publish_tf: bool = _param(True, 'broadcast odom_frame -> base_frame on /tf (needs tf2_ros)')
    path_max_size: int = _param(1024, 'poses kept in ~/path')
    diagnostics_period: float = _param(1.0, '/diagnostics publishing period [s, wall time]')

    def validate(self) -> None:
        """Raise ValueError naming the first parameter with a bad value."""
        def bad(name: str, expected: str) -> ValueError:
            return ValueError(f'parameter {name}={getattr(self, name)!r}: expected {expected}')
        if self.device not in DEVICES:
            raise bad('device', ' | '.join(DEVICES))
        for name in ('image_qos', 'imu_qos'):
            if getattr(self, name) not in QOS_CHOICES:
                raise bad(name, ' | '.join(QOS_CHOICES))
        for name in ('image_queue_depth', 'imu_queue_depth', 'max_queue', 'path_max_size', 'imu_samples_per_step'):
            if getattr(self, name) < 1:
                raise bad(name, 'an integer >= 1')
        if self.num_threads < 0:
            raise bad('num_threads', '0 (torch default) or a positive integer')
        if self.window_size < 0:
            raise bad('window_size', '0 (checkpoint value) or a positive integer')
        if not (np.isfinite(self.min_frame_interval) and self.min_frame_interval >= 0):
            raise bad('min_frame_interval', 'a number >= 0')
        quat = np.asarray(self.imu_orientation, dtype=np.float64)
        if quat.shape != (4,) or not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-9:
            raise bad('imu_orientation', '4 finite numbers [qx, qy, qz, qw], not all zero')
        for name in ('imu_buffer_sec', 'max_imu_wait', 'max_imu_gap', 'max_frame_gap', 'diagnostics_period',
                     'warmup_covariance_scale'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise bad(name, 'a positive number')
        for name in ('pose_covariance_diagonal', 'twist_covariance_diagonal'):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (6,) or not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise bad(name, '6 positive finite numbers')
        for name in ('image_topic', 'imu_topic', 'odom_topic', 'odom_frame', 'base_frame'):
            if not getattr(self, name):
                raise bad(name, 'a non-empty name')
        try:
            extrinsic_to_matrix(self.camera_extrinsic)
        except ValueError as err:
            raise ValueError(f'parameter camera_extrinsic: {err}') from None


def parameter_table() -> list[tuple[str, Any, str]]:
    """``(name, default, description)`` of every parameter, in declaration order."""
    defaults = NodeConfig()
    return [(f.name, getattr(defaults, f.name), f.metadata['description']) for f in dataclasses.fields(NodeConfig)]


def _type_name(default: Any) -> str:
    if isinstance(default, list):
        return f'a list of {len(default)} numbers'
    return {bool: 'true or false', int: 'an integer', float: 'a number', str: 'a string'}[type(default)]


def _coerce(value: Any, default: Any) -> Any:
    """``value`` as the type of ``default`` (ints are accepted for floats); TypeError when it does not fit."""
    def number(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(v)
        return float(v)
    if isinstance(default, list):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise TypeError(value)
        return [number(v) for v in value]
    if isinstance(default, float):
        return number(value)
    if type(value) is not type(default):
        raise TypeError(value)
    return value


class NodeSetupError(RuntimeError):
    """The node cannot start: bad parameter, unloadable model, unavailable device."""


def _qos(kind: str, depth: int) -> QoSProfile:
    reliability = ReliabilityPolicy.BEST_EFFORT if kind == 'sensor_data' else ReliabilityPolicy.RELIABLE
    return QoSProfile(depth=depth, reliability=reliability)


def _resolve_device(name: str) -> str:
    if name == 'auto':
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    if name == 'cuda' and not torch.cuda.is_available():
        raise NodeSetupError("parameter device='cuda' but torch sees no CUDA device; use device:=cpu or auto")
    return name


@dataclass
class _Frame:
    stamp_ns: int
    pixels: np.ndarray | None  # None for inertial-only steps
    encoding: str
    received: float  # time.monotonic() at receipt


@dataclass
class _Stats:
    """Counts since start (``total``) and since the last diagnostics message (``period``)."""

    images: int = 0
    imu: int = 0
    odom: int = 0
    skipped: int = 0
    latency_s: list = field(default_factory=list)
    drops: dict = field(default_factory=dict)
    resets: dict = field(default_factory=dict)

    def count(self, table: str, reason: str) -> None:
        counts = getattr(self, table)
        counts[reason] = counts.get(reason, 0) + 1


class VIFTNode(Node):
    """The odometry node. Construct after ``rclpy.init``; raises :class:`NodeSetupError` when it cannot start."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.config = self._declare_parameters()
        self._log_parameters()
        device = _resolve_device(self.config.device)
        if self.config.num_threads:
            torch.set_num_threads(self.config.num_threads)
        self.model, self.engine = self._load_engine(device)
        self.inertial = self.model.config.modality == 'inertial'
        self._t_base_camera = extrinsic_to_matrix(self.config.camera_extrinsic)
        self._r_body_imu = quaternion_to_matrix(np.asarray(self.config.imu_orientation, dtype=np.float64))
        self._pose_cov_diag = np.asarray(self.config.pose_covariance_diagonal, dtype=np.float64)
        self._twist_cov_diag = np.asarray(self.config.twist_covariance_diagonal, dtype=np.float64)

        # State shared between callbacks and the worker, guarded by _cond.
        self._cond = threading.Condition()
        self._pending: deque[_Frame] = deque()
        self._imu = ImuBuffer(ImuBufferConfig(horizon_ns=int(self.config.imu_buffer_sec * NS_PER_S),
                                              max_gap_ns=int(self.config.max_imu_gap * NS_PER_S)))
        self._last_image_ns: int | None = None
        self._imu_since_step = 0
        self._window_reset: str | None = None  # reason, applied by the worker before the next frame
        self._trajectory_reset: str | None = None
        self._stop = False
        self._last_input = {'image': None, 'imu': None}
        self._refused_topics: set[str] = set()
        self._stats = _Stats()
        self._period = _Stats()
        self._period_start = time.monotonic()

        # Worker-only state.
        self._prev_ns: int | None = None
        self._intervals: deque[int] = deque(maxlen=20)  # recent consecutive frame intervals [ns]
        self._origin = np.eye(4)  # camera-frame pose at which the current window started
        self._last_camera_pose = np.eye(4)
        self._frames_in_trajectory = 0
        self._warming_up = True
        self._path: deque = deque(maxlen=self.config.path_max_size)

        self._odom_pub = self.create_publisher(Odometry, self.config.odom_topic, 10)
        self._path_pub = self.create_publisher(Path, '~/path', 1)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf = self._make_tf_broadcaster()
        self.create_service(Trigger, '~/reset', self._on_reset)
        self._subscribe()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(self.config.diagnostics_period, self._publish_diagnostics, clock=steady)
        self._worker = threading.Thread(target=self._run_worker, name='vift_inference', daemon=True)
        self._worker.start()

    # ----------------------------------------------------------------------------------------------- set-up
    def _declare_parameters(self) -> NodeConfig:
        values = {}
        for name, default, description in parameter_table():
            # Dynamic typing so that `max_imu_wait: 1` or `-p max_imu_wait:=1` (integers) work for float parameters;
            # values are checked and converted against the default's type here instead.
            descriptor = ParameterDescriptor(description=description, read_only=True, dynamic_typing=True)
            value = self.declare_parameter(name, default, descriptor).value
            try:
                values[name] = _coerce(value, default)
            except TypeError:
                raise NodeSetupError(f'parameter {name}={value!r}: expected {_type_name(default)}') from None
        config = NodeConfig(**values)
        try:
            config.validate()
        except ValueError as err:
            raise NodeSetupError(str(err)) from None
        return config

    def _log_parameters(self) -> None:
        lines = [f'  {name}: {getattr(self.config, name)!r}' for name, _, _ in parameter_table()]
        lines.append(f"  use_sim_time: {self.get_parameter('use_sim_time').value!r}")
        self.get_logger().info('parameters:\n' + '\n'.join(lines))

    def _load_engine(self, device: str):
        from vift_ros.inference import StreamingVIO
        from vift_ros.model import load_model

        spec = self.config.model_path
        try:
            model = load_model(spec, device=device)
        except Exception as err:  # noqa: BLE001 - any loader failure is fatal, with the loader's own message
            raise NodeSetupError(
                f'cannot load model_path={spec!r}: {err}. Set model_path:=/path/to/checkpoint.pt, or '
                f'model_path:=random for a smoke test with random weights') from None
        if spec == 'random':
            self.get_logger().warning('model_path=random: RANDOM WEIGHTS (seeded, paper size). The odometry is '
                                      'meaningless; use this only for tests and benchmarks.')
        cfg = model.config
        window = self.config.window_size or cfg.window
        self.get_logger().info(
            f'model {spec!r}: modality={cfg.modality}, window={window} latents, device={device}, '
            f'metadata={getattr(model, "metadata", {})}')
        return model, StreamingVIO(model, window=window, device=device)

    def _make_tf_broadcaster(self):
        if not self.config.publish_tf:
            return None
        try:
            from tf2_ros import TransformBroadcaster
        except ImportError:
            self.get_logger().warning('publish_tf is true but tf2_ros is not importable: odom -> base_link is not '
                                      'broadcast (the pose is still on the odometry topic)')
            return None
        return TransformBroadcaster(self)

    def _subscribe(self) -> None:
        cfg = self.config
        self.create_subscription(
            Imu, cfg.imu_topic, self._on_imu, _qos(cfg.imu_qos, cfg.imu_queue_depth),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._qos_warning(cfg.imu_topic, 'imu_qos')))
        if self.inertial:
            self.get_logger().info(f'inertial-only model: images are not used; one step per '
                                   f'{cfg.imu_samples_per_step} IMU messages on {cfg.imu_topic}')
            return
        self.create_subscription(
            Image, cfg.image_topic, self._on_image, _qos(cfg.image_qos, cfg.image_queue_depth),
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=self._qos_warning(cfg.image_topic, 'image_qos')))

    def _qos_warning(self, topic: str, parameter: str):
        def warn(_status) -> None:
            self.get_logger().error(
                f'{topic}: a publisher offers a QoS incompatible with {parameter}={getattr(self.config, parameter)!r}'
                f' (typically a best-effort publisher): no data will arrive. Set {parameter}:=sensor_data.',
                throttle_duration_sec=10.0)
        return warn

    # ------------------------------------------------------------------------------------------- callbacks
    def _on_imu(self, msg: Imu) -> None:
        stamp, acc, gyro = imu_to_numpy(msg)
        acc, gyro = self._r_body_imu @ acc, self._r_body_imu @ gyro
        with self._cond:
            last = self._imu.last_stamp
            if last is not None and last - stamp > self.config.max_frame_gap * NS_PER_S:
                self._imu.clear()
                detail = f'IMU time jumped back {(last - stamp) / 1e9:.3f} s'
                if self.inertial:  # the IMU is the frame clock
                    self._restart_inputs('IMU time jumped back', detail)
                else:
                    self.get_logger().warning(f'{detail}: IMU buffer cleared')
            self._last_input['imu'] = time.monotonic()
            self._stats.imu += 1
            self._period.imu += 1
            if not self._imu.add(stamp, acc, gyro):
                return
            if self.inertial:
                if self._imu_since_step % self.config.imu_samples_per_step == 0:
                    self._enqueue(_Frame(stamp, None, '', time.monotonic()))
                self._imu_since_step += 1
            self._cond.notify_all()

    def _on_image(self, msg: Image) -> None:
        received = time.monotonic()
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            pixels = image_to_numpy(msg)
        except (UnsupportedEncodingError, ValueError) as err:
            with self._cond:
                self._count_drop('unsupported image')
            if self.config.image_topic not in self._refused_topics:
                self._refused_topics.add(self.config.image_topic)
                self.get_logger().error(f'{self.config.image_topic}: {err}; these images are dropped')
            return
        with self._cond:
            self._last_input['image'] = received
            self._stats.images += 1
            self._period.images += 1
            last = self._last_image_ns
            if last is not None and stamp <= last:
                if last - stamp > self.config.max_frame_gap * NS_PER_S:
                    self._restart_inputs('image time jumped back',
                                         f'image time jumped back {(last - stamp) / 1e9:.3f} s')
                    self._imu.discard_after(stamp)  # IMU of the old timeline; the new one may be in already
                else:
                    self._count_drop('duplicate stamp' if stamp == last else 'out-of-order stamp')
                    return
            elif last is not None and stamp - last < self.config.min_frame_interval * NS_PER_S:
                self._stats.skipped += 1  # rate limiting by request, not a problem
                return
            self._last_image_ns = stamp
            self._enqueue(_Frame(stamp, pixels, msg.encoding, received))

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._cond:
            self._trajectory_reset = 'reset service'
            self._cond.notify_all()
        self.get_logger().info('~/reset: window and trajectory cleared; the next frame starts at identity')
        response.success = True
        response.message = 'window and trajectory cleared'
        return response

    # Called with _cond held.
    def _enqueue(self, frame: _Frame) -> None:
        self._pending.append(frame)
        if len(self._pending) > self.config.max_queue:
            dropped = len(self._pending) - 1
            newest = self._pending.pop()
            self._pending.clear()
            self._pending.append(newest)
            for _ in range(dropped):
                self._count_drop('queue overflow')
            self._window_reset = 'queue overflow'
            self.get_logger().warning(f'inference is behind: dropped the {dropped} oldest queued frames '
                                      f'(max_queue={self.config.max_queue}); the window restarts',
                                      throttle_duration_sec=5.0)
        self._cond.notify_all()

    def _restart_inputs(self, reason: str, detail: str) -> None:
        """A backwards time jump: forget queued frames and restart the trajectory (``_cond`` held)."""
        self._pending.clear()
        self._last_image_ns = None
        self._imu_since_step = 0
        self._trajectory_reset = reason
        self.get_logger().warning(f'{detail}: trajectory restarts')

    def _count_drop(self, reason: str) -> None:
        self._stats.count('drops', reason)
        self._period.count('drops', reason)

    # ---------------------------------------------------------------------------------------------- worker
    def _run_worker(self) -> None:
        while True:
            with self._cond:
                item = self._next_frame()
            if item is None:
                return
            frame, imu = item
            try:
                self._process(frame, imu)
            except Exception as err:  # noqa: BLE001 - one bad frame must not kill the node
                self.get_logger().error(f'frame {frame.stamp_ns} ns failed: {err!r}; the window restarts')
                with self._cond:
                    self._reset_window('inference error')

    def _next_frame(self) -> tuple[_Frame, np.ndarray | None] | None:
        """Block until a frame can be processed; returns it with its IMU rows (None for a window's first frame)."""
        while not self._stop:
            self._apply_resets()
            if not self._pending:
                self._cond.wait(0.5)
                continue
            frame = self._pending[0]
            if self._prev_ns is None:
                self._pending.popleft()
                return frame, None
            gap = frame.stamp_ns - self._prev_ns
            nominal = float(np.median(self._intervals)) if len(self._intervals) >= 3 else None
            if gap > self.config.max_frame_gap * NS_PER_S or (nominal and gap > SKIPPED_FRAME_RATIO * nominal):
                self._pending.popleft()
                kind = 'frame gap' if gap > self.config.max_frame_gap * NS_PER_S else 'frame skipped'
                self.get_logger().warning(
                    f'frame {frame.stamp_ns} ns: {gap / 1e9:.3f} s after the previous one '
                    f'({kind}; usual interval {(nominal or 0) / 1e9:.3f} s); the window restarts',
                    throttle_duration_sec=5.0)
                self._reset_window(kind)
                return frame, None
            last_imu = self._imu.last_stamp
            if last_imu is not None and last_imu >= frame.stamp_ns:
                self._pending.popleft()
                try:
                    rows = self._imu.interval_samples(self._prev_ns, frame.stamp_ns, self.model.config.imu_len)
                except ImuError as err:
                    kind = 'IMU missing' if isinstance(err, ImuCoverageError) else 'IMU gap'
                    self.get_logger().warning(f'frame {frame.stamp_ns} ns: {err}; the window restarts',
                                              throttle_duration_sec=5.0)
                    self._reset_window(kind)
                    return frame, None
                self._imu.prune(frame.stamp_ns)
                self._intervals.append(gap)
                return frame, rows
            waited = time.monotonic() - frame.received
            if waited >= self.config.max_imu_wait:
                self._pending.popleft()
                self._count_drop('IMU timeout')
                latest = f'latest IMU {last_imu} ns' if last_imu is not None else f'no IMU on {self.config.imu_topic}'
                self.get_logger().warning(
                    f'frame {frame.stamp_ns} ns dropped: IMU did not cover it within max_imu_wait='
                    f'{self.config.max_imu_wait} s ({latest})', throttle_duration_sec=5.0)
                self._reset_window('IMU timeout')
                continue
            self._cond.wait(self.config.max_imu_wait - waited)
        return None

    def _apply_resets(self) -> None:
        if self._trajectory_reset is not None:
            reason, self._trajectory_reset, self._window_reset = self._trajectory_reset, None, None
            self._reset_window(reason)
            self._origin = np.eye(4)
            self._last_camera_pose = np.eye(4)
            self._frames_in_trajectory = 0
            self._intervals.clear()
            self._path.clear()
        elif self._window_reset is not None:
            reason, self._window_reset = self._window_reset, None
            self._reset_window(reason)

    def _reset_window(self, reason: str) -> None:
        """Restart the model window; the pose continues from the last published one (``_cond`` held)."""
        self.engine.reset()
        self._prev_ns = None
        self._origin = self._last_camera_pose
        self._warming_up = True
        self._stats.count('resets', reason)
        self._period.count('resets', reason)

    def _process(self, frame: _Frame, imu: np.ndarray | None) -> None:
        result = self.engine.push(frame.stamp_ns / NS_PER_S, imu=imu, image=frame.pixels,
                                  encoding=frame.encoding or None)
        prev_ns, self._prev_ns = self._prev_ns, frame.stamp_ns
        if result is None:
            return
        self._warming_up = bool(result.warming_up)
        self._frames_in_trajectory += 1
        camera_pose = self._origin @ np.asarray(result.pose, dtype=np.float64)
        self._last_camera_pose = camera_pose
        self._publish(frame, camera_pose, np.asarray(result.rel_pose, dtype=np.float64),
                      (frame.stamp_ns - prev_ns) / NS_PER_S)
        with self._cond:
            self._stats.odom += 1
            self._period.odom += 1
            self._period.latency_s.append((float(result.latency_s), time.monotonic() - frame.received))

    def _publish(self, frame: _Frame, camera_pose: np.ndarray, rel_pose6: np.ndarray, dt_s: float) -> None:
        cfg = self.config
        t_bc = self._t_base_camera
        base_pose = camera_to_base(camera_pose[None], t_bc)[0]
        rel_base = t_bc @ pose6_to_matrix(rel_pose6) @ invert_se3(t_bc)
        twist = body_twist(rel_base, dt_s)
        scale = cfg.warmup_covariance_scale if self._warming_up else 1.0
        pose_cov = np.diag(self._pose_cov_diag * self._frames_in_trajectory * scale)
        twist_cov = np.diag(self._twist_cov_diag * scale)
        msg = odometry_message(frame.stamp_ns, cfg.odom_frame, cfg.base_frame, base_pose, twist, pose_cov, twist_cov)
        self._odom_pub.publish(msg)
        self._path.append(pose_stamped(frame.stamp_ns, cfg.odom_frame, base_pose))
        path = Path()
        path.header.stamp = ns_to_stamp(frame.stamp_ns)
        path.header.frame_id = cfg.odom_frame
        path.poses = list(self._path)
        self._path_pub.publish(path)
        if self._tf is not None:
            self._tf.sendTransform(transform_stamped(frame.stamp_ns, cfg.odom_frame, cfg.base_frame, base_pose))

    # ----------------------------------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        with self._cond:
            period, self._period = self._period, _Stats()
            elapsed = max(now - self._period_start, 1e-9)
            self._period_start = now
            queued = len(self._pending)
            totals = self._stats
            level, message = self._classify(period, now)
            values = {
                'image_rate_hz': f'{period.images / elapsed:.2f}',
                'imu_rate_hz': f'{period.imu / elapsed:.2f}',
                'odom_rate_hz': f'{period.odom / elapsed:.2f}',
                'queued_frames': str(queued),
                'frames_published': str(totals.odom),
                'dropped_frames': str(sum(totals.drops.values())),
                'skipped_frames': str(totals.skipped),
                'drops': ', '.join(f'{k}: {v}' for k, v in sorted(totals.drops.items())) or 'none',
                'resets': ', '.join(f'{k}: {v}' for k, v in sorted(totals.resets.items())) or 'none',
                'imu_rejected_non_finite': str(self._imu.counters.rejected_non_finite),
                'imu_rejected_out_of_order': str(self._imu.counters.rejected_out_of_order),
            }
        if period.latency_s:
            lat = np.asarray(period.latency_s)
            values.update({'inference_latency_ms_mean': f'{1e3 * lat[:, 0].mean():.1f}',
                           'inference_latency_ms_max': f'{1e3 * lat[:, 0].max():.1f}',
                           'receipt_to_publish_ms_mean': f'{1e3 * lat[:, 1].mean():.1f}'})
        values.update({'model': self.config.model_path, 'modality': self.model.config.modality})
        status = DiagnosticStatus(level=level, name=f'{self.get_name()}: odometry', message=message,
                                  hardware_id='vift', values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def _classify(self, period: _Stats, now: float) -> tuple[bytes, str]:  # (DiagnosticStatus level, message)
        needed = ('imu',) if self.inertial else ('image', 'imu')
        topics = {'image': self.config.image_topic, 'imu': self.config.imu_topic}
        silent = [topics[k] for k in needed
                  if self._last_input[k] is None or now - self._last_input[k] > STALE_INPUT_S]
        if silent:
            return DiagnosticStatus.WARN, 'waiting for data: nothing on ' + ', '.join(silent)
        problems = {**period.drops, **{f'reset ({k})': v for k, v in period.resets.items()}}
        if problems:
            return DiagnosticStatus.WARN, 'degraded: ' + ', '.join(f'{k} x{v}' for k, v in sorted(problems.items()))
        if self._warming_up:
            return DiagnosticStatus.OK, 'warming up'
        return DiagnosticStatus.OK, 'tracking'

    # ------------------------------------------------------------------------------------------- shutdown
    def stop(self) -> None:
        """Stop the worker thread (pending frames are discarded)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._worker.join(timeout=30.0)

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()


def _help_epilog() -> str:
    rows = [f'  {name} (default {default!r})\n      {description}' for name, default, description in parameter_table()]
    return ('ROS parameters (set with --ros-args -p name:=value or --params-file config/vift.yaml):\n'
            + '\n'.join(rows)
            + '\n\nTopics: subscribes image_topic, imu_topic; publishes odom_topic (nav_msgs/Odometry), ~/path, '
              '/diagnostics, /tf (publish_tf). Service: ~/reset (std_srvs/Trigger).')


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vift_node`` (``ros2 run vift_ros vift_node``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_help_epilog(),
        description='VIFT visual-inertial odometry node: sensor_msgs/Image + sensor_msgs/Imu -> nav_msgs/Odometry.')
    try:  # rcl parses --ros-args here, params files included
        own_args = remove_ros_args([NODE_NAME, *argv])[1:]
    except RuntimeError as err:  # RCLInvalidROSArgsError, e.g. a params file rcl cannot read
        parser.error(f'invalid --ros-args: {err}')
    parser.parse_args(own_args)
    rclpy.init(args=[NODE_NAME, *argv])
    node = None
    try:
        node = VIFTNode()
        rclpy.spin(node)
    except NodeSetupError as err:
        rclpy.logging.get_logger(NODE_NAME).fatal(str(err))
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
