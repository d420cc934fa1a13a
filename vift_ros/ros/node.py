"""vift_node: VIFT visual-inertial odometry (or the inertial filter) as a ROS 2 node.

Callbacks convert messages and hand them to a :class:`FrameScheduler` (frame queue, IMU buffer and the window and
trajectory rules: see ``vift_ros.inference.scheduler``). One worker thread takes the frames it hands out, runs the
engine of ``make_engine`` and publishes ``nav_msgs/Odometry``, ``~/path``, TF and ``/diagnostics``
(``vift_ros.ros.diagnostics``). The parameters are in ``vift_ros.ros.params``.

Camera drop-out (``fallback:=inertial``, visual-inertial models): an inertial engine (``fallback_model_path``) runs
beside the model on the same IMU intervals (2-4 ms a frame on a CPU), so it is warm when images stop; the scheduler's
bridge steps and the first image after them (a new window, no pose yet) publish its motion chained onto the last pose,
with its covariance. ``camera_info_topic``: the camera is compared with the checkpoint's training camera
(``vift_ros.inference.camera``); a strong difference is warned about once, both are in ``/diagnostics``.

Per-frame path (what a frame costs beyond the engine's own push): the image callback converts the message without
copying the pixels and resizes them to the model's input (``StreamingVIO.prepare_image``) on the executor thread,
while the worker may still be inferring the previous frame; the worker writes the frame into the engine's
preallocated encoder input, publishes the odometry and only then steps the fallback filter; ``~/path`` (up to
``path_max_size`` poses, about 5 ms to serialise at 1024) is published only while someone subscribes to it.

Covariance (row-major 6x6, REP-103 order x, y, z, roll, pitch, yaw, in ``base_frame`` axes). Engines with their own
uncertainty (the inertial filter): its pose covariance re-expressed in ``odom`` axes, and its relative-pose
covariance over dt^2 in ``base_frame`` axes (``conversions.pose_covariance_to_base`` / ``twist_covariance_to_base``).
VIFT gives none, so documented priors: pose ``pose_covariance_diagonal * n`` with ``n`` the frames since the
trajectory started (a random walk), twist ``twist_covariance_diagonal``; both times ``warmup_covariance_scale`` while
the window is still filling. Never zero or NaN. The first message after a window or trajectory restart (not the
first of the node) carries ``RESTART_VARIANCE`` (1e6) on both diagonals instead: its pose and twist rest on one
frame interval of a fresh window.
"""
from __future__ import annotations

import argparse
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
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_srvs.srv import Trigger

from vift_ros.geometry import camera_to_base, invert_se3, pose6_to_matrix, quaternion_to_matrix
from vift_ros.inference.camera import Camera, camera_mismatch, model_camera
from vift_ros.inference.engines import default_threads
from vift_ros.inference.imu import NS_PER_S
from vift_ros.inference.scheduler import Event, FrameScheduler, Step
from vift_ros.inference.streaming import resolve_device
from vift_ros.processes import FINAL_COUNTS, NODE_READY
from vift_ros.ros.conversions import (body_twist, compressed_to_numpy, extrinsic_to_matrix, image_to_numpy,
                                      imu_to_numpy, ns_to_stamp, odometry_message, pose_covariance_to_base,
                                      pose_stamped, stamp_to_ns, transform_stamped, twist_covariance_to_base)
from vift_ros.ros.diagnostics import NodeDiagnostics
from vift_ros.ros.params import (NodeConfig, NodeSetupError, declare_parameters, help_epilog, parameter_log,
                                 parameter_table, qos_profile, qos_warning)

__all__ = ['NodeConfig', 'NodeSetupError', 'VIFTNode', 'main', 'parameter_table']  # the schema is re-exported

NODE_NAME = 'vift_node'
LOG_THROTTLE_S = 5.0  # scheduler warnings: at most one per reason in this time
RESTART_VARIANCE = 1e6  # diagonal of both covariances of the first odometry after a window or trajectory restart


class VIFTNode(Node):
    """The odometry node. Construct after ``rclpy.init``; raises :class:`NodeSetupError` when it cannot start."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.config = cfg = declare_parameters(self)
        self.get_logger().info(parameter_log(cfg, self.get_parameter('use_sim_time').value))
        try:
            device = str(resolve_device(cfg.device))
        except ValueError as err:
            raise NodeSetupError(f'parameter {err}') from None
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        self.model, self.engine = self._load_engine(device)
        self.inertial = self.engine.modality == 'inertial'
        if not cfg.num_threads and default_threads(self.engine):  # 1 for an inertial-only VIFT network
            torch.set_num_threads(default_threads(self.engine))
        self._prepare = getattr(self.engine, 'prepare_image', None) if not self.inertial else None
        self._fallback = None if self.inertial or cfg.fallback == 'none' else self._load_fallback()
        self._model_camera = model_camera(getattr(self.model, 'metadata', None))
        self._camera_warned = False
        self._t_base_camera = extrinsic_to_matrix(cfg.camera_extrinsic)
        self._r_body_imu = quaternion_to_matrix(np.asarray(cfg.imu_orientation, dtype=np.float64))
        self._pose_cov_diag = np.asarray(cfg.pose_covariance_diagonal, dtype=np.float64)
        self._twist_cov_diag = np.asarray(cfg.twist_covariance_diagonal, dtype=np.float64)

        # Shared between callbacks and the worker, guarded by _cond.
        self._cond = threading.Condition()
        self._scheduler = FrameScheduler(cfg.scheduler(self.engine.imu_len, self.inertial,
                                                       shift_imu=not self.engine.applies_time_offset,
                                                       bridge=self._fallback is not None), time.monotonic)
        topics = {'imu': cfg.imu_topic} if self.inertial else {'image': cfg.image_input, 'imu': cfg.imu_topic}
        self._diagnostics = NodeDiagnostics(self.get_name(), topics, cfg.model_path, self.engine.modality,
                                            time.monotonic(), cfg.stale_input_timeout)
        self._diagnostics.info['fallback'] = cfg.fallback_model_path if self._fallback is not None else 'none'
        self._diagnostics.info['precision'] = self.engine.precision.name
        if not self.inertial:
            self._diagnostics.info['model_camera'] = getattr(self._model_camera, 'describe', lambda: 'unknown')()
        self._stop = False
        self._logged: dict[str, float] = {}  # scheduler event reason -> last logged
        self._refused_topics: set[str] = set()
        self._path: deque = deque(maxlen=cfg.path_max_size)  # worker only

        self._odom_pub = self.create_publisher(Odometry, cfg.odom_topic, 10)
        self._path_pub = self.create_publisher(Path, '~/path', 1)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._tf = self._make_tf_broadcaster()
        self.create_service(Trigger, '~/reset', self._on_reset)
        self._subscribe()
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._worker = threading.Thread(target=self._run_worker, name='vift_inference', daemon=True)
        self._worker.start()
        self.get_logger().info(NODE_READY)

    # ----------------------------------------------------------------------------------------------- set-up
    def _load_engine(self, device: str):
        from vift_ros.inference.engines import make_engine
        from vift_ros.model import load_model

        spec = self.config.model_path
        try:
            model = load_model(spec, device=device)
        except Exception as err:  # noqa: BLE001 - any loader failure is fatal, with the loader's own message
            raise NodeSetupError(
                f'cannot load model_path={spec!r}: {err}. Set model_path:=/path/to/checkpoint.pt, or '
                f'model_path:=random for a smoke test with random weights') from None
        try:
            engine = make_engine(model, window=self.config.window_size or None, device=device,
                                 imu_time_offset=self.config.imu_time_offset, precision=self.config.precision)
        except ValueError as err:
            raise NodeSetupError(f'parameter window_size={self.config.window_size} with model_path={spec!r}: '
                                 f'{err}') from None
        if spec == 'random':
            self.get_logger().warning('model_path=random: RANDOM WEIGHTS (seeded, paper size). The odometry is '
                                      'meaningless; use this only for tests and benchmarks.')
        window = f'{engine.window} latents' if engine.window else 'none (filter)'
        self.get_logger().info(f'model {spec!r}: modality={engine.modality}, window={window}, device={device}, '
                               f'metadata={getattr(model, "metadata", {})}')
        self.get_logger().info(f'precision {engine.precision.name}: {engine.precision.reason}')
        return model, engine

    def _load_fallback(self):
        """The inertial engine that bridges camera drop-outs (fallback:=inertial). The scheduler has shifted the IMU
        stamps by imu_time_offset already, so the engine applies none."""
        from vift_ros.inference.engines import make_engine
        from vift_ros.model import load_model

        spec = self.config.fallback_model_path
        try:
            engine = make_engine(load_model(spec), imu_time_offset=0.0)
        except Exception as err:  # noqa: BLE001 - as for model_path
            raise NodeSetupError(f'cannot load fallback_model_path={spec!r}: {err}. Set fallback_model_path:=default '
                                 f'(the packaged inertial filter), or fallback:=none') from None
        if engine.modality != 'inertial':
            raise NodeSetupError(f'fallback_model_path={spec!r} is a {engine.modality} model; the fallback needs an '
                                 f'inertial one (default: the packaged inertial filter)')
        self.get_logger().info(f'fallback: camera drop-outs are bridged by {spec!r} on {self.config.imu_topic}')
        return engine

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
            Imu, cfg.imu_topic, self._on_imu, qos_profile(cfg.imu_qos, cfg.imu_queue_depth),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=qos_warning(self, cfg.imu_topic, 'imu_qos')))
        if self.inertial:
            self.get_logger().info(f'inertial-only model: images are not used; one step per '
                                   f'{cfg.inertial_step_samples} IMU sample periods on {cfg.imu_topic}')
            return
        compressed = cfg.image_transport == 'compressed'
        self.create_subscription(
            CompressedImage if compressed else Image, cfg.image_input,
            self._on_compressed if compressed else self._on_image, qos_profile(cfg.image_qos, cfg.image_queue_depth),
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=qos_warning(self, cfg.image_input, 'image_qos')))
        if cfg.camera_info_topic:  # best effort matches reliable and best-effort publishers alike
            self.create_subscription(CameraInfo, cfg.camera_info_topic, self._on_camera_info,
                                     qos_profile('sensor_data', 1))

    # ------------------------------------------------------------------------------------------- callbacks
    def _on_imu(self, msg: Imu) -> None:
        stamp, acc, gyro = imu_to_numpy(msg)
        with self._cond:
            self._diagnostics.received('imu', time.monotonic())
            self._log(self._scheduler.add_imu(stamp, self._r_body_imu @ acc, self._r_body_imu @ gyro))
            self._cond.notify_all()

    def _on_image(self, msg: Image) -> None:
        received = time.monotonic()
        try:
            pixels = image_to_numpy(msg)
        except ValueError as err:  # UnsupportedEncodingError or a malformed message
            with self._cond:
                self._scheduler.counts.drop('unsupported image')
            if self.config.image_topic not in self._refused_topics:
                self._refused_topics.add(self.config.image_topic)
                self.get_logger().error(f'{self.config.image_topic}: {err}; these images are dropped')
            return
        self._add_image(msg.header.stamp, received, pixels, msg.encoding)

    def _on_compressed(self, msg: CompressedImage) -> None:
        received = time.monotonic()
        try:
            pixels, encoding = compressed_to_numpy(msg)
        except ValueError as err:  # CompressedImageError: bad format string or data OpenCV cannot decode
            with self._cond:
                self._scheduler.counts.drop('undecodable image')
            self.get_logger().error(f'{self.config.image_input}: {err}; image dropped',
                                    throttle_duration_sec=LOG_THROTTLE_S)
            return
        self._add_image(msg.header.stamp, received, pixels, encoding)

    def _add_image(self, stamp, received: float, pixels: np.ndarray, encoding: str) -> None:
        if self._prepare is not None:  # resize here, outside the lock, while the worker may be inferring
            try:
                pixels = self._prepare(pixels, encoding)
            except ValueError as err:
                with self._cond:
                    self._scheduler.counts.drop('unsupported image')
                self.get_logger().error(f'{self.config.image_input}: {err}; image dropped',
                                        throttle_duration_sec=LOG_THROTTLE_S)
                return
        with self._cond:
            self._diagnostics.received('image', received)
            self._log(self._scheduler.add_image(stamp_to_ns(stamp), pixels, encoding))
            self._cond.notify_all()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        camera = Camera(int(msg.width), int(msg.height), float(msg.k[0]))
        with self._cond:
            self._diagnostics.info['camera_info'] = camera.describe()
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
        frame, result = step.frame, None
        if step.new_trajectory:
            self._path.clear()
        if not step.bridged:
            if step.imu is None:  # a new window
                self.engine.reset()
            result = self.engine.push(frame.stamp_ns / NS_PER_S, imu=step.imu, image=frame.pixels,
                                      encoding=frame.encoding or None)
        if result is not None:
            with self._cond:
                r_origin = self._scheduler.origin[:3, :3]
                camera_pose = self._scheduler.chain(result.pose, result.warming_up)
                frames, restarted = self._scheduler.frames_in_trajectory, self._scheduler.after_restart
            self._publish_step(step, camera_pose, result, r_origin, frames, restarted)
            self._push_fallback(step)  # after publishing: the filter stays warm off the latency path
            return
        fallback = self._push_fallback(step)
        if fallback is None:
            return
        # a bridge step, or the first image after them: the fallback's motion
        with self._cond:
            camera_pose = self._scheduler.bridge(pose6_to_matrix(np.asarray(fallback.rel_pose, dtype=np.float64)))
            frames = self._scheduler.frames_in_trajectory
        r_origin = camera_pose[:3, :3] @ fallback.pose[:3, :3].T  # the fallback's start axes in the trajectory's
        self._publish_step(step, camera_pose, fallback, r_origin, frames, False)

    def _publish_step(self, step: Step, camera_pose: np.ndarray, result, r_origin: np.ndarray, frames: int,
                      restarted: bool) -> None:
        frame = step.frame
        self._publish(frame.stamp_ns, camera_pose, result, r_origin, step.interval_ns / NS_PER_S, frames, restarted)
        with self._cond:
            self._diagnostics.published(float(result.latency_s), time.monotonic() - frame.received)

    def _push_fallback(self, step: Step):
        """Step the inertial engine beside the model (restarted where the scheduler has no rows for it)."""
        if self._fallback is None:
            return None
        if step.fallback_imu is None:
            self._fallback.reset()
        return self._fallback.push(step.frame.stamp_ns / NS_PER_S, imu=step.fallback_imu)

    def _publish(self, stamp_ns: int, camera_pose: np.ndarray, result, r_origin: np.ndarray, dt_s: float,
                 frames: int, restarted: bool) -> None:
        cfg = self.config
        t_bc = self._t_base_camera
        base_pose = camera_to_base(camera_pose[None], t_bc)[0]
        twist = body_twist(t_bc @ pose6_to_matrix(np.asarray(result.rel_pose, dtype=np.float64)) @ invert_se3(t_bc),
                           dt_s)
        if restarted:  # first message after a restart: no fusion filter may take it for confident
            pose_cov = twist_cov = np.eye(6) * RESTART_VARIANCE
        elif result.pose_cov is not None:  # the engine's own uncertainty
            pose_cov = pose_covariance_to_base(result.pose_cov, t_bc, base_pose, r_origin)
            twist_cov = twist_covariance_to_base(result.rel_cov, t_bc, dt_s)
        else:  # VIFT: the documented priors
            scale = cfg.warmup_covariance_scale if result.warming_up else 1.0
            pose_cov, twist_cov = np.diag(self._pose_cov_diag * frames * scale), np.diag(self._twist_cov_diag * scale)
        self._odom_pub.publish(odometry_message(stamp_ns, cfg.odom_frame, cfg.base_frame, base_pose, twist,
                                                pose_cov, twist_cov))
        self._path.append(pose_stamped(stamp_ns, cfg.odom_frame, base_pose))
        if self._path_pub.get_subscription_count():  # serialising 1024 poses costs ~5 ms a frame
            path = Path(poses=list(self._path))
            path.header.stamp, path.header.frame_id = ns_to_stamp(stamp_ns), cfg.odom_frame
            self._path_pub.publish(path)
        if self._tf is not None:
            self._tf.sendTransform(transform_stamped(stamp_ns, cfg.odom_frame, cfg.base_frame, base_pose))

    def _publish_diagnostics(self) -> None:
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
        """Totals since start: odometry published, images skipped, frames bridged, drops and restarts by reason."""
        with self._cond:
            counts = self._scheduler.counts.copy()
            return {'published': self._diagnostics.frames_published, 'skipped': counts.skipped,
                    'bridged': counts.bridged, 'drops': counts.drops, 'resets': counts.resets}

    def destroy_node(self) -> None:
        self.stop()
        self.get_logger().info(FINAL_COUNTS + json.dumps(self.final_counts(), sort_keys=True))
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vift_node`` (``ros2 run vift_ros vift_node``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=help_epilog(),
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
