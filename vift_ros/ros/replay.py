"""vift_replay: play a rosbag2 (sqlite3 or MCAP) through rclpy publishers, a stand-in for ``ros2 bag play``.

Messages are published as the CDR bytes stored in the bag (no re-serialization), each topic with the QoS its recorder
offered (so ``/tf_static`` is TRANSIENT_LOCAL). Two pacings:

- ``--rate R`` (default 1): the recorded relative timing scaled by R.
- ``--lockstep``: as fast as the node can go, deterministically. For each frame message (``--lockstep-topic``,
  default the bag's Image topic, else its CompressedImage topic, else its Odometry topic) every message stamped up
  to the frame is published first,
  then the frame, then the replay waits until ``--odom-topic`` carries an Odometry with the frame's header stamp
  (bounded by ``--lockstep-timeout``). The first frame produces no odometry and is not waited for. An inertial-only
  node steps on the IMU, so the same rule holds: IMU up to each frame stamp, then wait for that stamp on /odom.
  ``--lockstep-depth N`` keeps up to N frames in flight (the replay waits only when N are unanswered): with 2 the
  node receives the next frame and its IMU while it infers the current one, as it would from a camera. (The IMU of
  the next interval is not published ahead of the wait: a node would take IMU that runs a whole interval past the
  image it waits for as a camera drop-out, and bridge it.)

Any message type installed for rclpy is played (e.g. ``sensor_msgs/CompressedImage``). Before the first message it
waits (bounded by ``--wait-for-subscribers``) until the topics in ``--wait-topics`` (default: the Image,
CompressedImage and Imu topics played) have matched subscribers, and in lockstep for a publisher on the odometry
topic, then lets discovery settle for a second, so nothing is lost to it.
"""
from __future__ import annotations

import argparse
import importlib
import json
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.utilities import timeout_sec_to_nsec
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header
from tqdm import tqdm

from vift_ros.bag.reader import BagMessage, BagReadError, iter_messages, topic_infos
from vift_ros.ros.conversions import NS_PER_S, ns_to_stamp, stamp_to_ns

# After a publisher sees its subscriber, the subscriber may not have matched the publisher yet: it drops what it
# receives before that, and a reliable writer resends only on its next heartbeat (Fast DDS: every 3 s), by which time
# the node may have given up on the frame's IMU (max_imu_wait). Settling longer than one heartbeat period covers it.
DISCOVERY_SETTLE_S = 3.5
IMAGE_TYPE = 'sensor_msgs/msg/Image'
COMPRESSED_IMAGE_TYPE = 'sensor_msgs/msg/CompressedImage'
IMU_TYPE = 'sensor_msgs/msg/Imu'
ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'


class ReplayError(RuntimeError):
    """The bag cannot be replayed as asked."""


@dataclass
class ReplayOptions:
    """What to play and how; see ``vift_replay --help``."""

    bag: Path
    rate: float = 1.0
    lockstep: bool = False
    clock: bool = False
    topics: list[str] | None = None
    start: float = 0.0
    duration: float | None = None
    wait_for_subscribers: float = 10.0
    wait_topics: list[str] | None = None
    odom_topic: str = '/odom'
    skipped_topic: str = '/vift_node/skipped_images'  # images the node will not answer (std_msgs/Header)
    lockstep_topic: str | None = None
    lockstep_timeout: float = 30.0
    lockstep_depth: int = 1
    progress: bool = True


@dataclass
class ReplaySummary:
    """What was played (``wall_s`` with the waits for subscribers, ``play_s`` from the first to the last message);
    in lockstep also the node's per-frame latency (frame publish -> odometry receipt)."""

    published: dict[str, int] = field(default_factory=dict)
    skipped_topics: dict[str, str] = field(default_factory=dict)
    unmatched_topics: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    play_s: float = 0.0
    frames: int = 0
    frames_answered: int = 0
    frames_skipped: int = 0  # lockstep: images the node said it would not answer (~/skipped_images)
    lockstep_timeouts: int = 0
    latencies_s: list[float] = field(default_factory=list)

    def format(self) -> str:
        lines = [f'published {sum(self.published.values())} messages in {self.play_s:.2f} s '
                 f'({self.wall_s:.2f} s with waits)']
        lines += [f'  {topic}: {count}' for topic, count in self.published.items()]
        lines += [f'  skipped {topic}: {why}' for topic, why in self.skipped_topics.items()]
        if self.unmatched_topics:
            lines.append(f'  no subscriber matched in time: {", ".join(self.unmatched_topics)}')
        if self.frames:
            lines.append(f'  lockstep: {self.frames} frames, {self.frames_answered} answered, '
                         f'{self.frames_skipped} skipped by the node, '
                         f'{self.lockstep_timeouts} timed out')
        if self.latencies_s:
            lat = np.asarray(self.latencies_s) * 1e3
            lines.append(f'  frame -> odometry latency: mean {lat.mean():.1f} ms, p95 {np.percentile(lat, 95):.1f} ms; '
                         f'{self.frames / self.play_s:.2f} frames/s end to end')
        return '\n'.join(lines)


def frame_groups(messages: Iterable[BagMessage], frame_topic: str
                 ) -> Iterator[tuple[list[BagMessage], BagMessage | None]]:
    """Lockstep's unit: ``(the messages to publish before a frame, the frame)``, in bag order, the messages stamped
    up to the frame (those stamped with it included, wherever the bag puts them) before it; after the last frame,
    ``(the rest, None)``."""
    before: list[BagMessage] = []
    held: BagMessage | None = None
    for msg in messages:
        if held is not None and msg.timestamp_ns > held.timestamp_ns:
            yield before, held
            before, held = [], None
        if msg.topic == frame_topic:
            if held is not None:  # two frames with one stamp: the first goes as it is
                yield before, held
                before = []
            held = msg
        else:
            before.append(msg)
    if held is not None or before:
        yield before, held


def header_stamp_ns(rawdata: bytes) -> int:
    """Header stamp (ns) of a CDR message whose first field is a std_msgs/Header, read without deserializing."""
    if len(rawdata) < 12:
        raise ValueError(f'CDR message of {len(rawdata)} bytes is too short for a header')
    endian = '<' if rawdata[1] & 1 else '>'
    sec, nanosec = struct.unpack_from(endian + 'iI', rawdata, 4)
    return sec * NS_PER_S + nanosec


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Type``; ImportError when the package is not installed."""
    package, _, name = msgtype.split('/')
    module = importlib.import_module(f'{package}.msg')
    return getattr(module, name)


def qos_from_bag(offered: list[Qos], msgtype: str) -> QoSProfile:
    """The rclpy QoS of the first profile the recorder offered; default KEEP_LAST RELIABLE VOLATILE."""
    depth = 1000 if msgtype == IMU_TYPE else 10
    if not offered:
        return QoSProfile(depth=depth)
    q = offered[0]
    profile = QoSProfile(depth=max(int(q.depth), 1) if q.history != QosHistory.KEEP_ALL else depth)
    profile.history = HistoryPolicy.KEEP_ALL if q.history == QosHistory.KEEP_ALL else HistoryPolicy.KEEP_LAST
    profile.reliability = (ReliabilityPolicy.BEST_EFFORT if q.reliability == QosReliability.BEST_EFFORT
                           else ReliabilityPolicy.RELIABLE)
    profile.durability = (DurabilityPolicy.TRANSIENT_LOCAL if q.durability == QosDurability.TRANSIENT_LOCAL
                          else DurabilityPolicy.VOLATILE)
    return profile


class _OdomWaiter:
    """Records the receipt time of every Odometry stamp on a topic, and the stamps of the images the node says it
    will not answer (``skipped_topic``: ``std_msgs/Header``, e.g. thinned to its frame interval). :meth:`wait` waits
    on these two subscriptions alone (an rclpy wait set, as ``rclpy.wait_for_message`` does) and takes what came in
    the calling thread: no executor pass over every entity of the node (about 0.3 ms of Python each) and no hand-over
    to another thread on the latency path. Nothing else may spin ``node`` meanwhile."""

    def __init__(self, node: Node, topic: str, skipped_topic: str | None = None) -> None:
        self._seen: dict[int, float] = {}
        self._skipped: set[int] = set()
        self.subscription = node.create_subscription(Odometry, topic, _untaken, QoSProfile(depth=100))
        self.skipped_subscription = None if not skipped_topic else node.create_subscription(
            Header, skipped_topic, _untaken, QoSProfile(depth=100))
        self._subscriptions = [s for s in (self.subscription, self.skipped_subscription) if s is not None]
        self._interrupt = SignalHandlerGuardCondition(context=node.context)
        self._wait_set = _rclpy.WaitSet(len(self._subscriptions), 1, 0, 0, 0, 0, node.context.handle)

    def _take(self) -> None:
        """Take every message queued on the two subscriptions."""
        now = time.monotonic()
        for subscription in self._subscriptions:
            with subscription.handle:
                while (taken := subscription.handle.take_message(subscription.msg_type, subscription.raw)):
                    if subscription is self.subscription:
                        self._seen[stamp_to_ns(taken[0].header.stamp)] = now
                    else:
                        self._skipped.add(stamp_to_ns(taken[0].stamp))

    def _block(self, timeout_s: float) -> None:
        """Wait until a message comes or ``timeout_s`` passes; KeyboardInterrupt on SIGINT."""
        wait_set = self._wait_set
        wait_set.clear_entities()
        for subscription in self._subscriptions:
            wait_set.add_subscription(subscription.handle)
        wait_set.add_guard_condition(self._interrupt.handle)
        wait_set.wait(timeout_sec_to_nsec(timeout_s))
        if self._interrupt.handle.pointer in wait_set.get_ready_entities('guard_condition'):
            raise KeyboardInterrupt

    def wait(self, stamp_ns: int, timeout_s: float) -> float | bool | None:
        """Receipt time (monotonic) of the odometry with ``stamp_ns``, False when the node said it skips that image,
        or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._take()
            if stamp_ns in self._seen:
                self._skipped.discard(stamp_ns)
                return self._seen.pop(stamp_ns)
            if stamp_ns in self._skipped:
                self._skipped.discard(stamp_ns)
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._block(left)


def _untaken(_msg) -> None:
    """The callback of subscriptions whose messages are taken directly (:class:`_OdomWaiter`), never spun."""


class BagReplayer:
    """Publishes a bag on ``node``; :meth:`run` plays it once and returns a :class:`ReplaySummary`. In lockstep the
    replay takes the odometry itself while it waits (:class:`_OdomWaiter`): nothing may spin ``node`` then."""

    def __init__(self, node: Node, options: ReplayOptions) -> None:
        self.node = node
        self.options = options
        if options.rate <= 0:
            raise ReplayError(f'--rate must be positive, got {options.rate}')
        if options.lockstep_depth < 1:
            raise ReplayError(f'--lockstep-depth must be at least 1, got {options.lockstep_depth}')
        try:
            infos = topic_infos(options.bag)
        except BagReadError as err:
            raise ReplayError(str(err)) from None
        wanted = options.topics or list(infos)
        missing = [t for t in wanted if t not in infos]
        if missing:
            raise ReplayError(f'{options.bag}: no topic {", ".join(missing)} (bag has {", ".join(infos) or "none"})')
        self.summary = ReplaySummary()
        self._counts = {topic: info.count for topic, info in infos.items()}
        self.publishers = {}
        self.msgtypes = {}
        for topic in wanted:
            info = infos[topic]
            try:
                cls = message_class(info.msgtype)
            except (ImportError, AttributeError, ValueError):
                self.summary.skipped_topics[topic] = f'message type {info.msgtype} is not installed'
                continue
            self.publishers[topic] = node.create_publisher(cls, topic, qos_from_bag(info.offered_qos, info.msgtype))
            self.msgtypes[topic] = info.msgtype
        if not self.publishers:
            raise ReplayError(f'{options.bag}: nothing to play ({self.summary.skipped_topics})')
        unplayed = [t for t in options.wait_topics or [] if t not in self.publishers]
        if unplayed:
            raise ReplayError(f'--wait-topics {", ".join(unplayed)}: not played, so never waited for (played: '
                              f'{", ".join(self.publishers)})')
        self.frame_topic = self._frame_topic() if options.lockstep else None
        self.clock_pub = None
        if options.clock:
            self.clock_pub = node.create_publisher(Clock, '/clock', 10)
        self.odom = None
        if options.lockstep:
            self.odom = _OdomWaiter(node, options.odom_topic, options.skipped_topic)

    def _frame_topic(self) -> str:
        if self.options.lockstep_topic:
            if self.options.lockstep_topic not in self.publishers:
                raise ReplayError(f'--lockstep-topic {self.options.lockstep_topic} is not played')
            return self.options.lockstep_topic
        for wanted in (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE, ODOMETRY_TYPE):
            for topic, msgtype in self.msgtypes.items():
                if msgtype == wanted:
                    return topic
        raise ReplayError('--lockstep needs an Image, CompressedImage or Odometry topic to pace on '
                          '(or --lockstep-topic)')

    def wait_for_subscribers(self) -> None:
        """Wait, bounded, until the sensor topics have subscribers (and, in lockstep, /odom has a publisher)."""
        topics = self.options.wait_topics
        if topics is None:
            topics = [t for t, m in self.msgtypes.items() if m in (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE, IMU_TYPE)]
        deadline = time.monotonic() + self.options.wait_for_subscribers
        while True:
            unmatched = [t for t in topics if t in self.publishers and self.publishers[t].get_subscription_count() == 0]
            if self.odom is not None and self.node.count_publishers(self.options.odom_topic) == 0:
                unmatched.append(f'{self.options.odom_topic} (no publisher)')
            if not unmatched or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        self.summary.unmatched_topics = unmatched
        if self.options.wait_for_subscribers > 0:
            time.sleep(DISCOVERY_SETTLE_S)
        if unmatched:
            self.node.get_logger().warning(f'no subscriber matched within {self.options.wait_for_subscribers} s on: '
                                           f'{", ".join(unmatched)}; playing anyway')

    def _selected(self) -> Iterator[BagMessage]:
        bag_start = next(iter_messages(self.options.bag)).timestamp_ns  # of all topics, played or not
        start_ns = bag_start + int(self.options.start * NS_PER_S)
        for msg in iter_messages(self.options.bag, list(self.publishers)):
            if msg.timestamp_ns < start_ns:
                continue
            if self.options.duration is not None and msg.timestamp_ns > start_ns + self.options.duration * NS_PER_S:
                return
            yield msg

    def _publish(self, msg: BagMessage) -> None:
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=ns_to_stamp(msg.timestamp_ns)))
        self.publishers[msg.topic].publish(msg.rawdata)
        self.summary.published[msg.topic] = self.summary.published.get(msg.topic, 0) + 1

    def run(self) -> ReplaySummary:
        """Play the bag once."""
        started = time.monotonic()
        self.wait_for_subscribers()
        messages = self._selected()
        whole_bag = self.options.start == 0 and self.options.duration is None
        total = sum(self._counts[t] for t in self.publishers) if whole_bag else None
        bar = tqdm(total=total, unit='msg', disable=not self.options.progress, desc='vift_replay')
        playing = time.monotonic()
        if self.options.lockstep:
            self._run_lockstep(messages, bar)
        else:
            self._run_timed(messages, bar)
        self.summary.play_s = time.monotonic() - playing
        bar.close()
        for pub in [*self.publishers.values(), *([self.clock_pub] if self.clock_pub is not None else [])]:
            pub.wait_for_all_acked(Duration(seconds=10.0))  # bounded: a reader may have gone
        self.summary.wall_s = time.monotonic() - started
        return self.summary

    def _run_timed(self, messages: Iterable[BagMessage], bar: tqdm) -> None:
        t0_bag = t0_wall = None
        for msg in messages:
            if t0_bag is None:
                t0_bag, t0_wall = msg.timestamp_ns, time.monotonic()
            delay = t0_wall + (msg.timestamp_ns - t0_bag) / NS_PER_S / self.options.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._publish(msg)
            bar.update()

    def _run_lockstep(self, messages: Iterable[BagMessage], bar: tqdm) -> None:
        in_flight: deque[tuple[int, float]] = deque()  # (stamp, publish time) of frames whose odometry is due
        groups = frame_groups(messages, self.frame_topic)
        group = next(groups, None)
        while group is not None:
            before, frame = group
            for msg in before:
                self._publish(msg)
                bar.update()
            if frame is not None:
                self._publish_frame(frame, in_flight)
                bar.update()
            group = next(groups, None)  # read from the bag while the node works on the frame, not after its answer
            while len(in_flight) >= self.options.lockstep_depth:
                self._await_odometry(*in_flight.popleft())
        while in_flight:
            self._await_odometry(*in_flight.popleft())

    def _publish_frame(self, frame: BagMessage, in_flight: deque[tuple[int, float]]) -> None:
        """Publish ``frame``; its odometry is due unless it is the first (which produces none)."""
        stamp = header_stamp_ns(frame.rawdata)
        self._publish(frame)
        self.summary.frames += 1
        if self.summary.frames > 1:
            in_flight.append((stamp, time.monotonic()))

    def _await_odometry(self, stamp: int, published: float) -> None:
        answered = self.odom.wait(stamp, self.options.lockstep_timeout)
        if answered is False:  # the node skipped this image (its frame interval): nothing to wait for
            self.summary.frames_skipped += 1
            return
        if answered is None:
            self.summary.lockstep_timeouts += 1
            self.node.get_logger().warning(f'lockstep: no {self.options.odom_topic} for frame stamp {stamp} ns within '
                                           f'{self.options.lockstep_timeout} s; continuing')
            return
        self.summary.frames_answered += 1
        self.summary.latencies_s.append(answered - published)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='vift_replay', formatter_class=argparse.RawDescriptionHelpFormatter, description=__doc__.split('\n\n')[0],
        epilog='Examples:\n  vift_replay bags/kitti_06 --rate 2 --clock\n'
               '  vift_replay bags/kitti_06 --lockstep --summary-json replay.json')
    parser.add_argument('bag', type=Path, help='rosbag2 folder (sqlite3 or MCAP storage)')
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1)')
    pace.add_argument('--lockstep', action='store_true',
                      help='publish each frame after the messages stamped up to it, then wait for its odometry')
    parser.add_argument('--clock', action='store_true', help='publish /clock with each message time (use_sim_time)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='play only these topics (default all)')
    parser.add_argument('--start', type=float, default=0.0, metavar='S', help='skip the first S seconds of the bag')
    parser.add_argument('--duration', type=float, metavar='D', help='play at most D seconds')
    parser.add_argument('--wait-for-subscribers', type=float, default=10.0, metavar='S',
                        help='wait up to S seconds for matched subscribers before the first message (default 10)')
    parser.add_argument('--wait-topics', nargs='+', metavar='TOPIC',
                        help='topics that must have a subscriber (default: the Image, CompressedImage and Imu '
                             'topics played)')
    parser.add_argument('--odom-topic', default='/odom', help='odometry topic waited for in lockstep')
    parser.add_argument('--skipped-topic', default='/vift_node/skipped_images',
                        help="lockstep: the node's std_msgs/Header notices of images it will not answer (thinned to "
                             "its frame interval, dropped); such a frame is not waited for (default: "
                             "/vift_node/skipped_images)")
    parser.add_argument('--lockstep-topic',
                        help='frame topic of lockstep (default: the Image, else CompressedImage, else Odometry topic)')
    parser.add_argument('--lockstep-timeout', type=float, default=30.0, metavar='S',
                        help='longest wait for one frame\'s odometry (default 30)')
    parser.add_argument('--lockstep-depth', type=int, default=1, metavar='N',
                        help='frames in flight: the next frame is published while fewer than N await their odometry '
                             '(default 1: wait for each; 2: the node receives a frame while it infers the one before, '
                             'as from a camera)')
    parser.add_argument('--summary-json', type=Path, metavar='PATH', help='also write the summary as JSON')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    return parser


LOCKSTEP_ONLY = (('odom_topic', '--odom-topic'), ('skipped_topic', '--skipped-topic'),
                 ('lockstep_topic', '--lockstep-topic'),
                 ('lockstep_timeout', '--lockstep-timeout'), ('lockstep_depth', '--lockstep-depth'))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vift_replay``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    lockstep_only = [flag for dest, flag in LOCKSTEP_ONLY if getattr(args, dest) != parser.get_default(dest)]
    if lockstep_only and not args.lockstep:
        verb = 'applies' if len(lockstep_only) == 1 else 'apply'
        parser.error(f'{", ".join(lockstep_only)} {verb} to --lockstep only')
    if args.wait_topics and args.wait_for_subscribers <= 0:
        parser.error('--wait-topics needs a positive --wait-for-subscribers (0 does not wait)')
    options = ReplayOptions(
        bag=args.bag, rate=args.rate, lockstep=args.lockstep, clock=args.clock, topics=args.topics, start=args.start,
        duration=args.duration, wait_for_subscribers=args.wait_for_subscribers, wait_topics=args.wait_topics,
        odom_topic=args.odom_topic, skipped_topic=args.skipped_topic, lockstep_topic=args.lockstep_topic,
        lockstep_timeout=args.lockstep_timeout,
        lockstep_depth=args.lockstep_depth, progress=not args.quiet)
    rclpy.init(args=['vift_replay'])
    node = Node('vift_replay')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    try:
        replayer = BagReplayer(node, options)
        if not options.lockstep:  # lockstep takes the odometry itself while it waits
            spinner.start()
        summary = replayer.run()
    except ReplayError as err:
        print(f'vift_replay: error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    finally:
        executor.shutdown()
        if spinner.is_alive():
            spinner.join()
        node.destroy_node()
        rclpy.try_shutdown()
    print(summary.format())
    if args.summary_json:
        args.summary_json.write_text(json.dumps(asdict(summary), indent=2))
    return 0 if summary.lockstep_timeouts == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
