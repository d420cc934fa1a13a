"""vift_node: VIFT visual-inertial odometry (or the inertial filter) as a ROS 2 node.

Callbacks convert messages and hand them to a :class:`FrameScheduler` (frame queue, IMU buffer, window and
trajectory rules: ``vift_ros.pipeline.scheduler``). One worker thread takes the steps it hands out, runs them through
an :class:`OdometryPipeline` (the model's engine, the inertial fallback that bridges camera drop-outs, chaining:
``vift_ros.pipeline.odometry``) and publishes ``nav_msgs/Odometry``, ``~/path``, TF and ``/diagnostics``
(``vift_ros.ros.diagnostics``). Parameters: ``vift_ros.ros.params``. Covariances, bridging, camera_info and the
per-frame path are described in docs/node.md.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from vift_ros.checkpoints import kind_of
from vift_ros.engines.vift import resolve_device
from vift_ros.geometry import quaternion_to_matrix
from vift_ros.pipeline.imu import MessageNoise
from vift_ros.pipeline.odometry import CovariancePriors, FrameOdometry, OdometryPipeline, in_base_frame
from vift_ros.pipeline.scheduler import Event, FrameScheduler, Step
from vift_ros.pipeline.setup import EngineSetupError, LoadedEngines, load_engines
from vift_ros.ros.conversions import (
    compressed_to_numpy,
    extrinsic_to_matrix,
    image_to_numpy,
    imu_to_numpy,
    imu_variances,
    ns_to_stamp,
    odometry_message,
    pose_request,
    stamp_to_ns,
    transform_stamped,
)
from vift_ros.ros.diagnostics import NodeDiagnostics
from vift_ros.ros.log_lines import FINAL_COUNTS, NODE_READY
from vift_ros.ros.params import (
    NodeConfig,
    NodeSetupError,
    declare_parameters,
    ignored_parameters,
    parameter_log,
    parameter_table,
    parse_command_line,
    qos_profile,
    qos_warning,
)
from vift_ros.vision.camera import Camera, camera_mismatch, image_intrinsics, model_camera

__all__ = ['NodeConfig', 'NodeSetupError', 'VIFTNode', 'main', 'parameter_table']  # the schema is re-exported

NODE_NAME = 'vift_node'
LOG_THROTTLE_S = 5.0  # scheduler warnings: at most one per reason in this time


def take_queued(subscription, limit: int) -> list:
    """The messages already queued on ``subscription`` (at most ``limit``), taken now. rclpy's executor takes one
    message per subscription per wake-up, a pass of about 0.3 ms of Python through every entity of the node; a
    burst of IMU samples (the ten of a frame interval) is taken in one callback instead of ten passes."""
    taken = []
    with subscription.handle:
        while len(taken) < limit:
            message_info = subscription.handle.take_message(subscription.msg_type, subscription.raw)
            if message_info is None:
                break
            taken.append(message_info[0])
    return taken


class VIFTNode(Node):
    """The odometry node. Construct after ``rclpy.init``; raises :class:`NodeSetupError` when it cannot start."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.config, warnings = declare_parameters(self)
        cfg = self.config
        self.get_logger().info(parameter_log(cfg, self.get_parameter('use_sim_time').value))
        for line in warnings:
            self.get_logger().warning(line)
        try:
            device = str(resolve_device(cfg.device))
        except ValueError as err:
            raise NodeSetupError(f'parameter {err}') from None
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        loaded = self._load_engines(device)
        self.model, self.engine, self._fallback = loaded.model, loaded.engine, loaded.fallback
        bridges = loaded.bridges
        self.inertial = self.engine.modality == 'inertial'
        runs_a_filter = kind_of(self.model).is_filter or self._fallback is not None
        for line in ignored_parameters(self, self.engine.modality, self.engine.network_engine is not None,
                                       kind_of(self.model).is_filter, self.engine.bridges_dropouts, runs_a_filter,
                                       self.engine.camera_height is not None):
            self.get_logger().warning(line)
        if not cfg.num_threads and self.engine.default_threads:  # 1: inertial-only or int8 (engines.vift)
            torch.set_num_threads(self.engine.default_threads)
        self._place_camera(np.asarray(cfg.camera_position_in_imu, dtype=np.float64))
        self.get_logger().info(f'extrinsics from the parameters: camera_extrinsic {list(cfg.camera_extrinsic)}, '
                               f'imu_orientation {list(cfg.imu_orientation)}, camera_position_in_imu '
                               f'{list(cfg.camera_position_in_imu)} (TF is not read)')
        self._model_camera = model_camera(self.model.metadata)
        self._camera_warned = False
        self._camera_set = False  # the engine has the camera matrix (fused VIO: road-plane speed)
        self._t_base_camera = extrinsic_to_matrix(cfg.camera_extrinsic)
        self._r_body_imu = quaternion_to_matrix(np.asarray(cfg.imu_orientation, dtype=np.float64))
        self._priors = CovariancePriors(np.asarray(cfg.pose_covariance_diagonal, dtype=np.float64),
                                        np.asarray(cfg.twist_covariance_diagonal, dtype=np.float64),
                                        cfg.warmup_covariance_scale)

        # Shared between callbacks and the worker, guarded by _cond.
        self._cond = threading.Condition()
        self._scheduler = FrameScheduler(cfg.scheduler(self.engine.imu_len, self.inertial,
                                                       shift_imu=not self.engine.applies_time_offset,
                                                       bridge=bridges, imu_own_rate=self.engine.imu_own_rate,
                                                       visual_steps=self.engine.steps_on_images),
                                         time.monotonic)
        self._pipeline = OdometryPipeline(self.engine, self._scheduler, self._cond, self._fallback,
                                          self._t_base_camera, cfg.initial_request)
        topics = {'imu': cfg.imu_topic} if self.inertial else {'image': cfg.image_input, 'imu': cfg.imu_topic}
        self._diagnostics = NodeDiagnostics(self.get_name(), topics, cfg.model_path, self.engine.modality,
                                            time.monotonic(), cfg.stale_input_timeout)
        self._diagnostics.info['fallback'] = ('none' if not bridges else cfg.fallback_model_path
                                              if self._fallback is not None else "the model's own filter")
        self._diagnostics.info['precision'] = self.engine.precision.name
        if not self.inertial:
            self._diagnostics.info['model_camera'] = self._model_camera.describe() if self._model_camera else 'unknown'
        self._message_noise = MessageNoise() if cfg.imu_noise_from_message and runs_a_filter else None
        self._stop = False
        self._logged: dict[str, float] = {}  # scheduler event reason -> last logged
        self._path: deque = deque(maxlen=cfg.path_max_size)  # worker only

        self._odom_pub = self.create_publisher(Odometry, cfg.odom_topic, 10)
        self._skipped_pub = self.create_publisher(Header, '~/skipped_images', 100)  # images with no odometry
        self._path_pub = self.create_publisher(Path, '~/path', 1)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf = self._make_tf_broadcaster()
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_subscription(PoseWithCovarianceStamped, '~/set_pose', self._on_set_pose, 10)
        self._subscribe()
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._worker = threading.Thread(target=self._run_worker, name='vift_inference', daemon=True)
        self._worker.start()
        self.get_logger().info(NODE_READY)

    # ----------------------------------------------------------------------------------------------- set-up
    def _load_engines(self, device: str) -> LoadedEngines:
        cfg = self.config
        try:
            loaded = load_engines(cfg.model_path, window_size=cfg.window_size, device=device,
                                  imu_time_offset=cfg.imu_time_offset, precision=cfg.precision,
                                  fallback_model_path=cfg.fallback, imu_noise=cfg.imu_noise)
        except EngineSetupError as err:
            raise NodeSetupError(str(err)) from None
        for line in loaded.warnings:
            self.get_logger().warning(line)
        for line in loaded.notes:
            self.get_logger().info(line)
        return loaded

    def _place_camera(self, offset: np.ndarray) -> None:
        """camera_position_in_imu to every filter run (the model's, the fallback's), logged; named as ignored where
        no engine takes it."""
        if not np.any(offset):
            return
        taken = [name for name, engine in (('the model', self.engine), ('the fallback', self._fallback))
                 if engine is not None and engine.set_camera_offset(offset)]
        if taken:
            self.get_logger().info(f'camera_position_in_imu {offset.tolist()} m: {" and ".join(taken)} report the '
                                   "camera's pose from the IMU's")
        else:
            self.get_logger().warning('parameter camera_position_in_imu is set but ignored: the model reports the '
                                      "camera's motion itself (a network) and no filter runs beside it")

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
        self._imu_sub = self.create_subscription(
            Imu, cfg.imu_topic, self._on_imu, qos_profile(cfg.imu_qos, cfg.imu_queue_depth),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=qos_warning(self, cfg.imu_topic, 'imu_qos')))
        if self.inertial:
            self.get_logger().info(f'inertial-only model: images are not used; {cfg.inertial_rate:g} steps per '
                                   f'second on the stamps of {cfg.imu_topic}')
            return
        compressed = cfg.image_transport == 'compressed'
        self.create_subscription(
            CompressedImage if compressed else Image, cfg.image_input,
            self._on_image, qos_profile(cfg.image_qos, cfg.image_queue_depth),
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=qos_warning(self, cfg.image_input, 'image_qos')))
        if cfg.camera_info_topic:  # best effort matches reliable and best-effort publishers alike
            self.create_subscription(CameraInfo, cfg.camera_info_topic, self._on_camera_info,
                                     qos_profile('sensor_data', 1))

    # ------------------------------------------------------------------------------------------- callbacks
    def _on_imu(self, msg: Imu) -> None:
        # An inertial-only model steps on the IMU: one sample per callback, so the worker takes each step it
        # completes before the next (a burst would overflow the frame queue). Otherwise take the whole burst.
        queued = () if self.inertial else take_queued(self._imu_sub, self.config.imu_queue_depth)
        messages = (msg, *queued)
        samples = [imu_to_numpy(m) for m in messages]
        if self._message_noise is not None:
            self._take_message_noise(messages, [stamp for stamp, _, _ in samples])
        with self._cond:
            now = time.monotonic()
            for stamp, acc, gyro in samples:
                self._diagnostics.received('imu', now)
                self._log(self._scheduler.add_imu(stamp, self._r_body_imu @ acc, self._r_body_imu @ gyro))
            self._cond.notify_all()

    def _take_message_noise(self, messages, stamps: list[int]) -> None:
        """imu_noise_from_message: the densities of the messages' covariances, once known, to every filter."""
        for message, stamp in zip(messages, stamps):
            values = self._message_noise.add(stamp, *imu_variances(message))
            if values is not None:
                break
        else:
            return
        self._message_noise = None
        explicit = self.config.imu_noise  # the parameters set win
        taken = {name: value for name, value in values.items() if name not in explicit}
        if taken:
            with self._cond:
                self._pipeline.set_imu_noise(taken)
        self.get_logger().info(f'{self.config.imu_topic}: IMU noise from the messages\' covariances: '
                               + ', '.join(f'{name} {value:.3g}' for name, value in taken.items())
                               + (f" (set by parameter: {', '.join(sorted(set(values) - set(taken)))})"
                                  if set(values) - set(taken) else ''))

    def _on_image(self, msg: Image | CompressedImage) -> None:
        received = time.monotonic()
        try:  # raw: UnsupportedEncodingError or a malformed message; compressed: data OpenCV cannot decode
            pixels, encoding = (compressed_to_numpy(msg) if isinstance(msg, CompressedImage)
                                else (image_to_numpy(msg), msg.encoding))
            # resize here, outside the lock, while the worker may be inferring
            pixels = self.engine.prepare_image(pixels, encoding)
        except ValueError as err:
            reason = 'undecodable image' if isinstance(msg, CompressedImage) else 'unsupported image'
            with self._cond:
                self._scheduler.counts.drop(reason)
            self._skipped_pub.publish(Header(stamp=msg.header.stamp, frame_id=f'dropped: {reason}'))
            self.get_logger().error(f'{self.config.image_input}: {err}; image dropped',
                                    throttle_duration_sec=LOG_THROTTLE_S)
            return
        with self._cond:
            self._diagnostics.received('image', received)
            counts = self._scheduler.counts
            skipped, dropped = counts.skipped, sum(counts.drops.values())
            self._log(self._scheduler.add_image(stamp_to_ns(msg.header.stamp), pixels, encoding))
            untaken = ('skipped: frame interval' if counts.skipped > skipped
                       else 'dropped' if sum(counts.drops.values()) > dropped else None)
            self._cond.notify_all()
        if untaken is not None:  # it will have no odometry: say so (vift_replay --lockstep waits on it)
            self._skipped_pub.publish(Header(stamp=msg.header.stamp, frame_id=untaken))

    def _on_camera_info(self, msg: CameraInfo) -> None:
        roi = msg.roi
        try:  # the images' own intrinsics: CameraInfo's k is for the full sensor, before binning and ROI
            k, size = image_intrinsics(msg.k, msg.width, msg.height, msg.binning_x, msg.binning_y,
                                       (roi.x_offset, roi.y_offset, roi.width, roi.height))
        except ValueError as err:
            self.get_logger().error(f'{self.config.camera_info_topic}: {err}', throttle_duration_sec=LOG_THROTTLE_S)
            return
        camera = Camera(size[0], size[1], float(k[0, 0]))
        with self._cond:
            self._diagnostics.info['camera_info'] = camera.describe()
        if not self._camera_set:  # the fused VIO's road-plane speed needs K; the other engines return False
            try:
                self._camera_set = self.engine.set_camera(k, size, self.config.camera_height or None)
            except ValueError as err:
                self.get_logger().error(f'{self.config.camera_info_topic}: {err}', throttle_duration_sec=LOG_THROTTLE_S)
            else:
                if self._camera_set:
                    self.get_logger().info(f'{self.config.camera_info_topic}: road-plane speed on '
                                           f'({camera.describe()}, camera '
                                           f'{self.config.camera_height or self.engine.camera_height:.2f} m over '
                                           'the road)')
        mismatch = camera_mismatch(camera, self._model_camera)
        if mismatch and not self._camera_warned:
            self._camera_warned = True
            self.get_logger().warning(f'{self.config.camera_info_topic}: {mismatch}')

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._cond:
            self._scheduler.reset('reset service')
            self._cond.notify_all()
        self.get_logger().info('~/reset: window and trajectory cleared; the next frame starts at identity')
        response.success, response.message = True, 'window and trajectory cleared'
        return response

    def _on_set_pose(self, msg: PoseWithCovarianceStamped) -> None:
        try:
            request = pose_request(msg, self.config.odom_frame, '~/set_pose')
        except ValueError as err:
            self.get_logger().error(f'~/set_pose: {err}; request ignored')
            return
        with self._cond:
            self._pipeline.request_pose(request)
        self.get_logger().info('~/set_pose: request taken; the next odometry is moved to it')

    def _log(self, events: list[Event]) -> None:
        now = time.monotonic()
        for event in events:
            if event.reason not in self._logged or now - self._logged[event.reason] >= LOG_THROTTLE_S:
                self._logged[event.reason] = now
                self.get_logger().warning(event.message)

    # ---------------------------------------------------------------------------------------------- worker
    def _run_worker(self) -> None:
        while (step := self._next_step()) is not None:
            try:
                self._process(step)
            except Exception as err:  # noqa: BLE001 - one bad frame must not kill the node
                self.get_logger().error(f'frame {step.frame.stamp_ns} ns failed: {err!r}; the window restarts')
                with self._cond:
                    self._scheduler.restart_window('inference error')

    def _next_step(self) -> Step | None:
        """Block until the scheduler hands out a frame; None once the node stops."""
        with self._cond:
            while not self._stop:
                decision = self._scheduler.next()
                if isinstance(decision, Step):
                    self._log([decision.restart] if decision.restart else [])
                    return decision
                if isinstance(decision, Event):
                    self._log([decision])
                else:
                    self._cond.wait(decision.timeout_s)
        return None

    def _process(self, step: Step) -> None:
        if step.new_trajectory:
            self._path.clear()
        odometry = self._pipeline.infer(step)
        if odometry is not None and odometry.anchored is not None:
            line, disagrees = odometry.anchored
            if disagrees:
                self.get_logger().warning(line)
            else:
                self.get_logger().info(line)
        note = self.engine.camera_note  # the fused VIO: frames its camera matrix is not for
        if note is not None:
            self.get_logger().warning(f'{self.config.camera_info_topic}: {note}', throttle_duration_sec=LOG_THROTTLE_S)
        if odometry is not None:
            self._publish(odometry)
            with self._cond:
                self._diagnostics.published(float(odometry.result.latency_s), time.monotonic() - step.frame.received)
        self._pipeline.finish(step)  # the fallback filter steps after publishing: off the latency path

    def _publish(self, odometry: FrameOdometry) -> None:
        cfg, stamp_ns = self.config, odometry.stamp_ns
        base_pose, twist, pose_cov, twist_cov = in_base_frame(odometry, self._t_base_camera, self._priors)
        message = odometry_message(stamp_ns, cfg.odom_frame, cfg.base_frame, base_pose, twist, pose_cov, twist_cov)
        self._odom_pub.publish(message)
        self._path.append(PoseStamped(header=message.header, pose=message.pose.pose))  # shared: neither changes
        if self._path_pub.get_subscription_count():  # serialising 1024 poses costs ~5 ms a frame
            path = Path(poses=list(self._path))
            path.header.stamp, path.header.frame_id = ns_to_stamp(stamp_ns), cfg.odom_frame
            self._path_pub.publish(path)
        if self._tf is not None:
            self._tf.sendTransform(transform_stamped(stamp_ns, cfg.odom_frame, cfg.base_frame, base_pose))

    def _publish_diagnostics(self) -> None:
        counts = dict(self.engine.update_counts)  # a filter's measurement updates, per cue
        if counts:
            self._diagnostics.info['filter_updates'] = ', '.join(
                f'{cue}: {accepted} accepted, {rejected} rejected'
                for cue, (accepted, rejected) in sorted(counts.items()))
        with self._cond:
            array = self._diagnostics.report(time.monotonic(), self._scheduler)
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    # ------------------------------------------------------------------------------------------- shutdown
    def stop(self) -> None:
        """Stop the worker thread (pending frames are discarded)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._worker.join(timeout=30.0)

    def final_counts(self) -> dict:
        """Totals since start: odometry published, images skipped, frames bridged, drops and restarts by reason; and
        the latency medians of the last frames (``NodeDiagnostics.latency_ms``)."""
        with self._cond:
            counts = self._scheduler.counts.copy()
            return {'published': self._diagnostics.frames_published, 'skipped': counts.skipped,
                    'bridged': counts.bridged, 'drops': counts.drops, 'resets': counts.resets,
                    'latency_ms': self._diagnostics.latency_ms()}

    def destroy_node(self) -> None:
        self.stop()
        self.get_logger().info(FINAL_COUNTS + json.dumps(self.final_counts(), sort_keys=True))
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vift_node`` (``ros2 run vift_ros vift_node``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parse_command_line(NODE_NAME, argv)  # --help, and errors for options that are neither ours nor --ros-args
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
    except Exception:  # noqa: BLE001 - Ctrl-C during start-up shuts the context down under the constructor
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
