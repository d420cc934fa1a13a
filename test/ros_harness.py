"""Helpers for the ROS tests: a spinning rclpy context with collecting subscribers, KITTI streams, child processes.

Use only inside tests that take the ``ros_domain`` fixture (own ROS_DOMAIN_ID, localhost discovery).
"""
from __future__ import annotations

import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from PIL import Image as PILImage
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy.io import loadmat

from vift_ros.processes import console_script, start_logged, wait_for_log
from vift_ros.processes import stop as stop_process

__all__ = ['console_script', 'start_process', 'stop_process', 'wait_for_log']  # re-exported for the test modules

REPO = Path(__file__).resolve().parents[1]
T0_NS = 1_317_384_000 * 1_000_000_000  # a 2011 epoch stamp, as in real KITTI drives
SLOW_MACHINE_IMU_WAIT = 10.0  # [s] see Harness.start_vift
SLOW_MACHINE_STALE_S = 600.0  # [s] see Harness.start_vift
DEADLINE_S = 60.0  # default bound of every wait for a condition: only reached when the condition never comes


class Collector:
    """Messages received on one subscription, with a blocking wait."""

    def __init__(self) -> None:
        self.messages: list = []
        self._cond = threading.Condition()

    def __call__(self, msg) -> None:
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def wait_for(self, count: int, timeout: float = DEADLINE_S, what: str = 'messages') -> list:
        """All messages so far, once there are at least ``count``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.messages) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f'got {len(self.messages)} of {count} {what} within {timeout} s')
                self._cond.wait(left)
            return list(self.messages)

    def wait_until(self, predicate, timeout: float = DEADLINE_S, what: str = 'a matching message'):
        """First message (newest first) satisfying ``predicate``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for msg in reversed(self.messages):
                    if predicate(msg):
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f'no {what} within {timeout} s ({len(self.messages)} received)')
                self._cond.wait(left)


class Harness:
    """A private rclpy context spinning a test node (and any node added) in a background thread."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = Node('harness', context=self.context)
        self.executor.add_node(self.node)
        self._nodes: list[Node] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        # Not executor.spin(): executor.shutdown() from another thread races with its wait set (rclpy raises in it).
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def subscribe(self, msg_type, topic: str, qos=100) -> Collector:
        collector = Collector()
        self.node.create_subscription(msg_type, topic, collector, qos)
        return collector

    def add(self, node: Node) -> Node:
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    def remove(self, node: Node) -> None:
        """Stop spinning ``node`` and destroy it (a test that runs several vift_node one after the other)."""
        self._nodes.remove(node)
        self.executor.remove_node(node)
        node.destroy_node()

    def start_vift(self, **params):
        """An in-process VIFTNode with the given parameter overrides.

        ``max_imu_wait`` (a wall-clock deadline) defaults to ``SLOW_MACHINE_IMU_WAIT`` here, unless the test sets it:
        a loaded CI machine can stall the process for longer than the node's 0.5 s between taking an image and the
        IMU messages published before it, and the tests check what the node computes, not how fast the machine is.
        ``stale_input_timeout`` likewise defaults to ``SLOW_MACHINE_STALE_S``, so that a stall after the last input
        does not turn 'tracking' or 'degraded' into 'waiting for data' (an input never received still does).
        """
        from vift_ros.ros.node import VIFTNode
        params.setdefault('max_imu_wait', SLOW_MACHINE_IMU_WAIT)
        params.setdefault('stale_input_timeout', SLOW_MACHINE_STALE_S)
        overrides = [Parameter(name, value=value) for name, value in params.items()]
        return self.add(VIFTNode(context=self.context, parameter_overrides=overrides))

    def wait_matched(self, publisher, timeout: float = DEADLINE_S) -> None:
        """Both ends matched: ``publisher`` sees a subscriber, and every added node's subscriptions to its topic see
        a publisher (a best-effort sample sent before the reader has matched the writer is lost)."""
        wait_matched(publisher, timeout)
        readers = [sub for node in self._nodes for sub in node.subscriptions if sub.topic_name == publisher.topic_name]
        deadline = time.monotonic() + timeout
        while any(sub.get_publisher_count() == 0 for sub in readers):
            assert time.monotonic() < deadline, (f'{publisher.topic_name}: a subscription saw no publisher '
                                                 f'in {timeout} s')
            time.sleep(0.02)

    def call(self, client, request, timeout: float = DEADLINE_S):
        assert client.wait_for_service(timeout_sec=timeout), f'service {client.srv_name} not available'
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < deadline, f'service {client.srv_name} did not answer'
            time.sleep(0.01)
        return future.result()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=DEADLINE_S)
        self.executor.shutdown()
        for node in [*self._nodes, self.node]:
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def wait_matched(publisher, timeout: float = DEADLINE_S) -> None:
    deadline = time.monotonic() + timeout
    while publisher.get_subscription_count() == 0:
        assert time.monotonic() < deadline, f'no subscriber matched {publisher.topic_name} within {timeout} s'
        time.sleep(0.02)


@dataclass
class KittiStream:
    """First frames of a real KITTI sequence: frame stamps, grey images, IMU stamps and rows (row 10 i at frame i)."""

    frame_ns: np.ndarray
    images: list[np.ndarray]
    imu_ns: np.ndarray
    imu: np.ndarray

    def imu_between(self, after_ns: int | None, upto_ns: int) -> range:
        """Indices of IMU samples with ``after < stamp <= upto``."""
        lo = 0 if after_ns is None else int(np.searchsorted(self.imu_ns, after_ns, side='right'))
        hi = int(np.searchsorted(self.imu_ns, upto_ns, side='right'))
        return range(lo, hi)


def kitti_stream(gray51_root: Path, frames: int, sequence: str = '06') -> KittiStream:
    from vift_ros.data.kitti import imu_row_times
    seq = gray51_root / 'sequences' / sequence
    times = np.loadtxt(seq / 'times.txt')[:frames]
    frame_ns = T0_NS + np.round(times * 1e9).astype(np.int64)
    images = [np.array(PILImage.open(seq / 'image_0' / f'{i:06d}.png').convert('L')) for i in range(frames)]
    imu = loadmat(gray51_root / 'imus' / f'{sequence}.mat')['imu_data_interp'][:10 * (frames - 1) + 1]
    return KittiStream(frame_ns, images, imu_row_times(frame_ns), imu)


def start_process(*args: str, log: Path) -> subprocess.Popen:
    """A console script of the venv (``vift_node``, ...) with the test's ROS environment, output to ``log``."""
    return start_logged([console_script(args[0]), *args[1:]], log)
