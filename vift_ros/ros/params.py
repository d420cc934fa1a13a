"""vift_node's ROS parameters: the schema (name, default, description), validation, declaration, ``--help`` text."""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from vift_ros.engines.precision import PRECISIONS
from vift_ros.filter.config import IMU_NOISE
from vift_ros.geometry import EXTRINSIC_BASE_CAMERA_KITTI, extrinsic_to_matrix
from vift_ros.pipeline.imu import NS_PER_S, ImuBufferConfig
from vift_ros.pipeline.odometry import PoseRequest
from vift_ros.pipeline.scheduler import TRAINED_FRAME_INTERVAL_NS, SchedulerConfig
from vift_ros.vision.road_plane import CAMERA_HEIGHTS, check_camera_height

QOS_CHOICES = ('sensor_data', 'reliable')
IMAGE_TRANSPORTS = ('raw', 'compressed')
DEVICES = ('auto', 'cpu', 'cuda')
NO_FALLBACK = 'none'  # fallback_model_path: no bridging


class NodeSetupError(RuntimeError):
    """The node cannot start: bad parameter, unloadable model, unavailable device."""


def _param(default: Any, description: str) -> Any:
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={'description': description})
    return field(default=default, metadata={'description': description})


@dataclass
class NodeConfig:
    """Every ROS parameter of vift_node (name, default, description); declared and logged at start-up."""

    model_path: str = _param('default', "checkpoint: 'default' (the packaged default: "
                                        "'inertial', the inertial filter), another packaged model ('inertial', "
                                        "'vio-ekf-rendered', 'vio-rendered', 'vift-inertial') or a file path")
    device: str = _param('auto', "torch device: 'auto' (cuda if available), 'cpu' or 'cuda'")
    num_threads: int = _param(0, 'torch CPU threads for inference; 0 = torch default (all cores), 1 for '
                                 'inertial-only VIFT networks (too small a frame to split) and with precision int8 '
                                 "(OpenVINO's threads run the image encoder)")
    precision: str = _param('fp32', "numeric precision of a VIFT network: 'fp32', 'bf16' (the image encoder in "
                                    "bfloat16, poses still float64; fast on CPUs with AMX or AVX512-BF16 and on CUDA, "
                                    "emulated and slow elsewhere), 'int8' (the image encoder quantized by NNCF on "
                                    "rendered frames and run by OpenVINO on the CPU; seconds to build at start) or "
                                    "'auto' (the fastest vift_bench measured on this CPU, if it saved a table; else "
                                    "bf16 where the hardware has it, else fp32; the choice and why are logged). The "
                                    "inertial filter always runs in float64")
    image_topic: str = _param('/camera/image_raw', 'sensor_msgs/Image input (mono8, rgb8, bgr8, rgba8, bgra8)')
    image_transport: str = _param('raw', "'raw' (sensor_msgs/Image on image_topic) or 'compressed' "
                                         "(sensor_msgs/CompressedImage, JPEG or PNG, on image_topic/compressed)")
    imu_topic: str = _param('/imu/data', 'sensor_msgs/Imu input (linear_acceleration with gravity, angular_velocity)')
    odom_topic: str = _param('/odom', 'nav_msgs/Odometry output, one per processed frame after the first')
    odom_frame: str = _param('odom', 'header.frame_id of the odometry (the base frame at the first frame)')
    base_frame: str = _param('base_link', 'child_frame_id of the odometry (REP-103: x forward, y left, z up)')
    camera_extrinsic: list = _param(list(EXTRINSIC_BASE_CAMERA_KITTI),
                                    'pose of the camera optical frame in base_frame, [x, y, z, qx, qy, qz, qw]; '
                                    'default: camera at the base origin looking forward (KITTI)')
    imu_orientation: list = _param([0.0, 0.0, 0.0, 1.0],
                                   'rotation of the IMU frame in the body frame VIFT was trained in (x forward, '
                                   'y left, z up, as KITTI OXTS), [qx, qy, qz, qw]; applied to every IMU sample')
    camera_position_in_imu: list = _param([0.0, 0.0, 0.0],
                                          "the camera's optical centre in the IMU frame, [x, y, z] [m, body axes: "
                                          'x forward, y left, z up, after imu_orientation]: the filters (and the '
                                          'fallback) report that point\'s pose, not the IMU\'s; networks report the '
                                          "camera's motion themselves and ignore it. 0: the camera at the IMU")
    initial_pose: list = _param([0.0, 0.0, 0.0, 0.0],
                                'pose of base_frame in odom_frame at the first frame of every trajectory (start, '
                                '~/reset, a time jump back), [x, y, z, yaw] [m, rad]; roll and pitch come from '
                                'gravity where the model estimates it (the filters). All zero: odom is the base frame '
                                'at the first frame. ~/set_pose moves the pose later (docs/node.md#setting-the-pose)')
    imu_time_offset: float = _param(0.0, 'added to every IMU stamp before use [s]; negative when the IMU stamps are '
                                         'late against the camera (KITTI .mat IMU: -0.058; docs/node.md: how to '
                                         'measure). The inertial filter applies it itself (poses at the step stamps)')
    accelerometer_noise_density: float = _param(0.0, "the IMU's accelerometer white noise [m/s^2/sqrt(Hz)] "
                                                     "(Kalibr imu.yaml); 0: the checkpoint's filter value")
    accelerometer_random_walk: float = _param(0.0, "accelerometer bias random walk [m/s^3/sqrt(Hz)]; 0: the "
                                                   "checkpoint's")
    gyroscope_noise_density: float = _param(0.0, "gyroscope white noise [rad/s/sqrt(Hz)]; 0: the checkpoint's")
    gyroscope_random_walk: float = _param(0.0, "gyroscope bias random walk [rad/s^2/sqrt(Hz)]; 0: the checkpoint's")
    imu_noise_from_message: bool = _param(False, 'take the white-noise densities from the covariances the IMU driver '
                                                 'fills in sensor_msgs/Imu (per-sample variances: density = '
                                                 'sqrt(variance / rate), after 50 messages); the two *_noise_density '
                                                 'parameters win where set; messages saying unknown (-1) are skipped')
    camera_height: float = _param(0.0, 'height of the camera over the road [m] for the road-plane speed of '
                                       "visual-inertial filters (vio-ekf-rendered); 0: the checkpoint's (KITTI's 1.65)")
    camera_info_topic: str = _param('/camera/camera_info', 'sensor_msgs/CameraInfo input, optional (visual-inertial '
                                    "models; '' = off): warns once when the size or fx differs by more than 10 % from "
                                    "the checkpoint's training camera (metadata 'camera'), both in /diagnostics")
    fallback_model_path: str = _param('inertial', "camera drop-outs with a model that sees images: the inertial "
                                                  "engine run beside it that publishes on the IMU at the usual frame "
                                                  "rate, chained onto the last pose: 'inertial' (the packaged filter), "
                                                  "a checkpoint path, or 'none' (no odometry until images return); "
                                                  "unused for a model that is itself a filter (vio-ekf-rendered)")
    image_qos: str = _param('sensor_data', "image subscription reliability: 'sensor_data' (best effort, receives "
                                           "from any publisher) or 'reliable'")
    image_queue_depth: int = _param(5, 'image subscription KEEP_LAST depth')
    imu_qos: str = _param('reliable', "IMU subscription reliability: 'reliable' or 'sensor_data' (needed for "
                                      "best-effort IMU publishers)")
    imu_queue_depth: int = _param(1000, 'IMU subscription KEEP_LAST depth (covers seconds of IMU)')
    window_size: int = _param(0, 'latents in the rolling window; 0 = the checkpoint value (32 vift-inertial, '
                                 '10 VIFT); must stay 0 for the inertial filter')
    imu_buffer_sec: float = _param(10.0, 'IMU history kept [s]')
    max_imu_wait: float = _param(0.5, 'longest wait for the IMU to cover an image [s, wall time]; then it is dropped')
    max_imu_gap: float = _param(0.05, 'largest IMU gap interpolated across inside a frame interval [s]; larger gaps '
                                      'restart the window')
    max_frame_gap: float = _param(0.5, 'frame interval above which the window restarts, and backwards time jump '
                                       'above which the trajectory restarts [s]')
    inertial_rate: float = _param(10.0, 'inertial-only models: steps per second [Hz], each a whole number of IMU '
                                        'sample periods counted on the IMU stamps, so that a lost message shifts no '
                                        'later step (10: the 10 Hz frames they were trained on)')
    min_frame_interval: float = _param(0.0, "models that see images: 0 matches the 0.1 s frame interval they were "
                                            "trained on (a faster camera is thinned to one image in n, n the ratio "
                                            "rounded: 30 Hz, one in 3); > 0: images closer than this to the last "
                                            "used one are skipped [s] (0.001 keeps every image)")
    max_queue: int = _param(5, 'frames waiting for inference; beyond it the oldest are dropped and the window restarts')
    pose_covariance_diagonal: list = _param([1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5],
                                            'pose variance added per frame [m^2 x3, rad^2 x3] (x y z roll pitch yaw)')
    twist_covariance_diagonal: list = _param([0.04, 0.04, 0.04, 1e-3, 1e-3, 1e-3],
                                             'twist variance [(m/s)^2 x3, (rad/s)^2 x3]')
    warmup_covariance_scale: float = _param(100.0, 'covariance multiplier while the window is filling')
    publish_tf: bool = _param(True, 'broadcast odom_frame -> base_frame on /tf (needs tf2_ros)')
    path_max_size: int = _param(1024, 'poses kept in ~/path')
    diagnostics_period: float = _param(1.0, '/diagnostics publishing period [s, wall time]')
    stale_input_timeout: float = _param(5.0, "an input silent this long makes /diagnostics say 'waiting for data' "
                                             "[s, wall time]")

    def validate(self) -> None:
        """Raise ValueError naming the first parameter with a bad value."""
        def bad(name: str, expected: str) -> ValueError:
            return ValueError(f'parameter {name}={getattr(self, name)!r}: expected {expected}')
        if self.device not in DEVICES:
            raise bad('device', ' | '.join(DEVICES))
        if self.precision not in PRECISIONS:
            raise bad('precision', ' | '.join(PRECISIONS))
        if self.image_transport not in IMAGE_TRANSPORTS:
            raise bad('image_transport', ' | '.join(IMAGE_TRANSPORTS))
        for name in ('image_qos', 'imu_qos'):
            if getattr(self, name) not in QOS_CHOICES:
                raise bad(name, ' | '.join(QOS_CHOICES))
        for name in ('image_queue_depth', 'imu_queue_depth', 'max_queue', 'path_max_size'):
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
        for name in IMU_NOISE:
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise bad(name, "0 (the checkpoint's value) or a positive number")
        if not np.all(np.isfinite(self.camera_position_in_imu)):
            raise bad('camera_position_in_imu', '3 finite numbers [x, y, z] (m)')
        if not np.all(np.isfinite(self.initial_pose)):
            raise bad('initial_pose', '4 finite numbers [x, y, z, yaw]')
        if not np.isfinite(self.imu_time_offset):
            raise bad('imu_time_offset', 'a finite number [s]')
        for name in ('inertial_rate', 'imu_buffer_sec', 'max_imu_wait', 'max_imu_gap', 'max_frame_gap',
                     'diagnostics_period', 'stale_input_timeout', 'warmup_covariance_scale'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise bad(name, 'a positive number')
        if self.camera_height != 0:
            try:
                check_camera_height(self.camera_height)
            except ValueError:
                low, high = CAMERA_HEIGHTS
                raise bad('camera_height', f"0 (the checkpoint's) or {low:g}-{high:g} m") from None
        for name in ('pose_covariance_diagonal', 'twist_covariance_diagonal'):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (6,) or not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise bad(name, '6 positive finite numbers')
        for name in ('image_topic', 'imu_topic', 'odom_topic', 'odom_frame', 'base_frame', 'fallback_model_path'):
            if not getattr(self, name):
                raise bad(name, 'a non-empty name')
        try:
            extrinsic_to_matrix(self.camera_extrinsic)
        except ValueError as err:
            raise ValueError(f'parameter camera_extrinsic: {err}') from None

    @property
    def imu_noise(self) -> dict[str, float]:
        """The IMU noise parameters that were set (> 0), by their Kalibr names."""
        return {name: getattr(self, name) for name in IMU_NOISE if getattr(self, name) > 0}

    @property
    def initial_request(self) -> PoseRequest | None:
        """``initial_pose`` as a :class:`PoseRequest`; None when all zero (odom is the first frame's base)."""
        if not any(self.initial_pose):
            return None
        x, y, z, yaw = self.initial_pose
        return PoseRequest(np.array([x, y, z]), yaw, 'initial_pose')

    @property
    def fallback(self) -> str | None:
        """The fallback engine's checkpoint, None for ``fallback_model_path:=none`` (no bridging)."""
        return None if self.fallback_model_path == NO_FALLBACK else self.fallback_model_path

    @property
    def image_input(self) -> str:
        """The topic images are subscribed on: ``image_topic``, or ``image_topic/compressed`` (image_transport)."""
        return self.image_topic if self.image_transport == 'raw' else self.image_topic.rstrip('/') + '/compressed'

    def scheduler(self, imu_len: int, inertial: bool, shift_imu: bool = True, bridge: bool = False,
                  imu_own_rate: bool = False, visual_steps: bool = False) -> SchedulerConfig:
        """The frame scheduler's limits from these parameters (stamps in int ns); ``shift_imu`` False when the engine
        applies ``imu_time_offset`` itself (the inertial filter); ``bridge``: a fallback engine bridges drop-outs;
        ``imu_own_rate``: the engine integrates the IMU at its own rate; ``visual_steps``: it steps on images alone
        while the IMU is silent."""
        def ns(seconds: float) -> int:
            return round(seconds * NS_PER_S)
        return SchedulerConfig(
            max_queue=self.max_queue, max_frame_gap_ns=ns(self.max_frame_gap),
            min_frame_interval_ns=ns(self.min_frame_interval), max_imu_wait_s=self.max_imu_wait,
            imu=ImuBufferConfig(horizon_ns=ns(self.imu_buffer_sec), max_gap_ns=ns(self.max_imu_gap)),
            imu_len=imu_len, imu_own_rate=imu_own_rate, visual_steps=visual_steps,
            inertial_step_ns=ns(1.0 / self.inertial_rate) if inertial else None,
            imu_time_offset_ns=ns(self.imu_time_offset) if shift_imu else 0, bridge=bridge,
            frame_interval_ns=TRAINED_FRAME_INTERVAL_NS if not inertial and self.min_frame_interval == 0 else None)


def parameter_table() -> list[tuple[str, Any, str]]:
    """``(name, default, description)`` of every parameter, in declaration order."""
    defaults = NodeConfig()
    return [(f.name, getattr(defaults, f.name), f.metadata['description']) for f in dataclasses.fields(NodeConfig)]


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return "''" if not value else value if value.replace('/', '').replace('_', '').replace('-', '').isalnum() \
            else repr(value)
    if isinstance(value, list):
        return '[' + ', '.join(_yaml_value(v) for v in value) + ']'
    if isinstance(value, float) and 'e' in repr(value) and '.' not in repr(value):
        mantissa, exponent = repr(value).split('e')
        return f'{mantissa}.0e{exponent}'  # YAML 1.1 reads 1e-05 as a string
    return repr(value)


def params_yaml() -> str:
    """``config/vift.yaml``: every parameter at its default, its description as the comment above it."""
    lines = ['# vift_node parameters at their defaults, generated from vift_ros/ros/params.py (NodeConfig) by',
             '# tools/node_params.py; a test keeps it equal. Use: vift_node --ros-args --params-file config/vift.yaml',
             'vift_node:', '  ros__parameters:']
    for name, default, description in parameter_table():
        lines += ['    # ' + line for line in textwrap.wrap(description, 112)]
        lines.append(f'    {name}: {_yaml_value(default)}')
    return '\n'.join(lines) + '\n'


def params_markdown() -> str:
    """The parameter table of docs/node.md (between its ``generated:parameters`` markers)."""
    rows = ['| parameter | default | meaning |', '|---|---|---|']
    rows += [f'| `{name}` | `{default!r}` | {description} |' for name, default, description in parameter_table()]
    rows.append("| `use_sim_time` | `False` | (rclpy) stamps of `/diagnostics` from `/clock`; "
                'odometry stamps always come from the images |')
    return '\n'.join(rows) + '\n'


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


def qos_profile(kind: str, depth: int) -> QoSProfile:
    """The subscription QoS of an ``image_qos`` / ``imu_qos`` value (one of ``QOS_CHOICES``)."""
    reliability = ReliabilityPolicy.BEST_EFFORT if kind == 'sensor_data' else ReliabilityPolicy.RELIABLE
    return QoSProfile(depth=depth, reliability=reliability)


def qos_warning(node: Node, topic: str, parameter: str):
    """An ``incompatible_qos`` event callback that names the parameter to change (throttled error line)."""
    def warn(_status) -> None:
        node.get_logger().error(
            f'{topic}: a publisher offers a QoS incompatible with {parameter}={getattr(node.config, parameter)!r}'
            f' (typically a best-effort publisher): no data will arrive. Set {parameter}:=sensor_data.',
            throttle_duration_sec=10.0)
    return warn


def parameter_log(config: NodeConfig, use_sim_time: bool) -> str:
    """The start-up log of every parameter, one ``  name: value`` line each."""
    lines = [f'  {name}: {getattr(config, name)!r}' for name, _, _ in parameter_table()]
    return 'parameters:\n' + '\n'.join([*lines, f'  use_sim_time: {use_sim_time!r}'])


@dataclass(frozen=True)
class Deprecated:
    """A parameter name of earlier releases: still read, with one warning, as ``convert(old value, values)``, the
    parameters it sets."""

    replacement: str
    convert: Callable[[Any, dict[str, Any]], dict[str, Any]]


DEPRECATED = {
    'fallback': Deprecated('fallback_model_path', lambda value, values: (
        {'fallback_model_path': NO_FALLBACK} if value == 'none' else {})),
    'match_frame_interval': Deprecated('min_frame_interval', lambda value, values: (
        {} if value or values['min_frame_interval'] > 0 else {'min_frame_interval': 0.001})),
    'inertial_step_samples': Deprecated('inertial_rate', lambda value, values: (  # read for a 100 Hz IMU
        {'inertial_rate': 100.0 / value} if isinstance(value, int) and value >= 1 else {'inertial_rate': -1.0})),
}


def _overrides(node: Node) -> dict[str, Any]:
    """The parameter values given on the command line and in params files, declared or not (rclpy keeps them)."""
    return {name: parameter.value for name, parameter in node._parameter_overrides.items()}


def declare_parameters(node: Node) -> tuple[NodeConfig, list[str]]:
    """Declare every parameter on ``node`` (read-only, with its description); return the checked values and the
    warnings to log: a deprecated name (read as its replacement), an override of a parameter the node does not
    declare (a typo, or a name of an earlier release)."""
    values, warnings = {}, []
    for name, default, description in parameter_table():
        # Dynamic typing so that `max_imu_wait: 1` or `-p max_imu_wait:=1` (integers) work for float parameters;
        # values are checked and converted against the default's type here instead.
        descriptor = ParameterDescriptor(description=description, read_only=True, dynamic_typing=True)
        value = node.declare_parameter(name, default, descriptor).value
        try:
            values[name] = _coerce(value, default)
        except TypeError:
            raise NodeSetupError(f'parameter {name}={value!r}: expected {_type_name(default)}') from None
    known = {*values, 'use_sim_time', 'start_type_description_service'}
    for name, value in _overrides(node).items():
        if name in DEPRECATED:
            old = DEPRECATED[name]
            updates = old.convert(value, values)
            values.update(updates)
            read = ', '.join(f'{key}:={val!r}' for key, val in updates.items()) or 'nothing to change'
            warnings.append(f'parameter {name} is deprecated: use {old.replacement} ({name}:={value!r} read as '
                            f'{read})')
        elif name not in known:
            close = difflib.get_close_matches(name, sorted(known), n=1)
            hint = f'; did you mean {close[0]}?' if close else ''
            warnings.append(f'parameter {name}:={value!r} is not a vift_node parameter and is ignored{hint} '
                            '(vift_node --help lists them)')
    config = NodeConfig(**values)
    try:
        config.validate()
    except ValueError as err:
        raise NodeSetupError(str(err)) from None
    return config, warnings


IMAGE_PARAMETERS = ('image_topic', 'image_transport', 'image_qos', 'image_queue_depth', 'camera_info_topic',
                    'min_frame_interval', 'fallback_model_path')
NETWORK_PARAMETERS = ('device', 'precision', 'num_threads')
PRIOR_PARAMETERS = ('pose_covariance_diagonal', 'twist_covariance_diagonal', 'warmup_covariance_scale')


def ignored_parameters(node: Node, modality: str, has_network: bool, own_covariance: bool,
                       bridges_itself: bool, runs_a_filter: bool = True, road_plane: bool = False) -> list[str]:
    """One warning per parameter set on ``node`` (command line or params file) that the loaded model does not use:
    the image parameters for an inertial-only model, ``inertial_rate`` for one that sees images, the network's
    (device, precision, threads) for the filter, the covariance priors for an engine with its own covariance, the
    fallback for an engine that bridges drop-outs itself, the camera height without a road plane."""
    why = {}
    if modality == 'inertial':
        why.update(dict.fromkeys(IMAGE_PARAMETERS, 'the model is inertial-only'))
    else:
        why['inertial_rate'] = 'the model steps on images'
    if not has_network:
        why.update(dict.fromkeys(NETWORK_PARAMETERS, 'the model is a filter, not a network: it runs in float64 on '
                                                     'the CPU'))
    if own_covariance:
        why.update(dict.fromkeys(PRIOR_PARAMETERS, 'the model publishes its own covariance'))
    if bridges_itself:
        why['fallback_model_path'] = "the model's own inertial filter bridges camera drop-outs"
    if not road_plane:
        why['camera_height'] = 'the model measures no road-plane speed'
    if not runs_a_filter:
        why.update(dict.fromkeys((*IMU_NOISE, 'imu_noise_from_message'),
                                 'no filter runs (a VIFT network without a fallback learnt its own noise)'))
    return [f'parameter {name} is set but ignored: {why[name]}' for name in _overrides(node) if name in why]


def parse_command_line(prog: str, argv: list[str]) -> None:
    """``vift_node --help`` (the parameters, topics and service) and argparse's errors for unknown options; rcl
    checks the ``--ros-args`` here (a params file it cannot read is an error)."""
    parser = argparse.ArgumentParser(
        prog=prog, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=help_epilog(),
        description='VIFT visual-inertial odometry node: sensor_msgs/Image + sensor_msgs/Imu -> nav_msgs/Odometry.')
    try:
        own_args = remove_ros_args([prog, *argv])[1:]
    except RuntimeError as err:  # RCLInvalidROSArgsError
        parser.error(f'invalid --ros-args: {err}')
    parser.parse_args(own_args)


def help_epilog() -> str:
    """The parameter list, topics and service, for ``vift_node --help``."""
    rows = [f'  {name} (default {default!r})\n      {description}' for name, default, description in parameter_table()]
    return ('ROS parameters (set with --ros-args -p name:=value or --params-file config/vift.yaml):\n'
            + '\n'.join(rows)
            + '\n\nTopics: subscribes image_topic (or image_topic/compressed), imu_topic, camera_info_topic; publishes '
              'odom_topic (nav_msgs/Odometry), ~/path, ~/skipped_images, /diagnostics, /tf (publish_tf); subscribes '
              '~/set_pose (geometry_msgs/PoseWithCovarianceStamped: position and yaw in odom_frame). '
              'Service: ~/reset (std_srvs/Trigger).')
