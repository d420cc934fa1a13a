"""The fusion table from real vift_eval runs (the packaged filter and the old VIFT inertial model on KITTI 04)."""
from __future__ import annotations

import json

import pytest

from vift_ros.eval.evaluate import evaluate_checkpoint
from vift_ros.eval.fusion import fusion_table, main


@pytest.fixture(scope='module')
def runs(tmp_path_factory, kitti_root):
    out = tmp_path_factory.mktemp('fusion')
    evaluate_checkpoint('default', kitti_root, ['04'], out / 'filter', plots=False, progress=False)
    evaluate_checkpoint('vift-inertial', kitti_root, ['04'], out / 'vift', baselines=False, plots=False,
                        progress=False)
    return out


def test_table_rows_are_the_runs_streaming_metrics_and_the_oracle(runs, capsys):
    assert main([f'filter={runs / "filter"}', f'vift={runs / "vift" / "metrics.json"}']) == 0
    lines = capsys.readouterr().out.splitlines()
    filt = json.loads((runs / 'filter' / 'metrics.json').read_text())
    assert lines[0] == '| model | 04 t_rel (%) | 04 r_rel (°/100 m) |'
    assert lines[2] == f"| filter | {filt['sequences']['04']['t_rel']:.2f} | {filt['sequences']['04']['r_rel']:.2f} |"
    assert lines[3].startswith('| vift | ') and lines[4].startswith('| gyro + GT speed (oracle) | ')
    oracle = filt['baselines']['gyro_oracle_speed']['04']
    assert lines[4].endswith(f"| {oracle['t_rel']:.2f} | {oracle['r_rel']:.2f} |") and len(lines) == 5


def test_bad_arguments_are_named(runs, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(['filter'])
    assert "expected LABEL=DIR, got 'filter'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([f'none={tmp_path}'])
    assert f'no vift_eval metrics at {tmp_path / "metrics.json"}' in capsys.readouterr().err
    with pytest.raises(ValueError, match='no runs'):
        fusion_table({})
