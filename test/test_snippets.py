"""vift_eval --real-snippets: the real KITTI frames laid out as a colour camera sees them, every model streamed from
frame 0 and scored against the ground truth, with the filter's update counts."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vift_ros.data import KittiSequence, read_calib
from vift_ros.eval.cli import main as eval_main
from vift_ros.eval.snippets import SNIPPETS, build_snippet, constant_motion_intervals, format_report, real_snippets


def test_a_grey_snippet_is_a_three_channel_camera_with_p2_from_p0(repo_root, tmp_path) -> None:
    grey = next(s for s in SNIPPETS if s.sequence == '06')
    root = build_snippet(repo_root / 'data', grey, tmp_path)
    seq = KittiSequence(root, '06', camera='image_2')
    assert seq.num_frames == 51 and seq.imu.shape == (501, 6) and seq.encoding == 'rgb8'
    image = seq.load_image(7)
    assert image.shape[2] == 3 and np.array_equal(image[..., 0], image[..., 2])
    source = read_calib(repo_root / 'data' / 'kitti_gray51' / 'sequences' / '06' / 'calib.txt')
    np.testing.assert_allclose(seq.projection, source['P0'], rtol=1e-12)


def test_the_report_scores_every_snippet_and_counts_the_filter_updates(repo_root, tmp_path) -> None:
    report = real_snippets(repo_root / 'data', tmp_path, ['inertial', 'vio-rendered'], progress=False)
    assert list(report['snippets']) == ['06 grey', '01 grey', '00 colour', '08 colour']
    for entry in report['snippets'].values():
        inertial, network = entry['models']['inertial'], entry['models']['vio-rendered']
        assert inertial['frames'] == entry['frames'] and inertial['ate_m'] >= 0 and inertial['nees'] > 0
        counts = inertial['update_counts']['nonholonomic']
        assert counts['accepted'] + counts['rejected'] == 5 * (entry['frames'] - 1)  # every 2nd of 10 IMU periods
        assert network['nees'] is None and network['update_counts'] == {}
    # the inertial filter on 06 (straight, at 12 m/s from frame 0): its initial speed is a guess, its path short
    assert report['snippets']['06 grey']['models']['inertial']['length_ratio'] == pytest.approx(0.76, abs=0.02)
    # KITTI's ground truth turns at one rate over the first 13 intervals of 00 (all 9 of the snippet) and 11 of 06,
    # and travels 13-18 degrees above the camera's axis at the start of 08
    assert [entry['constant_gt_intervals'] for entry in report['snippets'].values()] == [11, 1, 9, 1]
    assert [round(entry['gt_travel_above_axis_deg']) for entry in report['snippets'].values()] == [1, 1, 2, 17]
    table = format_report(report)
    assert '- 00 colour: the ground truth turns at one constant rate over the first 9 of its 9 intervals.' in table
    assert "- 08 colour: the ground truth travels up to 17.4° above the camera's optical axis." in table
    assert '- 01 grey' not in table


def test_the_report_says_how_far_the_fused_vios_speed_cues_read_from_the_truth(repo_root, tmp_path) -> None:
    """For the fused VIO, per snippet, the network's and the road plane's median relative speed error against the
    ground truth (the frames each measured); a VIFT network has none. On 06 both read within 10 %."""
    report = real_snippets(repo_root / 'data', tmp_path, ['vio-ekf-rendered'], progress=False)
    for entry in report['snippets'].values():
        cues = entry['models']['vio-ekf-rendered']['cue_speed_error']
        assert set(cues) == {'visual_speed', 'road_plane'}
        assert cues['visual_speed']['frames'] == entry['frames'] - 1
        assert 0 < cues['road_plane']['frames'] < entry['frames']
    on_06 = report['snippets']['06 grey']['models']['vio-ekf-rendered']['cue_speed_error']
    assert all(abs(cue['median_relative_error']) < 0.1 for cue in on_06.values())
    assert '- 06 grey, vio-ekf-rendered: median speed error against the ground truth\'s: the network' in \
        format_report(report)


def test_constant_motion_is_told_from_a_motion_that_changes() -> None:
    """Five intervals turning 0.1 degree each about z: all constant; the fourth turning 0.13: three."""
    angles = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    poses = np.repeat(np.eye(4)[None], 6, axis=0)
    poses[:, :3, :3] = Rotation.from_euler('z', angles[:, None], degrees=True).as_matrix()
    assert constant_motion_intervals(poses) == 5
    angles[4:] += 0.03
    poses[:, :3, :3] = Rotation.from_euler('z', angles[:, None], degrees=True).as_matrix()
    assert constant_motion_intervals(poses) == 3


def test_cli_writes_the_report_and_refuses_other_modes_options(repo_root, tmp_path, capsys) -> None:
    out = tmp_path / 'report.json'
    assert eval_main(['--real-snippets', '--models', 'inertial', '--out', str(tmp_path / 'eval'),
                      '--json', str(out)]) == 0
    assert 'nonholonomic' in capsys.readouterr().out
    assert json.loads(out.read_text())['models'] == ['inertial']
    with pytest.raises(SystemExit):
        eval_main(['--real-snippets', '--sequences', '05'])
    with pytest.raises(SystemExit):
        eval_main(['--gt', 'a.txt', '--est', 'b.txt', '--models', 'inertial'])
