"""Precision (fp32 | bf16 | auto): parsing, the hardware fallback and its reason, the filter's float64, and bf16
engines that agree with fp32 within a stated tolerance on the real frames.

Tolerances (measured on the real frames of 06 on the AMX development machine: latent 4e-3, poses below 1e-5 with
random weights): the bf16 image encoder's visual latent within ``LATENT_RTOL`` of the fp32 one (largest difference
over the largest magnitude), relative poses within ``POSE_ATOL`` (rad, m per frame) of the fp32 engine's.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from vift_ros.checkpoints import load_model, make_engine
from vift_ros.data import KittiSequence
from vift_ros.engines.onednn import PrepackedEncoder, PrepackedPoseTransformer, prepack_supported, prepacked_pose_net
from vift_ros.engines.precision import (
    BF16_CPU_FLAGS,
    ISA_LIMITS,
    PRECISIONS,
    CpuInfo,
    FoldedImageEncoder,
    check_precision,
    cpu_info,
    resolve_precision,
    save_measured,
)
from vift_ros.engines.int8 import Int8Recipe, int8_missing
from vift_ros.engines.vift import StreamingVIO
from vift_ros.model import VIFT, VIFTConfig

LATENT_RTOL = 2e-2
POSE_ATOL = 1e-3

AMX = CpuInfo('Xeon with AMX', frozenset({'avx2', 'avx512f', 'avx512_bf16', 'amx_bf16'}), 'AVX512')
AVX512_BF16 = CpuInfo('Xeon', frozenset({'avx2', 'avx512f', 'avx512_bf16'}), 'AVX512')
AVX2 = CpuInfo('Core with AVX2 only', frozenset({'avx2', 'fma'}), 'AVX2')


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread, as in test_streaming: OpenMP threads fighting for 2 shared cores are many times slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_precision_parsing_and_the_hardware_fallback() -> None:
    assert PRECISIONS == ('fp32', 'bf16', 'int8', 'auto')
    for bad in ('fp16', 'BF16', '', 'float32', 'INT8'):
        with pytest.raises(ValueError, match=r"precision .*: expected one of fp32 \| bf16 \| int8 \| auto"):
            check_precision(bad)
    assert resolve_precision('auto', 'cpu', AMX).name == 'bf16'
    assert 'amx_bf16' in resolve_precision('auto', 'cpu', AMX).reason
    assert resolve_precision('auto', 'cpu', AVX512_BF16).name == 'bf16'
    chosen = resolve_precision('auto', 'cpu', AVX2)  # an AVX2-only CPU: fp32, and why
    assert chosen.name == 'fp32' and chosen.requested == 'auto' and chosen.dtype == torch.float32
    assert all(flag in chosen.reason for flag in BF16_CPU_FLAGS) and 'AVX2' in chosen.reason
    assert 'slower' in chosen.reason
    for cpu in (AMX, AVX2):  # explicit choices are honoured; bf16 without native support says it is slow
        assert resolve_precision('fp32', 'cpu', cpu).name == 'fp32'
        assert resolve_precision('bf16', 'cpu', cpu).dtype == torch.bfloat16
    assert 'emulated' in resolve_precision('bf16', 'cpu', AVX2).reason
    assert 'emulated' not in resolve_precision('bf16', 'cpu', AMX).reason


def test_cpu_info_reads_the_flags(tmp_path: Path) -> None:
    cpuinfo = tmp_path / 'cpuinfo'
    cpuinfo.write_text('processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: fpu avx2 fma\n\n'
                       'processor\t: 1\nmodel name\t: Some CPU\nflags\t\t: fpu avx2 fma\n')
    info = cpu_info(cpuinfo)
    assert info.model == 'Some CPU' and info.flags == {'fpu', 'avx2', 'fma'} and not info.native_bf16
    assert info.reported_flags() == {'avx2': True, 'avx512f': False, 'avx512_bf16': False, 'amx_bf16': False}
    assert resolve_precision('auto', 'cpu', info).name == 'fp32'
    missing = cpu_info(tmp_path / 'none')  # not Linux: no flags, so auto stays fp32
    assert missing.model == 'unknown' and not missing.flags


def test_the_filter_runs_in_float64_and_models_without_images_in_fp32() -> None:
    engine = make_engine(load_model('default'), precision='bf16')
    assert engine.precision.name == 'fp64' and 'float64' in engine.precision.reason
    assert 'bf16' in engine.precision.reason
    assert make_engine(load_model('default')).precision.name == 'fp64'
    with pytest.raises(ValueError, match='expected one of'):
        make_engine(load_model('default'), precision='fp16')
    torch.manual_seed(0)
    inertial = StreamingVIO(VIFT(VIFTConfig.inertial(window=3)), precision='bf16')
    assert inertial.precision.name == 'fp32' and 'no image encoder' in inertial.precision.reason


def test_folded_encoder_equals_the_model_in_fp32() -> None:
    """BatchNorm folded into the convolutions (trained-like statistics, not the identity) changes nothing in fp32."""
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval()
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.2, 0.2)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.1, 0.1)
    pair = torch.rand(2, 6, 64, 208) - 0.5
    features = model.feature_net
    with torch.inference_mode():
        reference = features.visual_head(features.encode_image(pair).flatten(1))
        forms = [FoldedImageEncoder(features, torch.float32, channels_last) for channels_last in (False, True)]
        forms.append(FoldedImageEncoder(features, torch.float32, True).prepack(64, 208))  # oneDNN, weights packed
        assert forms[-1].prepacked is not None and forms[0].prepack(64, 208).prepacked is None  # NCHW: not packed
        for form in forms:
            folded = form(pair)
            assert folded.dtype == torch.float32
            torch.testing.assert_close(folded, reference, rtol=1e-4, atol=1e-5 * float(reference.abs().max()))


@pytest.mark.skipif(not prepack_supported(torch.float32, torch.device('cpu')), reason='a torch build without oneDNN')
def test_the_prepacked_pose_transformer_equals_the_model() -> None:
    """The engine's pose transformer (its newest output on prepacked linear layers, the last layer for the newest
    position alone) equals the model's own at every window length, in windows of 11 and of 10 (official VIFT)."""
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval()
    for parameter in model.pose_net.parameters():  # away from the initialisation: biases and norms matter too
        parameter.data.add_(0.05 * torch.randn_like(parameter))
    latents = torch.randn(11, model.latent_dim)
    for window in (11, 10):
        packed = prepacked_pose_net(model, window, torch.device('cpu'))
        assert isinstance(packed, PrepackedPoseTransformer)
        with torch.inference_mode():
            for length in range(1, window + 1):
                reference = model.poses(latents[None, :length])[0, -1]
                torch.testing.assert_close(packed(latents[:length]), reference, rtol=0,
                                           atol=1e-5 * float(reference.abs().max()))
            with pytest.raises(ValueError, match=f'1-{window} latents'):
                packed(latents[:0])
    assert StreamingVIO(model)._pose_net is not None  # the engine runs it
    assert prepacked_pose_net(VIFT(VIFTConfig.lite(pose_net='mlp')), 11, torch.device('cpu')) is None
    norm_first = VIFT(VIFTConfig.lite()).pose_net
    for layer in norm_first.transformer_encoder.layers:
        layer.norm_first = True
    with pytest.raises(TypeError, match='post-norm ReLU'):
        PrepackedPoseTransformer(norm_first, 11)


@pytest.mark.skipif(not prepack_supported(torch.bfloat16, torch.device('cpu')),
                    reason='oneDNN does not compute bf16 on this CPU: the engine runs the unpacked form')
def test_the_bf16_engine_runs_prepacked_onednn_and_equals_the_unpacked_form() -> None:
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval()
    engine = StreamingVIO(model, precision='bf16')
    assert engine._image_encoder.prepacked is not None
    unpacked = FoldedImageEncoder(model.feature_net, torch.bfloat16, channels_last=True)  # not prepacked
    assert unpacked.prepacked is None
    pair = torch.rand(1, 6, 64, 208) - 0.5
    with torch.inference_mode():
        packed, plain = engine._image_encoder(pair), unpacked(pair)
    assert packed.dtype == torch.float32
    # the same bf16 weights: only the order of the additions differs (bf16 rounding of the activations)
    assert float((packed - plain).abs().max()) <= 1e-2 * float(plain.abs().max())
    with pytest.raises(TypeError, match='Conv2d -> LeakyReLU'):
        PrepackedEncoder(torch.nn.Sequential(torch.nn.Sequential(torch.nn.Conv2d(6, 8, 3), torch.nn.ReLU())),
                         unpacked.head, 64, 208)


def _run(model: VIFT, precision: str, images, seq: KittiSequence, prepared: bool = False):
    engine = StreamingVIO(model, window=4, precision=precision)
    rel, latents = [], []
    for i, image in enumerate(images):
        imu = seq.imu_interval(i - 1) if i else None
        result = engine.push(seq.times[i], imu=imu, image=engine.prepare_image(image) if prepared else image)
        if result is not None:
            rel.append(result.rel_pose)
            imu_tensor = torch.from_numpy(imu.astype(np.float32))[None]
            latents.append(engine.encoder_pass(imu_tensor))  # after a push the input holds the pair (i, i)
    return engine, np.stack(rel), torch.stack(latents)


@pytest.mark.parametrize('size', ['lite', 'paper'])
def test_bf16_and_fp32_engines_agree_on_the_real_frames(gray51_root: Path, size: str) -> None:
    if size == 'paper' and not cpu_info().native_bf16:
        pytest.skip('paper-size bf16 without AMX / AVX512-BF16 is emulated and slow; the lite case covers it')
    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 7))
    images = [seq.load_image(i) for i in range(seq.num_frames)]
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval() if size == 'lite' else load_model('random')
    fp32, rel32, lat32 = _run(model, 'fp32', images, seq)
    bf16, rel16, lat16 = _run(model, 'bf16', images, seq, prepared=True)
    assert (fp32.precision.name, bf16.precision.name) == ('fp32', 'bf16')
    assert rel16.dtype == np.float64 and rel16.shape == rel32.shape == (6, 6)
    visual = model.config.visual_dim
    error = float((lat16[:, :visual] - lat32[:, :visual]).abs().max() / lat32[:, :visual].abs().max())
    print(f'{size}: bf16 visual latent error {error:.2e}, pose error {np.abs(rel16 - rel32).max():.2e}')
    assert 0 < error < LATENT_RTOL  # bf16 does differ, by little
    torch.testing.assert_close(lat16[:, visual:], lat32[:, visual:], rtol=0, atol=0)  # the IMU half stays fp32
    np.testing.assert_allclose(rel16, rel32, atol=POSE_ATOL, rtol=0)


def test_prepared_images_give_the_same_poses(gray51_root: Path) -> None:
    """StreamingVIO.prepare_image (the node's callback-thread resize) then push == push of the raw image, bit for
    bit in fp32."""
    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 4))
    images = [seq.load_image(i) for i in range(seq.num_frames)]
    torch.manual_seed(0)
    model = VIFT(VIFTConfig.lite()).eval()
    _, raw, _ = _run(model, 'fp32', images, seq)
    _, prepared, _ = _run(model, 'fp32', images, seq, prepared=True)
    assert np.array_equal(raw, prepared)


def test_vift_eval_precision_is_recorded_and_costs_the_filter_nothing(kitti_root: Path, tmp_path: Path) -> None:
    """vift_eval --precision: the filter runs in float64 whatever is asked, so its metrics are identical."""
    from vift_ros.eval.cli import main
    from vift_ros.eval.evaluate import evaluate_checkpoint

    runs = {precision: evaluate_checkpoint('default', kitti_root, ['04'], tmp_path / precision, baselines=False,
                                           plots=False, progress=False, precision=precision)
            for precision in ('fp32', 'bf16')}
    fp32, bf16 = (runs[p].metrics for p in ('fp32', 'bf16'))
    assert bf16['precision']['requested'] == 'bf16' and bf16['precision']['streaming'] == 'fp64'
    assert 'float64' in bf16['precision']['reason'] and fp32['precision']['streaming'] == 'fp64'
    assert bf16['sequences'] == fp32['sequences']
    assert 'Precision of the streaming engine: fp64' in runs['bf16'].table
    assert 'Precision of the streaming engine' not in runs['fp32'].table
    assert main(['--checkpoint', 'default', '--kitti-root', str(kitti_root), '--sequences', '04', '--no-baselines',
                 '--precision', 'bf16', '--out', str(tmp_path / 'cli')]) == 0
    with pytest.raises(SystemExit):
        main(['--checkpoint', 'default', '--kitti-root', str(kitti_root), '--precision', 'fp16'])


def test_node_precision_parameter(ros, tmp_path: Path) -> None:
    """vift_node's precision: checked, resolved by the engine, in /diagnostics; the fallback filter stays float64."""
    from vift_ros.checkpoints import save_checkpoint
    from vift_ros.ros.params import NodeConfig, NodeSetupError

    with pytest.raises(ValueError, match=r"parameter precision='fp16': expected fp32 \| bf16 \| int8 \| auto"):
        NodeConfig(precision='fp16').validate()
    with pytest.raises(NodeSetupError, match='precision'):
        ros.start_vift(model_path='default', precision='half')
    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / 'lite.pt', VIFT(VIFTConfig.lite()).eval())
    node = ros.start_vift(model_path=str(checkpoint), device='cpu', num_threads=1, precision='auto')
    expected = resolve_precision('auto', 'cpu')
    assert node.engine.precision == expected and node._diagnostics.info['precision'] == expected.name
    assert node._fallback.precision.name == 'fp64'
    node = ros.start_vift(model_path=str(checkpoint), device='cpu', num_threads=1, precision='int8')
    assert node.engine.precision.name == 'int8' and node._diagnostics.info['precision'] == 'int8'


def test_node_runs_inertial_only_networks_on_one_thread(ros) -> None:
    """num_threads 0 means 1 thread for an inertial-only VIFT network (its frame is too small to split)."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        node = ros.start_vift(model_path='vift-inertial', device='cpu')
        assert node.engine.window is not None and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)


def test_int8_runs_where_openvino_can_and_says_why_not_elsewhere(monkeypatch) -> None:
    import vift_ros.engines.int8 as int8

    assert int8.int8_missing() == []  # requirements-pip.txt installs both
    chosen = resolve_precision('int8', 'cpu')
    assert (chosen.name, chosen.requested, chosen.dtype) == ('int8', 'int8', torch.float32)
    assert 'OpenVINO' in chosen.reason
    on_gpu = resolve_precision('int8', 'cuda')
    assert on_gpu.name == 'fp32' and 'CPU only' in on_gpu.reason
    monkeypatch.setattr(int8, 'int8_missing', lambda: ['openvino'])
    missing = resolve_precision('int8', 'cpu')
    assert missing.name == 'fp32' and 'needs openvino' in missing.reason
    monkeypatch.undo()
    inertial_only = StreamingVIO(VIFT(VIFTConfig.lite(modality='inertial')).eval(), precision='int8')
    assert inertial_only.precision.name == 'fp32' and 'no image encoder' in inertial_only.precision.reason


def test_an_int8_encoder_the_runtime_cannot_run_here_falls_back_to_fp32_with_the_reason(monkeypatch) -> None:
    """OpenVINO's error at the build-time inference (as its CPU plugin gives under ONEDNN_MAX_CPU_ISA=AVX2 on an
    AVX-512 machine) makes the engine run fp32, saying why, instead of failing at the first frame."""
    import vift_ros.engines.int8 as int8

    def cannot(self, pair) -> None:
        raise RuntimeError("Exception from node.cpp:823:\n[CPU] Convolution node with name 'conv0' is not initialized")
    monkeypatch.setattr(int8.Int8ImageEncoder, '_smoke', cannot)
    engine = StreamingVIO(VIFT(VIFTConfig.lite()).eval(), precision='int8')
    assert engine.precision.name == 'fp32' and engine.precision.requested == 'int8'
    assert engine.default_threads is None  # torch runs the fp32 encoder on its own threads
    assert engine.precision.reason == ("int8 -> fp32: OpenVINO could not run the int8 image encoder on this CPU ([CPU] "
                                       "Convolution node with name 'conv0' is not initialized)")


INT8_TRANS_ATOL = 0.05  # m per frame interval: 4 % of the 1.15 m a frame the car moves here (measured 0.022)
INT8_ROT_ATOL = 0.02  # degrees per frame interval


def test_int8_and_fp32_agree_on_the_real_frames_with_a_trained_network(gray51_root: Path) -> None:
    """The trained lite VIFT (vio-rendered) on real grey frames of 06: the int8 encoder (calibrated on rendered
    frames of its own world) gives the fp32 engine's relative poses within INT8_TRANS_ATOL / INT8_ROT_ATOL; the first
    convolution and the head stay in float (the default recipe)."""
    from vift_ros.engines.int8 import calibration_frames

    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 13))
    images = [seq.load_image(i) for i in range(seq.num_frames)]
    model = load_model('vio-rendered')
    fp32, rel32, _ = _run(model, 'fp32', images, seq)
    int8, rel8, _ = _run(model, 'int8', images, seq, prepared=True)
    assert (fp32.precision.name, int8.precision.name) == ('fp32', 'int8')
    assert (fp32.default_threads, int8.default_threads) == (None, 1)  # int8: OpenVINO's threads run the encoder
    encoder = int8._image_encoder
    assert encoder.recipe == Int8Recipe() and len(encoder.kept_in_float) == 2 and 'convs.0' in encoder.kept_in_float[0]
    rot = np.degrees(np.abs(rel8[:, :3] - rel32[:, :3])).max()
    trans = np.abs(rel8[:, 3:] - rel32[:, 3:]).max()
    print(f'int8 vs fp32 on real frames of 06: rotation {rot:.4f} deg, translation {trans:.4f} m per frame at most')
    assert 0 < trans < INT8_TRANS_ATOL and rot < INT8_ROT_ATOL  # int8 does differ, by little
    frames = calibration_frames((64, 208), 3)  # rendered, deterministic
    assert all(np.array_equal(a, b) for a, b in zip(frames, calibration_frames((64, 208), 3)))
    assert len({float(f.float().std()) for f in frames}) == 3  # the camera moves: three different frames
    with pytest.raises(ValueError, match='pairs of shape'):
        encoder(torch.zeros(1, 6, 8, 8))


def test_auto_follows_the_table_vift_bench_measured_on_this_cpu(tmp_path, monkeypatch) -> None:
    """With this machine's measured encoder times, auto picks the fastest precision that runs here and says why;
    bf16 counts only where native, another machine's entry or a broken file changes nothing."""
    monkeypatch.setenv('VIFT_ROS_PRECISION_TABLE', str(tmp_path / 'table.json'))
    assert 'no vift_bench table' in resolve_precision('auto', 'cpu', cpu=AVX2).reason
    save_measured({'fp32': 135.0, 'int8': 46.0}, 'vift_bench --quick', cpu=AVX2)
    save_measured({'fp32': 30.0, 'bf16': 12.0, 'int8': 11.0}, 'vift_bench', cpu=AMX)
    chosen = resolve_precision('auto', 'cpu', cpu=AVX2)
    expected = 'fp32' if int8_missing() else 'int8'
    assert chosen.name == expected and 'measured on this CPU' in chosen.reason and 'fp32 135.0 ms' in chosen.reason
    assert resolve_precision('auto', 'cpu', cpu=AMX).name == ('bf16' if int8_missing() else 'int8')
    save_measured({'fp32': 30.0, 'bf16': 12.0}, 'vift_bench', cpu=AVX512_BF16)
    assert resolve_precision('auto', 'cpu', cpu=AVX512_BF16).name == 'bf16'
    emulated = CpuInfo(AVX512_BF16.model, AVX512_BF16.flags, 'AVX2', 'AVX2')  # ONEDNN_MAX_CPU_ISA=AVX2: no bf16
    save_measured({'fp32': 30.0, 'bf16': 12.0}, 'vift_bench', cpu=emulated)
    assert resolve_precision('auto', 'cpu', cpu=emulated).name == 'fp32'
    assert len(json.loads((tmp_path / 'table.json').read_text())) == 4  # one entry per machine key
    (tmp_path / 'table.json').write_text('{not json')
    assert 'no vift_bench table' in resolve_precision('auto', 'cpu', cpu=AVX2).reason


def test_the_precision_agreement_study_compares_int8_with_fp32_on_real_frames(gray51_root: Path) -> None:
    """analysis.precision_agreement (tools/precision_agreement.py): the two engines on the same real frames."""
    from analysis.precision_agreement import agreement

    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 5))
    result = agreement(load_model('vio-rendered'), seq, 'int8')
    assert (result['precision'], result['reference'], result['frames']) == ('int8', 'fp32', 4)
    assert 0 < result['latent_relative_error']['median'] <= result['latent_relative_error']['max'] < 0.2
    assert result['translation_m']['max'] < INT8_TRANS_ATOL and result['rotation_deg']['max'] < INT8_ROT_ATOL
    assert result['translation_per_frame_fp32_m'] > 0.5  # the car moves: the errors are against a real motion


def test_the_recipe_study_compares_int8_recipes_against_fp32(gray51_root: Path) -> None:
    """analysis.precision_agreement.recipe_study (tools/precision_agreement.py --recipe-study): per recipe the int8
    engine's t_rel and per-frame difference from the fp32 engine, with what it was calibrated on and kept in float;
    different calibrations and different float layers give different int8 encoders."""
    from analysis.precision_agreement import recipe_study

    seq = KittiSequence(gray51_root, '06', camera='image_0', frames=(0, 6))
    recipes = {'one': Int8Recipe(2, ((2027, 5),)), 'two': Int8Recipe(2, ((2027, 6),)),
               'one, first quantized': Int8Recipe(2, ((2027, 5),), float_first_convolution=False)}
    result = recipe_study(load_model('vio-rendered'), [seq], recipes)
    one, two, first = (result['recipes'][name] for name in recipes)
    assert (one['pairs_per_world'], one['seeds'], one['float_first_convolution'], one['float_head']) == \
        (2, [[2027, 5]], True, True) and not first['float_first_convolution'] and set(result['fp32_t_rel']) == {'06'}
    assert not any(entry['default'] for entry in (one, two, first))  # the default calibrates on six worlds
    for entry in (one, two, first):
        assert 0 < entry['translation_difference_m']['median'] <= entry['translation_difference_m']['p99'] < 0.05
    assert len({str(entry['translation_difference_m']) for entry in (one, two, first)}) == 3


def test_an_int8_recipe_needs_a_calibration_pair() -> None:
    with pytest.raises(ValueError, match='at least one pair in one world, got 0 pairs in 6 worlds'):
        Int8Recipe(0)
    with pytest.raises(ValueError, match='got 16 pairs in 0 worlds'):
        Int8Recipe(seeds=())


_INT8_PROBE = ("from vift_ros.checkpoints import load_model, make_engine; "
               "p = make_engine(load_model('vio-rendered'), precision='int8', imu_time_offset=0.0).precision; "
               "print(p.name + '|' + p.reason)")


def _int8_under(limits: dict[str, str]) -> tuple[str, str]:
    env = {key: value for key, value in os.environ.items() if key not in ISA_LIMITS}
    done = subprocess.run([sys.executable, '-c', _INT8_PROBE], env={**env, **limits}, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    name, reason = done.stdout.strip().splitlines()[-1].split('|', 1)
    return name, reason


@pytest.mark.skipif(bool(int8_missing()), reason='OpenVINO / NNCF not installed')
def test_int8_runs_on_avx2_code_paths_when_openvino_is_limited_as_onednn_is() -> None:
    """An AVX2-only CPU's code paths on any x86 CPU with AVX2 (what vift_bench measures under these limits): with
    ONEDNN_MAX_CPU_ISA=AVX2 and OV_CPU_MAX_ISA=AVX2 the int8 encoder builds and runs. oneDNN's limit alone, on a CPU
    above AVX2, leaves OpenVINO's plugin disagreeing with itself: the engine runs fp32 and names the variable."""
    assert _int8_under({'ONEDNN_MAX_CPU_ISA': 'AVX2', 'OV_CPU_MAX_ISA': 'AVX2'})[0] == 'int8'
    if 'avx512f' in cpu_info().flags:
        name, reason = _int8_under({'ONEDNN_MAX_CPU_ISA': 'AVX2'})
        assert name == 'fp32' and 'needs OV_CPU_MAX_ISA=AVX2 too' in reason, reason
