"""vift_bench: FLOP counts, model resolution and skips, the report, and one tiny quick run that writes every key of
the JSON layout (random lite model, a few real frames, the node over DDS)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vift_ros.bench import timing as engines
from vift_ros.bench.cli import main
from vift_ros.bench.node import final_counts
from vift_ros.bench.report import format_report
from vift_ros.bench.suite import BenchOptions
from vift_ros.model import VIFTConfig
from vift_ros.model.vift import encoder_flops

ENTRY_KEYS = {'encoder_ms', 'push_ms', 'engine_fps', 'node_fps', 'node_latency_ms', 'node_rss_mb', 'flops_per_frame',
              'encoder_vs_peak', 'node_vs_engine'}
MACHINE_KEYS = {'cpu', 'flags', 'threads', 'torch', 'gemm_gflops'}


def test_flops_per_frame_counts_the_encoder_and_one_pose_pass() -> None:
    paper = VIFTConfig.paper()
    assert round(encoder_flops(paper) / 1e9, 2) == 15.53  # the paper's 15.53 GFLOP per pair
    pose = engines.pose_flops(paper, 11)
    assert 0.2e9 < pose < 0.3e9  # 4 layers of 768-d attention over 11 latents
    flops = engines.config_flops(paper)
    assert flops['flops_per_frame'] == encoder_flops(paper) + pose and 'window of 11' in flops['flops_counted']
    assert engines.pose_flops(VIFTConfig.paper(pose_net='mlp'), 11) < 1e8
    assert engines.config_flops(VIFTConfig.lite())['encoder_flops'] < encoder_flops(paper) / 100


def test_the_encoder_forms_tried_mark_the_engines_own_and_stay_close_to_fp32() -> None:
    import torch

    from vift_ros.bench.variants import FP32_EAGER, PREPACKED, adopted, measure_variants
    from vift_ros.engines.onednn import prepack_supported
    from vift_ros.model import VIFT

    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval()
    results = measure_variants(model, torch.rand(1, 6, 64, 208) - 0.5, rounds=1)
    assert not [name for name, r in results.items() if 'error' in r]
    assert {name for name, r in results.items() if r['adopted']} == set(adopted().values())
    assert results[FP32_EAGER]['max_rel_diff'] == 0 and results[FP32_EAGER]['speedup'] == 1
    packed = [name for name in results if name.endswith(PREPACKED)]
    assert len(packed) == (1 + prepack_supported(torch.bfloat16, torch.device('cpu')))  # fp32 runs everywhere
    for name, r in results.items():
        assert r['max_rel_diff'] < (1e-5 if name.startswith('fp32') else 2e-2), name


def test_the_pose_transformer_forms_tried_mark_the_engines_own_and_stay_close_to_fp32() -> None:
    import torch

    from vift_ros.bench.report import variants_table
    from vift_ros.bench.variants import POSE_EAGER, POSE_PREPACKED, measure_pose_variants
    from vift_ros.engines.onednn import prepack_supported
    from vift_ros.engines.vift import StreamingVIO
    from vift_ros.model import VIFT

    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval()
    results = measure_pose_variants(model, torch.randn(11, model.latent_dim), rounds=2)
    assert not [name for name, r in results.items() if 'error' in r]
    cpu = torch.device('cpu')
    assert list(results) == [POSE_EAGER, f'fp32 {POSE_PREPACKED}',
                             *[f'bf16 weights {POSE_PREPACKED}'] * prepack_supported(torch.bfloat16, cpu)]
    adopted = [name for name, r in results.items() if r['adopted']]
    assert adopted == [f'fp32 {POSE_PREPACKED}'] and StreamingVIO(model)._pose_net is not None  # what the engine runs
    assert results[POSE_EAGER]['max_rel_diff'] == 0 and results[POSE_EAGER]['speedup'] == 1
    assert results[adopted[0]]['max_rel_diff'] < 1e-5
    table = variants_table({'model': 'lite', 'rounds': 2, 'results': results}, 'Pose transformer forms',
                           'random latents', 'newest pose')
    assert len(table) == 4 + len(results) and 'newest pose' in table[0]
    marked = [row for row in table if row.endswith('| yes |')]
    assert len(marked) == 1 and marked[0].startswith(f'| {adopted[0]} |')


def test_missing_packaged_model_is_skipped_with_a_message(monkeypatch, tmp_path) -> None:
    import vift_ros.checkpoints

    monkeypatch.setattr(vift_ros.checkpoints, 'default_model_path', lambda name='default': tmp_path / f'{name}.pt')
    with pytest.raises(engines.SkipModel, match=r'no file .*vio-rendered\.pt'):
        engines.load_bench_model('vio-rendered', tmp_path)
    with pytest.raises(engines.SkipModel, match='no checkpoint file'):
        engines.load_bench_model(str(tmp_path / 'nothing.pt'), tmp_path)


def test_precision_skips_of_the_filter_and_of_models_without_images(tmp_path) -> None:
    import torch

    cpu = torch.device('cpu')
    default = engines.load_bench_model('default', tmp_path)
    assert default.is_filter and default.precision('fp32', cpu).name == 'fp64'
    assert 'float64' in default.skip_reason('bf16', {}, cpu) and default.skip_reason('fp32', {}, cpu) is None
    inertial = engines.load_bench_model('vift-inertial', tmp_path)
    measured = {'fp32': inertial.precision('fp32', cpu)}
    assert 'the same engine as fp32' in inertial.skip_reason('bf16', measured, cpu)
    lite = engines.load_bench_model('random-lite', tmp_path)
    assert Path(lite.node_model_path).is_file() and lite.visual
    assert lite.skip_reason('bf16', measured, cpu) is None


def test_final_counts_are_read_from_the_node_log(tmp_path) -> None:
    log = tmp_path / 'node.log'
    log.write_text('[INFO] [1.0] [vift_node]: ready\n[INFO] [2.0] [vift_node]: final counts: '
                   '{"published": 9, "resets": {"queue overflow": 2}}\n')
    assert final_counts(log) == {'published': 9, 'resets': {'queue overflow': 2}}
    log.write_text('nothing\n')
    assert final_counts(log) is None


def test_quick_json_has_every_key(tmp_path, monkeypatch, capsys) -> None:
    """``vift_bench --quick --json`` on a tiny configuration: every key of the issue's layout, measured."""
    import vift_ros.checkpoints

    monkeypatch.setattr(vift_ros.checkpoints, 'default_model_path', lambda name='default': tmp_path / f'{name}.pt')
    out = tmp_path / 'bench.json'
    code = main(['--quick', '--models', 'random-lite', 'vio-rendered', '--precision', 'fp32', 'bf16', '--frames',
                 '4', '--warmup-frames', '3', '--encoder-repeats', '2', '--gemm-size', '256', '--json', str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    doc = json.loads(out.read_text())
    assert MACHINE_KEYS <= set(doc['machine'])
    assert set(doc['machine']['flags']) == {'avx2', 'avx512f', 'avx512_bf16', 'amx_bf16'}
    assert doc['machine']['gemm_gflops']['fp32'] > 0 and 'bf16' in doc['machine']['gemm_gflops']
    assert doc['machine']['gemm_gflops']['int8'] > 0  # OpenVINO's int8 matrix product
    peaks = doc['machine']['gemm_gflops']
    assert peaks['fp32'] == max(doc['machine'][f'gemm_gflops_{when}']['fp32'] for when in ('start', 'end'))
    assert doc['machine']['auto_precision']['reason']
    assert 'no file' in doc['models']['vio-rendered']['skipped']
    for precision in ('fp32', 'bf16'):
        entry = doc['models']['random-lite'][precision]
        assert ENTRY_KEYS <= set(entry), ENTRY_KEYS - set(entry)
        assert set(entry['encoder_ms']) == set(entry['push_ms']) == {'median', 'p95'}
        assert set(entry['node_latency_ms']) == {'p50', 'p95', 'max'}
        assert set(entry['node_rss_mb']) == {'after_warmup', 'after_run'}
        for key in ('engine_fps', 'node_fps', 'flops_per_frame', 'node_vs_engine'):
            assert entry[key] > 0, key
        assert entry['node_latency_ms']['p50'] > 0 and entry['node_rss_mb']['after_run'] > 0
        assert 0 < entry['node_push_ms'] < entry['node_receipt_to_publish_ms']  # from the node's final counts
        rounds = len(entry['node_fps_rounds'])  # node and engine interleaved: node_vs_engine their median
        assert rounds == 3 and len(entry['node_vs_engine_rounds']) == 3 and len(entry['push_ms_rounds']) == 3
        assert entry['node_vs_engine'] == pytest.approx(float(np.median(entry['node_vs_engine_rounds'])))
        assert entry['node_frames'] == 4 * rounds
        assert entry['node_answered'] + entry['node_timeouts'] == 3 * rounds  # DDS may lose one
        medians = [entry['push_ms_before_node']['median'], *(r['median'] for r in entry['push_ms_rounds'])]
        assert min(medians) <= entry['push_ms']['median'] <= max(medians)  # pooled
        assert entry['engine_frames'] == 3 * (1 + rounds) and 'push_samples_s' not in entry  # 3 pushes a run
        assert entry['precision'] in entry['node_precision']
        if doc['machine']['gemm_gflops'].get(entry['precision']):
            assert entry['encoder_vs_peak'] > 0
    assert 'precision_table' not in doc  # only the paper-size network's times make auto's table
    assert out.with_suffix('.md').read_text() == format_report(doc)
    assert '| random-lite | bf16 |' in printed and 'vio-rendered: no file' in printed


def test_bench_library_imports_no_rclpy() -> None:
    """The benchmark library is part of the ROS-free core: the node runs in child processes."""
    import subprocess
    import sys

    code = ('import sys, vift_ros.bench.cli, vift_ros.bench.node, vift_ros.engines.precision\n'
            'print(sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "rosidl_runtime_py")))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == '[]', out.stdout


def test_soak_answers_every_frame_of_a_real_imu_stream_without_restart(tmp_path, repo_root) -> None:
    """tools/soak.py on 150 frames of KITTI 05's real IMU: the node answers every frame after the first, restarts
    nothing, and the result names the RSS it sampled."""
    import importlib.util
    spec = importlib.util.spec_from_file_location('soak', repo_root / 'tools' / 'soak.py')
    soak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(soak)
    out = tmp_path / 'soak.json'
    assert soak.main(['--frames', '0:150', '--work', str(tmp_path / 'work'), '--json', str(out)]) == 0
    doc = json.loads(out.read_text())
    assert (doc['frames'], doc['answered'], doc['timeouts'], doc['window_restarts']) == (150, 149, 0, 0)
    assert doc['node_counts']['published'] == 149 and doc['rss_end_mb'] > 0 and doc['rss_mb']
    assert doc['stream'] == 'kitti 05, frames 0-149, IMU (no images)'


def test_results_name_paths_relative_to_the_repository_or_the_home_folder() -> None:
    from vift_ros.bench.suite import REPO, _shown

    assert _shown(REPO / 'docs' / 'results' / 'x.json') == 'docs/results/x.json'
    cache = Path.home() / '.cache' / 'vift_ros' / 'precision_table.json'
    assert _shown(cache) == '~/.cache/vift_ros/precision_table.json'


def test_resolved_options_keep_what_was_asked() -> None:
    """``--no-precision-table`` and the other plain options survive the quick / full defaults."""
    asked = BenchOptions(precision_table=False, lockstep_depth=2, node=False, threads=1, quick=True)
    resolved = asked.resolved()
    assert (resolved.precision_table, resolved.lockstep_depth, resolved.node, resolved.threads) == (False, 2, False, 1)
    assert resolved.frames == 21 and BenchOptions().resolved().precision_table is True
