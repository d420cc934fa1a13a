"""The README-ready Markdown of a ``vift_bench`` document: machine line, the per-model table, what was tried, the long
and real-time runs, and what was skipped."""
from __future__ import annotations


def _f(value, digits: int = 1, suffix: str = '') -> str:
    if value is None:
        return 'n/a'
    return f'{value:.{digits}f}{suffix}'


def _pct(value) -> str:
    return 'n/a' if value is None else f'{100 * value:.0f} %'


def _ms(summary: dict) -> str:
    return f"{_f(summary.get('median'))} / {_f(summary.get('p95'))}"


def machine_line(machine: dict) -> str:
    flags = ', '.join(flag for flag, present in machine['flags'].items() if present) or 'none of ' + ', '.join(
        machine['flags'])
    peaks = machine['gemm_gflops']
    bf16 = f"{peaks['bf16']:.0f} GFLOP/s" if peaks.get('bf16') else 'not measured (no native bf16)'
    int8 = f"{peaks['int8']:.0f} GOP/s (OpenVINO)" if peaks.get('int8') else 'not measured'
    limit = machine.get('isa_limit')
    limit_text = ('; instruction sets limited by ' + ', '.join(f'{k}={v}' for k, v in limit.items())) if limit else ''
    load = machine.get('load_average_start')
    load_text = f"; load average at the start {load[0]:.2f}" if load else ''
    return (f"{machine['cpu']} ({flags}; torch CPU capability {machine['torch_cpu_capability']}), "
            f"{machine['threads']} torch threads of {machine['cpu_count']} CPUs, torch {machine['torch']}; GEMM "
            f"{machine['gemm_size']}² peak measured in this run: fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {bf16}, "
            f"int8 {int8}{limit_text}"
            f"{load_text}; `precision:=auto` -> {machine['auto_precision']['precision']} "
            f"({machine['auto_precision']['reason']})")


def models_table(models: dict) -> list[str]:
    lines = ['| model | precision | GFLOP / frame | encoder ms (median / p95) | encoder vs peak '
             '| push ms (median / p95) | engine frames/s | node frames/s | node latency ms (p50 / p95 / max) '
             '| node vs engine | node RSS MB (warm-up / run) |', '|' + '---|' * 11]
    for name, precisions in models.items():
        if 'skipped' in precisions:
            continue
        for requested, e in precisions.items():
            if 'skipped' in e:
                continue
            label = e['precision'] if e['precision'] == requested else f"{requested} -> {e['precision']}"
            flops = _f(e['flops_per_frame'] / 1e9, 2) if e.get('flops_per_frame') else 'n/a'
            lat = e['node_latency_ms']
            rss = e['node_rss_mb']
            lines.append(f"| {name} | {label} | {flops} | {_ms(e['encoder_ms'])} | {_pct(e['encoder_vs_peak'])} | "
                         f"{_ms(e['push_ms'])} | {_f(e['engine_fps'])} | {_f(e['node_fps'], 2)} | "
                         f"{_f(lat['p50'], 0)} / {_f(lat['p95'], 0)} / {_f(lat['max'], 0)} | "
                         f"{_pct(e['node_vs_engine'])} | {_f(rss['after_warmup'], 0)} / {_f(rss['after_run'], 0)} |")
    return lines


def variants_table(variants: dict, what: str = 'Image encoder forms',
                   inputs: str = 'one real frame pair', output: str = 'latent') -> list[str]:
    lines = [f"{what} tried ({variants['model']}, {inputs}, {variants['rounds']} round-robin rounds; difference = "
             f'largest |{output} - fp32 eager {output}| / largest |fp32 eager {output}|):', '',
             '| form | ms (median / p95) | speed-up vs fp32 eager | difference | first call s | adopted |',
             '|---|---|---|---|---|---|']
    for name, r in variants['results'].items():
        if 'error' in r:
            lines.append(f"| {name} | failed: {r['error']} | | | | no |")
            continue
        lines.append(f"| {name} | {_ms(r['ms'])} | {r['speedup']:.2f}x | {r['max_rel_diff']:.1e} | "
                     f"{r['setup_s']:.1f} | {'yes' if r['adopted'] else 'no'} |")
    return lines


def format_report(doc: dict) -> str:
    """The Markdown of ``doc`` (what ``vift_bench`` prints and writes next to its JSON)."""
    lines = [f"Machine: {machine_line(doc['machine'])}.", '']
    lines += models_table(doc['models'])
    counted = next((e['flops_counted'] for p in doc['models'].values() if 'skipped' not in p for e in p.values()
                    if 'skipped' not in e and e.get('flops_per_frame')), None)
    depth = doc['options'].get('lockstep_depth', 1)
    flight = 'each frame waits for the odometry of the one before' if depth == 1 else f'{depth} frames in flight'
    lines += ['', 'encoder vs peak: the encoder\'s achieved GFLOP/s (its FLOPs over its median time) over the GEMM '
                  f'peak of the same precision (int8: OpenVINO\'s int8 matrix product); node vs engine: the median '
                  f'over the node\'s rounds (lockstep over DDS, {flight}) of its frames/s over 1 / median push of the '
                  'engine timed just before that round.'
                  + (f' FLOPs per frame: {counted}.' if counted else '')]
    if doc.get('variants'):
        lines += ['', *variants_table(doc['variants'])]
    if doc.get('pose_variants'):
        pose = doc['pose_variants']
        lines += ['', *variants_table(pose, 'Pose transformer forms', f"random latents, a window of {pose['window']}",
                                      'newest pose')]
    long_run = doc.get('long_run')
    if long_run:
        rss = ', '.join(f"{k.replace('frame_', 'frame ')}: {_f(v, 0)} MB" for k, v in long_run['node_rss_mb'].items())
        lines += ['', f"Long run ({long_run['model']}, precision {long_run['precision']}, {long_run['images']}): "
                      f"{long_run['frames']} frames lockstep, {_f(long_run['node_fps'], 2)} frames/s; node RSS {rss}; "
                      f"growth from frame {long_run['rss_growth_from_frame']}: "
                      f"{_f(long_run['rss_growth_pct'], 1, ' %')}."]
    realtime = doc.get('realtime')
    if realtime:
        lines += ['', f"Real time ({realtime['model']}, precision {realtime['precision']}, {realtime['images']}, "
                      f"replayed at rate 1): odometry for {realtime['odometry']} of {realtime['frames']} frames "
                      f"({_pct(realtime['fraction'])}), from the model {realtime['model_odometry']} "
                      f"({_pct(realtime['model_fraction'])}; the rest bridged by the inertial fallback), "
                      f"{realtime['window_restarts']} window restarts (node counts: {realtime['node_counts']})."]
    if doc.get('skipped'):
        lines += ['', 'Not measured: ' + '; '.join(f'{k}: {v}' for k, v in doc['skipped'].items()) + '.']
    lines += ['', f"Run time {doc['elapsed_s']:.0f} s" + (' (--quick)' if doc['options'].get('quick') else '') + '.']
    return '\n'.join(lines) + '\n'


__all__ = ['format_report', 'machine_line', 'models_table', 'variants_table']
