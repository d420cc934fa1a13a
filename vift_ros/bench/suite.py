"""``run_bench``: every figure of ``vift_bench`` in one run, as one JSON document (layout: ``vift_ros.bench``)."""
from __future__ import annotations

import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from vift_ros.bench import node as nodes
from vift_ros.bench import timing as engines
from vift_ros.bench.machine import gemm_peaks, machine_info
from vift_ros.engines.precision import home_relative, resolve_precision, save_measured
from vift_ros.engines.vift import resolve_device

REPO = Path(__file__).resolve().parents[2]
REAL_ROOT = REPO / 'data' / 'kitti_gray51'
KITTI_ROOT = REPO / 'data' / 'kitti'
NODE_ROUNDS = 3  # node runs per model and precision, each after an engine timing: node_vs_engine is their median


@dataclass
class BenchOptions:
    """What to measure. ``None`` sizes take the ``quick`` or full defaults (:meth:`resolved`)."""

    models: list[str] = field(default_factory=lambda: list(engines.DEFAULT_MODELS))
    precisions: list[str] = field(default_factory=lambda: ['fp32', 'bf16', 'int8'])
    quick: bool = False
    device: str = 'cpu'
    threads: int = 0
    frames: int | None = None           # real frames of the engine and node runs (2-51)
    warmup_frames: int | None = None    # real frames of the node's warm-up replay
    encoder_repeats: int | None = None
    gemm_size: int | None = None
    node: bool = True
    lockstep_timeout: float | None = None  # s for one frame's odometry before the replay moves on
    lockstep_depth: int = 1             # frames in flight in the lockstep runs (vift_replay --lockstep-depth)
    variants: bool | None = None        # the table of what was tried (paper-size encoder)
    compile: bool | None = None         # torch.compile variants (slow to compile)
    long_frames: int | None = None      # long node run (0 = none): RSS at frame 100 and at this frame
    realtime_s: float | None = None     # rate-1 replay of this many seconds (0 = none)
    long_model: str = 'random'
    long_precision: str = 'auto'
    real_root: Path = REAL_ROOT
    sequence: str = '06'
    kitti_root: Path = KITTI_ROOT       # ground truth and IMU the long bag is rendered along
    render_dir: Path | None = None      # where the long stretch is rendered (kept for the next run)
    precision_table: bool = True        # save the paper-size encoder times for precision:=auto (save_measured)

    def resolved(self) -> 'BenchOptions':
        quick = self.quick

        def pick(value, quick_value, full_value):
            return value if value is not None else (quick_value if quick else full_value)
        return BenchOptions(
            models=list(self.models), precisions=list(self.precisions), quick=quick, device=self.device,
            threads=self.threads, frames=pick(self.frames, 21, 51), warmup_frames=pick(self.warmup_frames, 6, 51),
            encoder_repeats=pick(self.encoder_repeats, 5, 30), gemm_size=pick(self.gemm_size, 2048, 4096),
            node=self.node, lockstep_timeout=pick(self.lockstep_timeout, 10.0, 20.0),
            lockstep_depth=self.lockstep_depth,
            variants=pick(self.variants, False, True), compile=pick(self.compile, False, True),
            long_frames=pick(self.long_frames, 0, 1000), realtime_s=pick(self.realtime_s, 0, 60.0),
            long_model=self.long_model, long_precision=self.long_precision, precision_table=self.precision_table,
            real_root=Path(self.real_root),
            sequence=self.sequence, kitti_root=Path(self.kitti_root),
            render_dir=self.render_dir or REPO / 'out' / 'bench' / 'render_05')


def log(message: str) -> None:
    print(f'[vift_bench] {message}', file=sys.stderr, flush=True)


def ratio(numerator: float | None, denominator: float | None) -> float | None:
    return numerator / denominator if numerator is not None and denominator else None


def _entry(bench: engines.BenchModel, requested: str, timing: dict, flops: dict, node: dict | None,
           engine_rounds: list[dict] | None = None) -> dict:
    """One model at one precision; its ``encoder_vs_peak`` is set once the run's peaks are known
    (:func:`_take_higher_peaks`); ``node_vs_engine`` the median over the node's rounds of its frames/s over the
    engine's measured just before (``node_vs_engine_rounds``)."""
    entry = {**flops, **{key: value for key, value in timing.items() if key != 'push_samples_s'}}
    entry['encoder_ms'] = {'median': None, 'p95': None}  # set by _measure_model (engines.time_encoders)
    entry['encoder_gflops'] = None
    node = node or {'node_fps': None, 'node_latency_ms': {'p50': None, 'p95': None, 'max': None},
                    'node_rss_mb': {'after_warmup': None, 'after_run': None}}
    entry.update(node)
    pairs = zip(node.get('node_fps_rounds', []), engine_rounds or [])
    rounds = [ratio(fps, again['engine_fps']) for fps, again in pairs]
    rounds = [r for r in rounds if r is not None]
    entry['node_vs_engine_rounds'] = rounds
    entry['node_vs_engine'] = (float(statistics.median(rounds)) if rounds
                               else ratio(node['node_fps'], timing['engine_fps']))
    entry['requested'] = requested
    return entry


def _shown(path: Path) -> str:
    """A path as the JSON records it (no machine paths in results): relative to the repository when inside it,
    else as :func:`~vift_ros.engines.precision.home_relative` shows it."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return home_relative(path)


def run_bench(options: BenchOptions) -> dict:
    """Measure (module docstring of ``vift_ros.bench``); returns the JSON document."""
    opts = options.resolved()
    started = time.monotonic()
    if opts.threads:
        torch.set_num_threads(opts.threads)
    device = resolve_device(opts.device)
    log(f'machine: GEMM peaks at {opts.gemm_size}^2 ...')
    doc: dict = {'machine': machine_info(device, opts.gemm_size, 3 if opts.quick else 5), 'models': {},
                 'skipped': {}, 'options': {k: (_shown(v) if isinstance(v, Path) else v)
                                            for k, v in vars(opts).items()}}
    peaks = doc['machine']['gemm_gflops']
    log(f"machine: {doc['machine']['cpu']}, GEMM fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 "
        + (f"{peaks['bf16']:.0f} GFLOP/s" if peaks['bf16'] else 'not measured')
        + f"; {doc['machine']['auto_precision']['reason']}")
    frames = engines.load_frames(opts.real_root, opts.sequence, opts.frames)
    with engines.workdir() as tmp_name:
        tmp = Path(tmp_name)
        claim = env = bags = None
        if opts.node or opts.long_frames or opts.realtime_s:
            from vift_ros.processes import claim_domain, dds_profile_env, isolated_ros_env

            claim = claim_domain()
            env = dds_profile_env(isolated_ros_env(claim.domain))
        try:
            if opts.node:
                bags = _real_bags(opts, tmp)
            for name in opts.models:
                doc['models'][name] = _measure_model(name, opts, frames, device, tmp, env, bags, doc)
            if opts.variants:
                doc['variants'], doc['pose_variants'] = _variants(opts, frames, device)
            if opts.long_frames or opts.realtime_s:
                _long_and_realtime(opts, tmp, env, doc)
        finally:
            if claim is not None:
                claim.release()
    if opts.precision_table:
        _save_precision_table(doc)
    log('machine: GEMM peaks again ...')
    _take_higher_peaks(doc, gemm_peaks(device, opts.gemm_size, 3 if opts.quick else 5))
    doc['machine']['load_average_end'] = list(os.getloadavg()) if hasattr(os, 'getloadavg') else None
    doc['elapsed_s'] = time.monotonic() - started
    return doc


def _save_precision_table(doc: dict) -> None:
    """The paper-size encoder's median time per precision that ran as asked, for ``precision:=auto`` on this
    machine (``vift_ros.engines.precision.save_measured``), where at least two were measured."""
    entries = doc['models'].get('random', {})
    times = {p: e['encoder_ms']['median'] for p, e in entries.items()
             if 'skipped' not in e and e.get('precision') == p and e.get('encoder_ms', {}).get('median')}
    if len(times) < 2:
        return
    path = save_measured(times, 'vift_bench ' + ' '.join(sys.argv[1:]))
    auto = resolve_precision('auto', 'cpu')
    doc['precision_table'] = {'path': _shown(path), 'encoder_ms': times, 'auto': auto.name}
    log(f'precision table: {_shown(path)} ({", ".join(f"{p} {ms:.1f} ms" for p, ms in times.items())}): '
        f'precision:=auto now picks {auto.name} on this CPU')


def _take_higher_peaks(doc: dict, again: dict) -> None:
    """The GEMM peaks measured at the start and again at the end: a peak is what the machine can do, so the higher
    of the two (a shared host that is slow while the first is measured would otherwise put the encoder above its
    peak); every entry's ``encoder_vs_peak`` against it."""
    machine = doc['machine']
    start = machine['gemm_gflops']
    machine['gemm_gflops_start'], machine['gemm_gflops_end'] = dict(start), again
    peaks = {key: max((v for v in (start.get(key), again.get(key)) if v), default=None) for key in start}
    machine['gemm_gflops'] = peaks
    for precisions in doc['models'].values():
        for entry in precisions.values():
            if 'encoder_gflops' in entry:
                entry['encoder_vs_peak'] = ratio(entry['encoder_gflops'], peaks.get(entry['precision']))


def _real_bags(opts: BenchOptions, tmp: Path) -> dict:
    """The node's bags of the real frames, with images (image_0, mono8) and IMU only (inertial models): ``kind ->
    (run bag of attempt k, warm-up bag)``; repeats are made when first needed."""
    log(f'bags: {opts.sequence} frames 0-{opts.frames - 1} (warm-up 0-{opts.warmup_frames - 1}) ...')
    bags = {}
    for kind, camera in (('visual', 'image_0'), ('inertial', None)):
        made: dict[int, Path] = {}

        def run_bag(attempt: int, kind=kind, camera=camera, made=made) -> Path:
            if attempt not in made:
                made[attempt] = nodes.make_bag(opts.real_root, opts.sequence, tmp / f'{kind}_run_{attempt}',
                                               (0, opts.frames), camera, shift_ns=attempt * nodes.RETRY_SHIFT_NS)
            return made[attempt]
        run_bag(0)
        bags[kind] = (run_bag, nodes.make_bag(opts.real_root, opts.sequence, tmp / f'{kind}_warmup',
                                              (0, opts.warmup_frames), camera, shift_ns=nodes.WARMUP_SHIFT_NS))
    return bags


def _measure_model(name: str, opts: BenchOptions, frames, device, tmp: Path, env, bags, doc) -> dict:
    try:
        bench = engines.load_bench_model(name, tmp)
    except engines.SkipModel as skip:
        log(f'{name}: skipped: {skip}')
        doc['skipped'][name] = str(skip)
        return {'skipped': str(skip)}
    flops = engines.model_flops(bench)
    results, measured = {}, {}
    for requested in opts.precisions:
        reason = bench.skip_reason(requested, measured, device)
        if reason is not None:
            log(f'{name} {requested}: skipped: {reason}')
            results[requested] = {'skipped': reason}
            doc['skipped'][f'{name} {requested}'] = reason
            continue
        measured[requested] = bench.precision(requested, device)
        log(f'{name} {requested}: engine ({measured[requested].reason}) ...')
        timing = engines.time_engine(bench, requested, frames, device, opts.threads or None)
        node, engine_rounds = None, []
        if opts.node:
            log(f'{name} {requested}: node, lockstep over DDS, {NODE_ROUNDS} rounds interleaved with the engine ...')
            run_bag, warm_bag = bags['visual' if bench.visual else 'inertial']

            def time_engine_again(_round: int) -> None:  # the engine alone, just before each node round
                engine_rounds.append(engines.time_engine(bench, requested, frames, device, opts.threads or None))
            node = nodes.lockstep_run(bench.node_model_path, requested, run_bag, warm_bag, env, tmp, opts.device,
                                      opts.threads, opts.lockstep_timeout, opts.lockstep_depth, NODE_ROUNDS,
                                      time_engine_again)
            timing = engines.pooled_timing(timing, *engine_rounds)
        results[requested] = entry = _entry(bench, requested, timing, flops, node, engine_rounds)
        log(f"{name} {requested}: push {entry['push_ms']['median']:.1f} ms ({entry['engine_fps']:.1f} frames/s)"
            + (f", node {entry['node_fps']:.2f} frames/s" if entry['node_fps'] else ''))
    if measured and not bench.is_filter and opts.encoder_repeats > 0:
        log(f'{name}: encoders of {", ".join(measured)}, {opts.encoder_repeats} rounds round-robin ...')
        timed = engines.time_encoders(bench, list(measured), frames, device, opts.encoder_repeats,
                                      opts.threads or None)
        for requested, encoder_ms in timed.items():
            entry = results[requested]
            entry['encoder_ms'] = encoder_ms
            entry['encoder_gflops'] = (flops['encoder_flops'] / (encoder_ms['median'] / 1e3) / 1e9
                                       if flops['encoder_flops'] and encoder_ms['median'] else None)
    return results


def _variants(opts: BenchOptions, frames, device) -> tuple[dict, dict]:
    """The image encoder's and the pose transformer's forms tried (``vift_ros.bench.variants``), paper size."""
    from vift_ros.bench.machine import bf16_measurable, in_worker_thread
    from vift_ros.bench.variants import measure_pose_variants, measure_variants
    from vift_ros.checkpoints import load_model
    from vift_ros.vision.preprocess import preprocess_image

    log('variants of the paper-size image encoder and pose transformer ...'
        + (' (torch.compile: slow to compile)' if opts.compile else ''))
    model, bf16 = load_model('random'), bf16_measurable(device) or 'bf16' in opts.precisions
    images = frames[0]
    pair = torch.cat([preprocess_image(images[0], 'mono8'), preprocess_image(images[1], 'mono8')])[None]
    latents = torch.randn(model.config.window, model.latent_dim, generator=torch.Generator().manual_seed(0))
    return ({'model': 'random (paper size)', 'rounds': opts.encoder_repeats,
             'results': in_worker_thread(measure_variants, model, pair.to(device), opts.encoder_repeats,
                                         opts.compile, bf16=bf16)},
            {'model': 'random (paper size)', 'window': model.config.window, 'rounds': 5 * opts.encoder_repeats,
             'results': in_worker_thread(measure_pose_variants, model, latents.to(device), 5 * opts.encoder_repeats,
                                         bf16=bf16)})


def _render_long(opts: BenchOptions, frames: int) -> tuple[Path | None, str]:
    """A KITTI root with ``frames`` rendered frames of 05 (reused when already there), or None and why not."""
    root = opts.render_dir
    seq = root / 'sequences' / '05'
    if (seq / 'image_2').is_dir() and len(list((seq / 'image_2').glob('*.png'))) >= frames:
        return root, f'rendered KITTI 05 frames 0-{frames - 1} (vift_ros.render, seed 3; reused {_shown(root)})'
    try:
        from vift_ros.render import render_kitti
    except Exception as err:  # noqa: BLE001 - the renderer needs OpenGL; without it the real frames are looped
        return None, f'vift_ros.render not importable ({type(err).__name__}: {err})'
    log(f'rendering KITTI 05 frames 0-{frames - 1} into {root} (about 13 frames/s) ...')
    try:
        render_kitti(opts.kitti_root, ['05'], root, seed=3, frames=(0, frames), overwrite=True)
    except Exception as err:  # noqa: BLE001
        return None, f'rendering failed ({type(err).__name__}: {err})'
    return root, f'rendered KITTI 05 frames 0-{frames - 1} (vift_ros.render, seed 3)'


def _long_and_realtime(opts: BenchOptions, tmp: Path, env: dict, doc: dict) -> None:
    realtime_frames = int(round(opts.realtime_s * 10)) + 1 if opts.realtime_s else 0
    total = max(opts.long_frames + 1 if opts.long_frames else 0, realtime_frames)
    root, source = _render_long(opts, total)
    log(f'long runs on: {source}')
    model_path = opts.long_model
    if opts.long_model == engines.RANDOM_LITE:
        model_path = engines.load_bench_model(engines.RANDOM_LITE, tmp).node_model_path
    if opts.long_frames:
        if root is not None:
            first = min(100, opts.long_frames - 1)
            marks = [(first, nodes.make_bag(root, '05', tmp / 'long_a', (0, first + 1), 'image_2')),
                     (opts.long_frames, nodes.make_bag(root, '05', tmp / 'long_b', (first, opts.long_frames + 1),
                                                       'image_2'))]
        else:  # the real frames looped: one trajectory per replay
            bag = nodes.make_bag(opts.real_root, opts.sequence, tmp / 'loop', (0, opts.frames), 'image_0')
            loops = max(2, round(opts.long_frames / opts.frames))
            marks = [((k + 1) * opts.frames, bag) for k in range(loops)]
        log(f'long run: {opts.long_model} {opts.long_precision}, {opts.long_frames} frames, lockstep ...')
        result = nodes.long_run(model_path, opts.long_precision, marks, env, tmp, opts.device, opts.threads,
                                opts.lockstep_depth)
        doc['long_run'] = {'model': opts.long_model, 'precision': opts.long_precision, 'images': source
                           if root is not None else f'the real {opts.sequence} frames looped; {source}', **result}
        log(f"long run: RSS {result['node_rss_mb']}, growth {result['rss_growth_pct']}")
    if opts.realtime_s:
        if root is not None:
            bags = [nodes.make_bag(root, '05', tmp / 'realtime', (0, realtime_frames), 'image_2')]
        else:
            bag = nodes.make_bag(opts.real_root, opts.sequence, tmp / 'loop_rt', (0, opts.frames), 'image_0')
            bags = [bag] * max(1, round(realtime_frames / opts.frames))
        log(f'real time: {opts.long_model} {opts.long_precision}, {opts.realtime_s:.0f} s at rate 1 ...')
        result = nodes.realtime_run(model_path, opts.long_precision, bags, env, tmp, opts.device, opts.threads)
        doc['realtime'] = {'model': opts.long_model, 'precision': opts.long_precision, 'rate': 1.0,
                           'images': source if root is not None else f'the real {opts.sequence} frames looped; '
                                                                     f'{source}', **result}
        log(f"real time: odometry for {result['odometry']} of {result['frames']} frames ({result['fraction']:.0%})")


__all__ = ['BenchOptions', 'run_bench']
