"""vift_replay and vift_record over real DDS, and the end-to-end run: KITTI 06 bag -> replay -> node -> record."""
from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from ros_harness import DEADLINE_S, SLOW_MACHINE_IMU_WAIT, console_script, start_process, stop_process, wait_for_log
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, Imu

from bag_fixtures import kitti_copy

from vift_ros.bag import ConversionOptions, convert_kitti, iter_messages, read_bag, topic_infos
from vift_ros.checkpoints import load_model, save_checkpoint
from vift_ros.data.trajectory import read_trajectory
from vift_ros.engines.offline import run_streaming
from vift_ros.geometry import camera_to_base, chain_poses
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.ros import record, replay
from vift_ros.ros.conversions import odometry_message, odometry_to_matrix, stamp_to_ns
from vift_ros.ros.replay import header_stamp_ns, qos_from_bag

E2E_FRAMES = 14  # 13 latents: the window of 11 fills, then slides twice


@pytest.fixture(scope='module')
def bag06(gray51_root, tmp_path_factory):
    """The real first frames of KITTI 06 (grey image_0, .mat IMU, ground truth) as a sqlite3 bag."""
    out = tmp_path_factory.mktemp('bags') / 'kitti_06'
    convert_kitti(gray51_root, '06', out, ConversionOptions(camera='image_0', frames=(0, E2E_FRAMES)))
    return out


@pytest.fixture(scope='module')
def bag06_short(gray51_root, tmp_path_factory):
    out = tmp_path_factory.mktemp('bags') / 'kitti_06_short'
    convert_kitti(gray51_root, '06', out, ConversionOptions(camera='image_0', frames=(0, 6), storage='mcap'))
    return out


@pytest.fixture(scope='module')
def inertial_ckpt(tmp_path_factory):
    torch.manual_seed(3)
    return str(save_checkpoint(tmp_path_factory.mktemp('models') / 'inertial.pt', VIFT(VIFTConfig.inertial())))


def _run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([console_script(args[0]), *args[1:]], capture_output=True, text=True, timeout=timeout)


def test_lockstep_of_a_faster_camera_follows_the_images_the_node_takes(gray51_root, ros_domain, tmp_path) -> None:
    """A 20 Hz camera (the real frames of 06 at half their interval): the node thins it to its trained 0.1 s and says
    which images it skips (~/skipped_images), so vift_replay --lockstep waits only for the odometry that comes."""
    root = kitti_copy(gray51_root, tmp_path / 'kitti', '06', 21)
    times = root / 'sequences' / '06' / 'times.txt'
    times.write_text(''.join(f'{float(t) / 2:.6e}\n' for t in times.read_text().split()))
    bag = convert_kitti(root, '06', tmp_path / 'bag20hz', ConversionOptions(camera='image_0')).path
    node = start_process('vift_node', '--ros-args', '-p', 'model_path:=random', '-p', 'device:=cpu',
                         '-p', 'num_threads:=1', '-p', 'image_qos:=reliable',
                         '-p', f'max_imu_wait:={SLOW_MACHINE_IMU_WAIT}', log=tmp_path / 'node.log')
    try:
        wait_for_log(tmp_path / 'node.log', 'RANDOM WEIGHTS', node)
        started = time.monotonic()
        replay = _run('vift_replay', str(bag), '--lockstep', '--lockstep-timeout', '20', '--quiet',
                      '--summary-json', str(tmp_path / 's.json'), '--wait-for-subscribers', '60', timeout=300)
        took = time.monotonic() - started
        assert replay.returncode == 0, replay.stdout + replay.stderr
    finally:
        assert stop_process(node) == 0, (tmp_path / 'node.log').read_text()
    summary = json.loads((tmp_path / 's.json').read_text())
    assert summary['frames'] == 21 and summary['lockstep_timeouts'] == 0, summary
    assert summary['frames_answered'] + summary['frames_skipped'] == 20 and summary['frames_skipped'] >= 8, summary
    assert took < 120, f'{took:.0f} s: skipped images were waited out'


@pytest.mark.parametrize('depth', [1, 2])
def test_end_to_end_lockstep_matches_offline_streaming(ros, bag06, tmp_path, depth) -> None:
    """Separate processes over DDS; the ROS layer adds no numeric change to StreamingVIO, with one frame in flight
    or two (the node receives the next frame while it infers)."""
    odom = ros.subscribe(Odometry, '/odom')
    # Reliable images: lockstep must not lose a frame to a best-effort subscription still settling at start-up;
    # a long max_imu_wait: nor to a loaded machine stalling the node between an image and its IMU (ros_harness).
    node = start_process('vift_node', '--ros-args', '-p', 'model_path:=random', '-p', 'device:=cpu',
                         '-p', 'num_threads:=1', '-p', 'image_qos:=reliable',
                         '-p', f'max_imu_wait:={SLOW_MACHINE_IMU_WAIT}', log=tmp_path / 'node.log')
    traj = tmp_path / 'traj.txt'
    record = start_process('vift_record', '--topic', '/odom', '--out', str(traj), '--count', str(E2E_FRAMES - 1),
                           '--idle-timeout', '600', log=tmp_path / 'record.log')  # stopped by --count
    try:
        wait_for_log(tmp_path / 'node.log', 'RANDOM WEIGHTS', node)
        deadline = time.monotonic() + DEADLINE_S
        while ros.node.count_subscribers('/odom') < 2:  # the harness and vift_record
            assert time.monotonic() < deadline and record.poll() is None, 'vift_record did not subscribe'
            time.sleep(0.05)
        replay = _run('vift_replay', str(bag06), '--lockstep', '--lockstep-depth', str(depth), '--quiet',
                      '--summary-json', str(tmp_path / 's.json'), '--wait-for-subscribers', '60', timeout=300)
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert record.wait(DEADLINE_S) == 0, (tmp_path / 'record.log').read_text()
    finally:
        stop_process(record)
        assert stop_process(node) == 0, (tmp_path / 'node.log').read_text()
    summary = json.loads((tmp_path / 's.json').read_text())
    assert (summary['frames'], summary['frames_answered'], summary['lockstep_timeouts']) == (E2E_FRAMES, 13, 0)
    assert summary['unmatched_topics'] == []

    bag = read_bag(bag06)
    msgs = odom.wait_for(E2E_FRAMES - 1)
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == bag.image_stamps[1:].tolist()
    for m in msgs:
        assert (m.header.frame_id, m.child_frame_id) == ('odom', 'base_link')
        for cov in (np.asarray(m.pose.covariance), np.asarray(m.twist.covariance)):
            assert np.all(np.isfinite(cov)) and np.all(np.diag(cov.reshape(6, 6)) > 0)

    torch.set_num_threads(1)
    expected = chain_poses(run_streaming(load_model('random'), bag.images, bag.imu, bag.image_stamps / 1e9))
    recorded = read_trajectory(traj)
    assert len(recorded) == E2E_FRAMES  # identity origin + one pose per odometry message
    np.testing.assert_allclose(recorded.poses, expected, atol=1e-5)
    # Odometry itself is the camera trajectory in REP-103 base axes (a pure rotation of the axes here).
    published = np.stack([odometry_to_matrix(m)[1] for m in msgs])
    np.testing.assert_allclose(published, camera_to_base(expected[1:]), atol=1e-5)


def test_lockstep_frame_groups_publish_everything_stamped_up_to_each_frame_before_it() -> None:
    """Lockstep's order, without DDS: every message stamped up to a frame (also one the bag stores after it) goes
    before the frame, a later one after; two frames with one stamp both go; what follows the last frame goes last."""
    from vift_ros.bag.reader import BagMessage

    def msg(topic: str, stamp: int) -> BagMessage:
        return BagMessage(topic, 'x', stamp, b'')
    bag = [msg('/imu', 0), msg('/img', 0), msg('/imu', 5), msg('/imu', 10), msg('/img', 10), msg('/info', 10),
           msg('/img', 10), msg('/imu', 15), msg('/imu', 20)]
    groups = [([(m.topic, m.timestamp_ns) for m in before], frame and frame.timestamp_ns)
              for before, frame in replay.frame_groups(bag, '/img')]
    assert groups == [([('/imu', 0)], 0), ([('/imu', 5), ('/imu', 10), ('/info', 10)], 10), ([], 10),
                      ([('/imu', 15), ('/imu', 20)], None)]
    assert list(replay.frame_groups([], '/img')) == []


def test_lockstep_depth_keeps_that_many_frames_in_flight(ros, bag06_short, tmp_path) -> None:
    """A responder that answers each frame only once the next one has arrived: in lockstep depth 2 every frame but
    the last is answered (the replay publishes the next frame before it waits); in depth 1 none is (it waits first)."""
    image_topic = next(t for t, info in topic_infos(bag06_short).items() if info.msgtype == 'sensor_msgs/msg/Image')
    publisher = ros.node.create_publisher(Odometry, '/odom', 100)
    stamps: list[int] = []

    def answer_the_previous(image: Image) -> None:
        stamps.append(stamp_to_ns(image.header.stamp))
        if len(stamps) >= 3:  # the first frame has no odometry; the k-th is answered when frame k + 1 arrives
            publisher.publish(odometry_message(stamps[-2], 'odom', 'base_link', np.eye(4), np.zeros(6),
                                               np.eye(6), np.eye(6)))
    ros.node.create_subscription(Image, image_topic, answer_the_previous, 100)
    frames = len(read_bag(bag06_short, load_images=False).image_stamps)
    for depth, timeout, answered in ((2, 10.0, frames - 2), (1, 1.0, 0)):
        stamps.clear()
        out = tmp_path / f'depth{depth}.json'
        done = _run('vift_replay', str(bag06_short), '--lockstep', '--lockstep-depth', str(depth), '--lockstep-timeout',
                    str(timeout), '--quiet', '--wait-topics', image_topic, '--wait-for-subscribers', str(DEADLINE_S),
                    '--summary-json', str(out), timeout=300)
        summary = json.loads(out.read_text())
        assert done.returncode == 1, done.stdout + done.stderr  # the last frame is never answered
        assert (summary['frames'], summary['frames_answered']) == (frames, answered), summary
        assert summary['lockstep_timeouts'] == frames - 1 - answered
    assert 'must be at least 1' in _run('vift_replay', str(bag06_short), '--lockstep', '--lockstep-depth', '0').stderr


def test_ctrl_c_while_lockstep_waits_for_odometry_ends_the_replay(bag06_short, ros_domain, tmp_path) -> None:
    """No node answers: the replay waits on its odometry subscriptions; SIGINT ends it at once with status 130
    (not after the lockstep timeout)."""
    log = tmp_path / 'replay.log'
    proc = start_process('vift_replay', str(bag06_short), '--lockstep', '--lockstep-timeout', '120',
                         '--wait-for-subscribers', '0', log=log)
    try:
        wait_for_log(log, 'no subscriber matched', proc)  # past the set-up: the second frame is waited for next
        time.sleep(2.0)
        started = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 130, log.read_text()
    assert time.monotonic() - started < 10


def test_rate_replay_with_clock_drives_a_sim_time_inertial_node(ros, bag06_short, inertial_ckpt) -> None:
    ros.start_vift(model_path=inertial_ckpt, device='cpu', use_sim_time=True, diagnostics_period=0.1)
    odom = ros.subscribe(Odometry, '/odom')
    diag = ros.subscribe(DiagnosticArray, '/diagnostics')
    clock = ros.subscribe(Clock, '/clock')
    bag = read_bag(bag06_short, load_images=False)
    started = time.monotonic()
    replay = _run('vift_replay', str(bag06_short), '--rate', '2', '--clock', '--quiet', '--wait-topics', '/imu/data',
                  '--wait-for-subscribers', str(DEADLINE_S))
    wall = time.monotonic() - started
    assert replay.returncode == 0, replay.stderr
    assert wall >= (bag.imu_stamps[-1] - bag.imu_stamps[0]) / 1e9 / 2 * 0.9
    msgs = odom.wait_for(len(bag.image_stamps) - 1)
    assert [stamp_to_ns(m.header.stamp) for m in msgs] == bag.image_stamps[1:].tolist()  # IMU step = frame stamp
    # The replay has exited, but its last messages may still be on their way to the harness: wait for them.
    clock.wait_until(lambda c: stamp_to_ns(c.clock) == bag.imu_stamps[-1], what='the last /clock of the bag')
    clock_ns = [stamp_to_ns(c.clock) for c in clock.messages]
    assert clock_ns == sorted(clock_ns) and clock_ns[0] >= bag.imu_stamps[0] and clock_ns[-1] == bag.imu_stamps[-1]
    diag.wait_until(lambda a: bag.imu_stamps[0] <= stamp_to_ns(a.header.stamp) <= bag.imu_stamps[-1],
                    what='diagnostics on sim time')


def test_replay_topic_and_time_selection(ros, bag06_short) -> None:
    imu = ros.subscribe(Imu, '/imu/data', 1000)
    bag = read_bag(bag06_short, load_images=False)
    start, duration = 0.2, 0.25
    replay = _run('vift_replay', str(bag06_short), '--topics', '/imu/data', '--start', str(start), '--duration',
                  str(duration), '--rate', '5', '--quiet', '--wait-topics', '/imu/data',
                  '--wait-for-subscribers', str(DEADLINE_S))
    assert replay.returncode == 0, replay.stderr
    first = min(m.timestamp_ns for m in iter_messages(bag06_short))
    lo, hi = first + start * 1e9, first + (start + duration) * 1e9
    expected = [s for s in bag.imu_stamps.tolist() if lo <= s <= hi]
    assert len(expected) == 24  # 100 Hz, both ends included
    assert '/imu/data: 24' in replay.stdout  # the only publisher, now exited, sent 24: no more can come
    imu.wait_for(len(expected), what='IMU messages')
    assert [stamp_to_ns(m.header.stamp) for m in imu.messages] == expected


def test_replay_qos_header_stamps_and_errors(bag06_short, tmp_path, ros_domain) -> None:
    infos = topic_infos(bag06_short)
    tf_qos = qos_from_bag(infos['/tf_static'].offered_qos, infos['/tf_static'].msgtype)
    assert tf_qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and tf_qos.reliability == ReliabilityPolicy.RELIABLE
    for msg in iter_messages(bag06_short, ['/camera/image_raw', '/imu/data', '/ground_truth/odom']):
        header = msg.decode().header
        assert header_stamp_ns(msg.rawdata) == header.stamp.sec * 10**9 + header.stamp.nanosec
    missing = _run('vift_replay', str(tmp_path / 'nope'))
    assert missing.returncode == 2 and 'bag not found' in missing.stderr
    unknown = _run('vift_replay', str(bag06_short), '--topics', '/nope')
    assert unknown.returncode == 2 and 'no topic /nope' in unknown.stderr
    # Lockstep with no node: every frame after the first times out, reported and exit code 1.
    alone = _run('vift_replay', str(bag06_short), '--lockstep', '--lockstep-timeout', '0.2',
                 '--wait-for-subscribers', '0.2', '--quiet', '--summary-json', str(tmp_path / 's.json'))
    assert alone.returncode == 1
    summary = json.loads((tmp_path / 's.json').read_text())
    assert (summary['frames'], summary['lockstep_timeouts']) == (6, 5)
    assert '/odom (no publisher)' in summary['unmatched_topics']


def _odometry(stamp_ns: int, pose_camera: np.ndarray) -> Odometry:
    return odometry_message(stamp_ns, 'odom', 'base_link', camera_to_base(pose_camera[None])[0], np.zeros(6),
                            np.eye(6), np.eye(6))


def test_record_kitti_camera_and_tum_base(ros, tmp_path) -> None:
    rng = np.random.default_rng(0)
    camera_poses = chain_poses(rng.normal(scale=[0.02, 0.05, 0.02, 0.1, 0.05, 1.0], size=(4, 6)))[1:]
    stamps = [1_317_384_000_104_498_900 + k * 103_000_000 for k in range(4)]
    kitti, tum, partial = tmp_path / 'cam.txt', tmp_path / 'base.tum', tmp_path / 'partial.txt'
    idle = ('--idle-timeout', '600')  # a bound for a failed test only: each recorder is stopped by count or Ctrl-C
    procs = [
        start_process('vift_record', '--out', str(kitti), '--count', '4', *idle, log=tmp_path / 'r1.log'),
        start_process('vift_record', '--out', str(tum), '--format', 'tum', '--frame', 'base', '--count', '4', *idle,
                      log=tmp_path / 'r2.log'),
        start_process('vift_record', '--out', str(partial), *idle, log=tmp_path / 'r3.log'),
    ]
    try:
        pub = ros.node.create_publisher(Odometry, '/odom', 10)
        deadline = time.monotonic() + DEADLINE_S
        while pub.get_subscription_count() < 3:
            assert time.monotonic() < deadline, 'recorders did not subscribe'
            time.sleep(0.05)
        for k, proc in enumerate(procs, start=1):  # both ends matched: each recorder has seen the publisher too
            wait_for_log(tmp_path / f'r{k}.log', 'matched a publisher', proc)
        for stamp, pose in zip(stamps[:2], camera_poses[:2]):
            pub.publish(_odometry(stamp, pose))
        wait_for_log(tmp_path / 'r3.log', 'message 2 on /odom', procs[2])
        assert stop_process(procs[2]) == 0  # Ctrl-C: what was received is written
        for stamp, pose in zip(stamps[2:], camera_poses[2:]):
            pub.publish(_odometry(stamp, pose))
        assert procs[0].wait(DEADLINE_S) == 0 and procs[1].wait(DEADLINE_S) == 0
    finally:
        for proc in procs:
            stop_process(proc)
    got = read_trajectory(kitti)
    np.testing.assert_allclose(got.poses, np.concatenate([np.eye(4)[None], camera_poses]), atol=1e-8)
    got = read_trajectory(tum)
    np.testing.assert_allclose(got.stamps, np.array(stamps) / 1e9, atol=1e-6)
    np.testing.assert_allclose(got.poses, camera_to_base(camera_poses), atol=1e-8)
    assert len(read_trajectory(partial)) == 3
    assert 'stopped: 4 messages' in (tmp_path / 'r1.log').read_text()


def test_record_idle_timeout_without_messages_writes_nothing(ros_domain, tmp_path) -> None:
    out = tmp_path / 'none.txt'
    result = _run('vift_record', '--out', str(out), '--idle-timeout', '0.5', timeout=60)
    assert result.returncode == 1 and 'nothing written' in result.stderr and not out.exists()
    bad = _run('vift_record', '--out', str(out), '--extrinsic', '0', '0', '0', '0', '0', '0', '0', timeout=60)
    assert bad.returncode == 2 and 'non-zero quaternion' in bad.stderr


def test_options_that_would_be_ignored_are_refused(bag06_short, tmp_path, ros_domain, capsys) -> None:
    bag = str(bag06_short)
    for argv, message in (
            ([bag, '--odom-topic', '/odom2', '--lockstep-timeout', '5'],
             '--odom-topic, --lockstep-timeout apply to --lockstep only'),
            ([bag, '--rate', '2', '--lockstep-topic', '/camera/image_raw'],
             '--lockstep-topic applies to --lockstep only'),
            ([bag, '--wait-topics', '/imu/data', '--wait-for-subscribers', '0'],
             '--wait-topics needs a positive --wait-for-subscribers'),
            (['--out', str(tmp_path / 'b.txt'), '--frame', 'base', '--extrinsic', '0', '0', '1', '0', '0', '0', '1'],
             '--extrinsic applies to --frame camera only'),
            (['--out', str(tmp_path / 't.tum'), '--format', 'tum', '--no-origin'],
             '--no-origin applies to --format kitti only')):
        main = record.main if argv[0] == '--out' else replay.main
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err, argv
    unplayed = _run('vift_replay', bag, '--topics', '/imu/data', '--wait-topics', '/camera/image_raw', '/imu/data')
    assert unplayed.returncode == 2
    assert ('--wait-topics /camera/image_raw: not played, so never waited for (played: /imu/data)'
            in unplayed.stderr)
    assert not list(tmp_path.iterdir())
