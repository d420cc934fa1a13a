"""vift_eval end to end on real KITTI ground truth: KITTI and TUM estimates, JSON, plot, errors, console script."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vift_ros.checkpoints import save_checkpoint
from vift_ros.data.trajectory import read_times, read_trajectory, write_kitti, write_tum
from vift_ros.eval.cli import build_parser, evaluate_files, format_table, main
from vift_ros.eval.metrics import METRIC_KEYS, evaluate
from vift_ros.geometry import chain_poses, matrix_to_pose6, relative_poses
from vift_ros.model import VIFT, VIFTConfig

SEQ = '07'


@pytest.fixture(scope='module')
def sequence(kitti_root):
    gt_path = kitti_root / 'poses' / f'{SEQ}.txt'
    times_path = kitti_root / 'sequences' / SEQ / 'times.txt'
    gt = read_trajectory(gt_path).poses
    rel = matrix_to_pose6(relative_poses(gt))
    rng = np.random.default_rng(7)
    rel[:, :3] += rng.normal(0.0, 3e-4, rel[:, :3].shape)
    rel[:, 3:] *= 1.02
    return gt_path, times_path, gt, chain_poses(rel)


def test_kitti_estimate_json_table_and_plot(tmp_path, sequence, capsys):
    gt_path, times_path, gt, est = sequence
    write_kitti(tmp_path / 'est.txt', est)
    json_path, png_path = tmp_path / 'out' / 'm.json', tmp_path / 'out' / 'p.png'
    rc = main(['--gt', str(gt_path), '--est', str(tmp_path / 'est.txt'), '--gt-times', str(times_path),
               '--json', str(json_path), '--plot', str(png_path)])
    assert rc == 0
    doc = json.loads(json_path.read_text())
    expected = evaluate(gt, read_trajectory(tmp_path / 'est.txt').poses)
    for key in METRIC_KEYS:
        assert doc[key] == pytest.approx(expected[key], rel=1e-12), key
    assert doc['units'] == {'t_rel': '%', 'r_rel': 'deg/100m', 't_rmse': 'm', 'r_rmse': 'deg', 'ate': 'm',
                            'rpe_t': 'm', 'rpe_r': 'deg'}
    assert doc['info']['matched_poses'] == len(gt) and doc['info']['segments'] > 0
    assert doc['t_rel'] > 1.0  # 2 % too fast
    out = capsys.readouterr().out.splitlines()
    header, row = out[1], out[2]
    assert header.split()[0] == 't_rel' and row.split()[0] == 'est.txt'
    assert len(header) == len(row)  # columns aligned
    assert f'{expected["t_rel"]:.4f}' in row.split()
    assert png_path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png_path.stat().st_size > 20_000


def test_tum_estimate_with_time_offset_matches_kitti(tmp_path, sequence):
    gt_path, times_path, gt, est = sequence
    start = 1_600_000_000.0
    stamps = read_times(times_path) + start
    keep = np.arange(1, len(gt))  # a node publishes one pose per image after the first
    write_tum(tmp_path / 'est.tum', stamps[keep], est[keep])
    result = evaluate_files(gt_path, tmp_path / 'est.tum', gt_times=times_path, gt_time_offset=start)
    assert result.evaluation.num_frames == len(gt) - 1
    reference = evaluate(gt, est[keep], est_frames=keep)
    for key in METRIC_KEYS:
        assert result.evaluation.metrics()[key] == pytest.approx(reference[key], rel=1e-6, abs=1e-9), key


def test_thirteen_column_estimate_with_missing_frames(tmp_path, sequence):
    gt_path, _, gt, est = sequence
    keep = np.setdiff1d(np.arange(len(gt)), [100, 101, 102, 500])
    write_kitti(tmp_path / 'est13.txt', est[keep], frames=keep)
    result = evaluate_files(gt_path, tmp_path / 'est13.txt', align='7dof')
    assert result.evaluation.num_frames == len(keep)
    assert result.evaluation.num_pairs == len(gt) - 1 - 6
    assert result.evaluation.metrics() == pytest.approx(evaluate(gt, est[keep], '7dof', est_frames=keep))


def test_input_errors_exit_1_and_write_nothing(tmp_path, sequence, capsys):
    gt_path = sequence[0]
    json_path = tmp_path / 'm.json'
    assert main(['--gt', str(gt_path), '--est', str(tmp_path / 'missing.txt'), '--json', str(json_path)]) == 1
    assert 'missing.txt: no such file' in capsys.readouterr().err
    bad = tmp_path / 'bad.txt'
    bad.write_text('1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n')
    assert main(['--gt', str(gt_path), '--est', str(bad), '--json', str(json_path)]) == 1
    assert 'bad.txt:2: expected 12 values' in capsys.readouterr().err
    write_tum(tmp_path / 'e.tum', np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)))
    assert main(['--gt', str(gt_path), '--est', str(tmp_path / 'e.tum')]) == 1
    assert '--gt-times' in capsys.readouterr().err
    assert not json_path.exists()
    with pytest.raises(SystemExit) as exc:
        main(['--gt', str(gt_path), '--est', str(bad), '--align', 'scale'])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        main(['--gt', str(gt_path)])
    assert '--gt and --est are required' in capsys.readouterr().err


def test_parser_serves_file_and_checkpoint_modes():
    args = build_parser().parse_args(['--checkpoint', 'c.pt', '--align', '7dof'])
    assert args.checkpoint == 'c.pt' and args.gt is None and args.align == '7dof'
    table = format_table({'05': dict.fromkeys(METRIC_KEYS, 1.5), '10': {'t_rel': float('nan')}})
    lines = table.splitlines()
    assert len(lines) == 3 and 'n/a' in lines[2] and lines[1].split()[1] == '1.5000'


def test_console_script_help(repo_root):
    script = Path(sys.executable).parent / 'vift_eval'
    proc = subprocess.run([str(script), '--help'], capture_output=True, text=True, timeout=120, cwd=repo_root)
    assert proc.returncode == 0, proc.stderr
    for option in ('--gt', '--est', '--align', '--json', '--plot', '--gt-times', '7dof'):
        assert option in proc.stdout


def test_checkpoint_mode_writes_the_metrics_json_and_refuses_file_options(tmp_path, kitti_root, capsys):
    torch.manual_seed(4)
    small = VIFTConfig.inertial(window=6, embed_dim=16, num_layers=1, nhead=2, dim_feedforward=32, inertial_dim=16)
    checkpoint = save_checkpoint(tmp_path / 'small.pt', VIFT(small))
    base = ['--checkpoint', str(checkpoint), '--kitti-root', str(kitti_root), '--sequences', '04',
            '--out', str(tmp_path / 'out'), '--no-baselines']
    for extra, flags in ((['--align', '7dof'], '--align'), (['--plot', 'p.png', '--title', 'T'], '--plot, --title'),
                         (['--gt', 'g.txt', '--max-dt', '0.02'], '--gt, --max-dt')):
        with pytest.raises(SystemExit) as exit_info:
            main([*base, *extra])
        assert exit_info.value.code == 2
        verb = 'apply' if ',' in flags else 'applies'
        assert f'{flags} {verb} to --gt/--est only; checkpoint mode' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()
    json_path = tmp_path / 'json' / 'metrics_04.json'
    assert main([*base, '--json', str(json_path)]) == 0
    assert f'--json: {json_path}' in capsys.readouterr().out
    document = json.loads(json_path.read_text())
    assert document == json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert list(document['sequences']) == ['04'] and document['sequences']['04']['t_rel'] is not None


def test_file_mode_refuses_options_it_would_ignore(tmp_path, sequence, capsys):
    gt_path, times_path, gt, est = sequence
    write_kitti(tmp_path / 'est.txt', est)
    base = ['--gt', str(gt_path), '--est', str(tmp_path / 'est.txt'), '--json', str(tmp_path / 'm.json')]
    for extra, flags in ((['--sequences', '05'], '--sequences'), (['--no-baselines'], '--no-baselines'),
                         (['--out', 'o', '--device', 'cuda'], '--out, --device')):
        with pytest.raises(SystemExit) as exit_info:
            main([*base, *extra])
        assert exit_info.value.code == 2
        verb = 'apply' if ',' in flags else 'applies'
        assert f'{flags} {verb} to checkpoint mode only' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, '--title', 'no plot'])
    assert '--title applies to --plot only' in capsys.readouterr().err
    for extra, flags in ((['--max-dt', '0.02'], '--max-dt'), (['--gt-time-offset', '5'], '--gt-time-offset'),
                         (['--gt-times', str(times_path)], '--gt-times')):
        assert main([*base, *extra]) == 1
        err = capsys.readouterr().err
        assert f'{flags} would be ignored: {tmp_path / "est.txt"} has no stamps (KITTI)' in err, err
    assert not (tmp_path / 'm.json').exists()
    assert main([*base, '--gt-times', str(times_path), '--plot', str(tmp_path / 'p.png')]) == 0  # the plot uses them
