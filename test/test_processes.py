"""vift_ros.processes: machine-wide ROS domain claims and console script lookup."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import pytest

from vift_ros.processes import DOMAINS, FASTDDS_PROFILE, claim_domain, console_script, dds_profile_env, isolated_ros_env

FAST_DDS_PORT_BASE, FAST_DDS_DOMAIN_GAIN, LINUX_EPHEMERAL_PORTS_FROM = 7400, 250, 32768


def test_domains_keep_fast_dds_ports_out_of_the_ephemeral_range() -> None:
    assert 0 not in DOMAINS  # the ROS default, used by other ROS software on the machine
    # The highest domain's block starts below the ephemeral range, with room for its first 50 participants.
    first_port = FAST_DDS_PORT_BASE + FAST_DDS_DOMAIN_GAIN * max(DOMAINS)
    assert first_port + 11 + 2 * 50 < LINUX_EPHEMERAL_PORTS_FROM


def test_claims_are_distinct_until_all_are_taken(tmp_path) -> None:
    claims = [claim_domain(tmp_path) for _ in DOMAINS]
    try:
        assert sorted(c.domain for c in claims) == list(DOMAINS)
        with pytest.raises(RuntimeError, match='no free ROS domain in 1-101: 101 claimed by other runs') as full:
            claim_domain(tmp_path)
        assert f'(lock files in {tmp_path})' in str(full.value)
    finally:
        for claim in claims:
            claim.release()


def test_a_released_domain_can_be_claimed_again(tmp_path) -> None:
    claims = [claim_domain(tmp_path) for _ in DOMAINS]
    try:
        freed = claims.pop(len(claims) // 2)
        with freed:
            pass  # released at the end of the block
        freed.release()  # idempotent
        with claim_domain(tmp_path) as again:
            assert again.domain == freed.domain
        with claim_domain(tmp_path) as after:
            assert after.domain == freed.domain
    finally:
        for claim in claims:
            claim.release()


def test_a_child_process_cannot_claim_a_held_domain(tmp_path) -> None:
    code = ('import json, sys\n'
            'from pathlib import Path\n'
            'from vift_ros.processes import claim_domain\n'
            'claims = []\n'
            'try:\n'
            '    while True:\n'
            '        claims.append(claim_domain(Path(sys.argv[1])))\n'
            'except RuntimeError as err:\n'
            '    print(json.dumps({"domains": [c.domain for c in claims], "error": str(err)}))\n')
    with claim_domain(tmp_path) as held:
        child = subprocess.run([sys.executable, '-c', code, str(tmp_path)], capture_output=True, text=True,
                               timeout=120)
        assert child.returncode == 0, child.stderr
        result = json.loads(child.stdout)
        assert held.domain not in result['domains'] and len(result['domains']) == len(DOMAINS) - 1
        assert 'no free ROS domain' in result['error']
    with claim_domain(tmp_path) as after:  # the child's claims ended with it
        assert after.domain in DOMAINS


def test_console_script_next_to_the_interpreter_then_path_then_ament_prefix(tmp_path, monkeypatch) -> None:
    assert console_script('vift_node') == str(Path(sys.executable).parent / 'vift_node')
    tools = tmp_path / 'bin'
    prefix = tmp_path / 'install' / 'vift_ros'
    for folder, name in ((tools, 'on_path_tool'), (prefix / 'lib' / 'vift_ros', 'installed_tool')):
        folder.mkdir(parents=True)
        (folder / name).write_text('#!/bin/sh\n')
        (folder / name).chmod(0o755)
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'vift_ros'
    marker.parent.mkdir(parents=True)
    marker.touch()
    monkeypatch.setenv('PATH', str(tools))
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert console_script('on_path_tool') == str(tools / 'on_path_tool')
    assert console_script('installed_tool') == str(prefix / 'lib' / 'vift_ros' / 'installed_tool')
    with pytest.raises(FileNotFoundError) as missing:
        console_script('no_such_tool')
    assert str(Path(sys.executable).parent) in str(missing.value) and 'PATH' in str(missing.value)
    assert str(prefix / 'lib' / 'vift_ros') in str(missing.value)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path / 'elsewhere'))
    with pytest.raises(FileNotFoundError, match='no vift_ros on AMENT_PREFIX_PATH'):
        console_script('no_such_tool')


def test_the_fast_dds_profile_holds_camera_images_in_shared_memory() -> None:
    """A KITTI colour image (1241x376 rgb8) must fit a shared-memory segment twice over, else best-effort images go
    out as UDP fragments and are lost whole when one fragment is."""
    root = ElementTree.parse(FASTDDS_PROFILE).getroot()
    ns = {'p': root.tag.partition('}')[0].lstrip('{')}
    segments = [int(e.text) for e in root.iterfind('.//p:transport_descriptor/p:segment_size', ns)]
    assert segments and min(segments) >= 2 * 1241 * 376 * 3
    used = {e.text for e in root.iterfind('.//p:participant/p:rtps/p:userTransports/p:transport_id', ns)}
    declared = {e.text for e in root.iterfind('.//p:transport_descriptor/p:transport_id', ns)}
    assert used == declared and root.find('.//p:participant/p:rtps/p:useBuiltinTransports', ns).text == 'false'


def test_fast_dds_loads_the_profile_without_complaint(ros_domain: int) -> None:
    """Fast DDS ignores a profile it cannot parse with only an error line: a participant started with it must print
    none, and must still talk to itself (shared memory and UDP both set up)."""
    env = dds_profile_env(isolated_ros_env(ros_domain))
    script = ('import rclpy, std_msgs.msg as m\n'
              'rclpy.init(); n = rclpy.create_node("probe"); got = []\n'
              'n.create_subscription(m.String, "t", got.append, 10); p = n.create_publisher(m.String, "t", 10)\n'
              'import time; end = time.monotonic() + 60\n'
              'while not got and time.monotonic() < end:\n'
              '    p.publish(m.String(data="x")); rclpy.spin_once(n, timeout_sec=0.2)\n'
              'print("received", len(got) > 0)\n')
    proc = subprocess.run([sys.executable, '-c', script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert 'received True' in proc.stdout
    assert 'Error' not in proc.stderr and 'XMLPARSER' not in proc.stderr, proc.stderr
