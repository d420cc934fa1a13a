"""The docs' tables of measured figures, rendered from the JSON committed under ``docs/results/``.

A table is a name, the JSON files it reads, a renderer and the command that writes those files. In a page it sits
between ``<!-- table:NAME begin -->`` and ``<!-- table:NAME end -->``; what lies between is exactly
:func:`render_block`: the Markdown table, then one line naming its JSON and the command that regenerates it.

- :func:`rewrite` puts every table in place in every page; :func:`stale` names those whose text differs.
- :func:`unmarked_figure_tables` finds Markdown tables of figures outside the markers (hand-pasted figures).
- :func:`export_checkpoints` is the one JSON here not written by a measuring tool: the training figures stored in
  the packaged checkpoints' metadata, exported to ``docs/results/checkpoints.json``.

``tools/docs_tables.py`` is the command line; ``test/test_docs_tables.py`` checks that the pages equal what the JSON
renders. The eval tables reuse :func:`vift_ros.eval.evaluate.format_tables` (what ``vift_eval`` prints) and
:func:`vift_ros.eval.fusion.fusion_table`.
"""
from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vift_ros.bench.report import machine_line, models_table
from vift_ros.eval.evaluate import HEADERS, METHOD_NAMES, format_tables
from vift_ros.eval.fusion import fusion_table
from vift_ros.eval.snippets import format_report as snippet_table

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path('docs') / 'results'  # relative to the repository root
CARD = Path('vift_ros') / 'checkpoints' / 'packaged' / 'README.md'
MARKER = re.compile(r'^<!-- table:([\w-]+) (begin|end) -->$', flags=re.M)

Loaded = dict[str, Any]  # JSON source (path relative to docs/results) -> its document


def pages(root: Path = REPO) -> list[Path]:
    """Every page that may hold tables: the README, docs/*.md and the model card."""
    return [root / 'README.md', *sorted((root / 'docs').glob('*.md')), root / CARD]


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'n/a'
    return f'{value:.2f}' if isinstance(value, float) else str(value)


def _table(head: list[str], rows: list[list[Any]]) -> str:
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    lines += ['| ' + ' | '.join(_cell(v) for v in row) + ' |' for row in rows]
    return '\n'.join(lines) + '\n'


# ------------------------------------------------------------------------------------------------- the renderers
def _inertial_summary(data: Loaded) -> str:
    """The paper's Table 1 layout, as the first table ``vift_eval`` prints."""
    return format_tables(data['metrics.json']).split('\n\n')[0] + '\n'


def _inertial_test(data: Loaded) -> str:
    """Everything ``vift_eval`` prints (``table.md``)."""
    return format_tables(data['metrics.json'])


def _per_sequence(data: Loaded) -> str:
    metrics = data['inertial_trainval.json']
    keys = ('t_rel', 'r_rel', 'ate', 'nees', 'nees_pose', 'standstill_drift_m')
    rows = [[name, *(values.get(k) for k in keys)] for name, values in metrics['sequences'].items()]
    return _table(['sequence', *(HEADERS[k] for k in keys)], rows)


def _slash(values: dict[str, dict[str, Any]], key: str, names: list[str]) -> str:
    return ' / '.join(_cell(values.get(s, {}).get(key)) for s in names)


def _variants(data: Loaded) -> str:
    """``tools/inertial_study.py run`` per variant, then the ``vift_eval`` baselines on the same sequences."""
    variants, baselines = data['inertial_variants.json'], data['metrics.json']['baselines']
    names = list(next(iter(variants.values())))
    head = ['variant', *(f'{s} t_rel / r_rel' for s in names), f'NEES {" / ".join(names)}',
            f'standstill drift {" / ".join(names)} (m)']
    rows = []
    for label, values in [*variants.items(), *((METHOD_NAMES[k].removeprefix('baseline: '), v)
                                               for k, v in baselines.items())]:
        rows.append([label, *(f'{_cell(values[s]["t_rel"])} / {_cell(values[s]["r_rel"])}' for s in names),
                     _slash(values, 'nees', names), _slash(values, 'standstill_drift_m', names)])
    return _table(head, rows)


VIO_RUNS = {  # label -> JSON of one vift_eval --checkpoint run on the same rendered root
    'fused VIO `vio-ekf-rendered` (inertial filter + network speed + road plane)': 'vio_05_s11/vio-ekf-rendered.json',
    'VIFT network VIO `vio-rendered`': 'vio_05_s11/vio-rendered.json',
    'inertial filter `inertial` (IMU only)': 'vio_05_s11/inertial.json',
}


def _vio_summary(data: Loaded) -> str:
    return fusion_table({label: data[source] for label, source in VIO_RUNS.items()})


def _vio_test(data: Loaded) -> str:
    keys = ('t_rel', 'r_rel', 'ate', 'nees', 'nees_pose')
    runs = [(label, data[source]['sequences']) for label, source in VIO_RUNS.items()]
    first = data[next(iter(VIO_RUNS.values()))]
    runs += [(METHOD_NAMES[k], v) for k, v in first.get('baselines', {}).items()]
    names = list(runs[0][1])
    rows = [[label, s, *(values[s].get(k) for k in keys)] for label, values in runs for s in names]
    return _table(['method', 'sequence', *(HEADERS[k] for k in keys)], rows)


def _checkpoints(data: Loaded) -> str:
    head = ['model', 'stage', 'data', 'epochs', 'selected epoch (by)', 'val t_rel (%)', 'val r_rel (°/100 m)',
            'packaged as']
    rows = []
    for name, stages in data['checkpoints.json'].items():
        for stage in stages:
            rows.append([f'`{name}`', stage['stage'], stage['data'], stage['epochs'],
                         f'{stage["selected_epoch"]} ({stage["selected_by"]})', stage['val_t_rel'],
                         stage['val_r_rel'], stage['storage']])
    return _table(head, rows)


def _real_snippets(data: Loaded) -> str:
    """What ``vift_eval --real-snippets`` prints."""
    return snippet_table(data['real_snippets.json'])


def _machine_and_models(doc: dict) -> str:
    """The machine line and the per-model table that ``vift_bench`` prints, of one run."""
    return f"Machine: {machine_line(doc['machine'])}.\n\n" + '\n'.join(models_table(doc['models'])) + '\n'


def _speed(data: Loaded) -> str:
    return _machine_and_models(data['bench_quick.json'])


def _node_time(data: Loaded) -> str:
    """Where a lockstep frame's time goes, per model and precision of the committed run: the engine alone, the
    engine's push inside the node, the image's callback to its odometry published, the replay's image publish to its
    odometry received, and the whole lockstep cycle (1 / node frames/s)."""
    head = ['model', 'precision', 'engine push (ms)', 'push in the node (ms)', 'image callback -> odometry published',
            'image published -> odometry received', 'lockstep cycle', 'node vs engine']
    rows = []
    for name, precisions in data['bench_quick.json']['models'].items():
        for requested, entry in precisions.items():
            if not isinstance(entry, dict) or 'skipped' in entry or not entry.get('node_fps'):
                continue
            rows.append([name, requested, entry['push_ms']['median'], entry.get('node_push_ms'),
                         entry.get('node_receipt_to_publish_ms'), entry['node_latency_ms']['p50'],
                         1e3 / entry['node_fps'], entry['node_vs_engine']])
    return _table(head, rows) + '\nMedians (ms); inside the node over its last 100 frames.\n'


def _speed_avx2(data: Loaded) -> str:
    """The same figures on this CPU limited to AVX2 (``vift_bench`` under ONEDNN_MAX_CPU_ISA, OV_CPU_MAX_ISA and
    MKL_ENABLE_INSTRUCTIONS = AVX2), and the int8 encoder target judged there."""
    doc = data['bench_avx2.json']
    fp32, int8 = _measured(doc, 'random', 'fp32'), _measured(doc, 'random', 'int8')
    text = _machine_and_models(doc)
    if fp32 and int8 and int8['precision'] == 'int8':
        ratio = int8['encoder_ms']['median'] / fp32['encoder_ms']['median']
        text += (f"\nPaper size on AVX2 code paths: int8 encoder time {ratio:.2f} x fp32 (target <= 0.5: "
                 f"{'met' if ratio <= 0.5 else '**missed**'}).")
    realtime = data['bench_realtime_avx2.json'].get('realtime')
    if realtime:
        fraction = realtime['model_fraction']
        text += (f" A 10 Hz camera + IMU at rate 1 into the node ({realtime['model']}, {realtime['precision']}): the "
                 f"model's own odometry for {100 * fraction:.0f} % of the frames (target >= 95 %: "
                 f"{'met' if fraction >= 0.95 else '**missed**'}).")
    return text + '\n'


def _soak(data: Loaded) -> str:
    """One row per ``tools/soak.py`` run."""
    head = ['model', 'stream', 'frames', 'answered', 'window restarts', 'drops', 'RSS after warm-up (MiB)',
            'RSS at the end (MiB)', 'RSS growth (%)', 'growth over the second half (%)', 'node frames/s', 'CPU']
    rows = []
    for doc in data.values():
        drops = sum((doc['node_counts'] or {}).get('drops', {}).values()) if doc['node_counts'] else None
        flags = ', '.join(name for name, present in doc['machine']['flags'].items() if present)
        rows.append([f"`{doc['model']}` {doc['precision']}", doc['stream'], doc['frames'], doc['answered'],
                     doc['window_restarts'], drops, doc['rss_warm_mb'], doc['rss_end_mb'], doc['rss_growth_pct'],
                     doc['rss_growth_second_half_pct'], doc['node_fps'],
                     f"{doc['machine']['cpu']} ({flags}), {doc['machine']['cpu_count']} cores"])
    return _table(head, rows)


INT8_RUNS = ('vio-rendered', 'vio-ekf-rendered')  # the trained lite networks: fp32 and int8 runs on one world


def _int8_accuracy(data: Loaded) -> str:
    """int8 against fp32 per trained lite network on the unseen rendered world (target: t_rel within 0.2 points)."""
    head = ['model', 't_rel fp32 (%)', 't_rel int8 (%)', 'difference (points)', 'r_rel fp32', 'r_rel int8',
            'ATE fp32 (m)', 'ATE int8 (m)', 'within 0.2 points']
    rows = []
    for model in INT8_RUNS:
        fp32 = data[f'vio_05_s11/{model}.json']['sequences']['05']
        int8 = data[f'vio_05_s11_int8/{model}.json']['sequences']['05']
        delta = int8['t_rel'] - fp32['t_rel']
        rows.append([f'`{model}`', fp32['t_rel'], int8['t_rel'], delta, fp32['r_rel'], int8['r_rel'], fp32['ate'],
                     int8['ate'], 'met' if abs(delta) <= 0.2 else '**missed**'])
    return _table(head, rows)


def _int8_agreement(data: Loaded) -> str:
    """``tools/precision_agreement.py``: per model, the reduced precision's latent and per-frame pose against fp32."""
    doc = data['int8_agreement.json']
    head = ['model', 'input (h x w)', 'precision', 'frames', 'latent relative error (median / max)',
            'latent cosine (min)', 'translation error per frame, max (mm)', 'rotation error per frame, max (deg)',
            'fp32 motion per frame (m)']
    rows = [[f'`{name}`', '{} x {}'.format(*r['image_size']), r['precision'], r['frames'],
             f"{r['latent_relative_error']['median']:.4f} / {r['latent_relative_error']['max']:.4f}",
             f"{r['latent_cosine']['min']:.5f}", f"{1e3 * r['translation_m']['max']:.2f}",
             f"{r['rotation_deg']['max']:.4f}", r['translation_per_frame_fp32_m']] for name, r in doc['models'].items()]
    return _table(head, rows) + f"\nOn {doc['frames']}.\n"


def _int8_recipes(data: Loaded) -> str:
    """``tools/precision_agreement.py --recipe-study``: per model and int8 recipe, how close int8 stays to fp32 on
    the rendered validation tails; the engine's default recipe in bold."""
    doc = data['int8_recipes.json']
    head = ['model', 'calibration', 'kept in float', 'mean abs t_rel difference int8 - fp32 (points)',
            'translation difference per frame, median / p99 (mm)']
    rows = []
    for name, result in doc['models'].items():
        for entry in result['recipes'].values():
            worlds = len(entry['seeds'])
            kept = ' and '.join(layer for layer, flag in (('first convolution', entry['float_first_convolution']),
                                                          ('head', entry['float_head'])) if flag) or 'nothing'
            calibration = f'{worlds} world{"s" * (worlds > 1)} x {entry["pairs_per_world"]} pairs'
            rows.append([f'`{name}`', f'**{calibration}**' if entry['default'] else calibration,
                         f'**{kept}**' if entry['default'] else kept, entry['mean_abs_t_rel_difference'],
                         f"{1e3 * entry['translation_difference_m']['median']:.2f} / "
                         f"{1e3 * entry['translation_difference_m']['p99']:.2f}"])
    return _table(head, rows)


def _measured(doc: dict, model: str, precision: str) -> dict | None:
    entry = doc['models'].get(model, {}).get(precision)
    return None if entry is None or 'skipped' in entry else entry


def _verdict(value: float | None, met: bool, shown: str) -> list[str]:
    return ['not measured', 'n/a'] if value is None else [shown, 'met' if met else '**missed**']


def _speed_targets(data: Loaded) -> str:
    """The speed targets, each judged on the committed run (``n/a`` where the run or the CPU cannot show it)."""
    doc = data['bench_quick.json']
    native_bf16 = doc['machine']['auto_precision']['precision'] == 'bf16'
    fp32, bf16 = _measured(doc, 'random', 'fp32'), _measured(doc, 'random', 'bf16')
    auto = bf16 if native_bf16 else fp32
    rows = []
    if native_bf16 and fp32 and bf16:
        ratio = bf16['encoder_ms']['median'] / fp32['encoder_ms']['median']
        share = bf16['encoder_vs_peak']
        rows += [['paper size: bf16 encoder time <= 0.4 x fp32', *_verdict(ratio, ratio <= 0.4, f'{ratio:.2f}')],
                 ['paper size: bf16 encoder >= 50 % of the bf16 GEMM peak',
                  *_verdict(share, share is not None and share >= 0.5, f'{100 * share:.0f} %')]]
    else:
        rows += [['paper size: bf16 encoder time <= 0.4 x fp32', 'n/a: this CPU has no native bf16', 'n/a'],
                 ['paper size: bf16 encoder >= 50 % of the bf16 GEMM peak', 'n/a: this CPU has no native bf16',
                  'n/a']]
    int8 = _measured(doc, 'random', 'int8')
    if fp32 and int8 and int8['precision'] == 'int8':
        ratio = int8['encoder_ms']['median'] / fp32['encoder_ms']['median']
        rows.append(['paper size: int8 encoder time <= 0.5 x fp32', *_verdict(ratio, ratio <= 0.5, f'{ratio:.2f}')])
    else:
        rows.append(['paper size: int8 encoder time <= 0.5 x fp32', 'not measured', 'n/a'])
    fps = None if auto is None else auto.get('node_fps')
    rows.append([f"paper size, precision auto ({auto['precision'] if auto else 'n/a'}): >= 20 frames/s through "
                 'the node', *_verdict(fps, fps is not None and fps >= 20, f'{fps:.2f}' if fps else '')])
    for precision, entry in (('fp32', fp32), ('bf16', bf16), ('int8', int8)):
        ratio = None if entry is None else entry.get('node_vs_engine')
        rows.append([f'paper size, {precision}: node vs engine >= 0.90',
                     *_verdict(ratio, ratio is not None and ratio >= 0.9, f'{ratio:.2f}' if ratio else '')])
    vio = _measured(doc, 'vio-ekf-rendered', 'fp32')
    p95 = None if vio is None else vio['push_ms']['p95']
    rows.append(['vio-ekf-rendered (the VIO meant as default), fp32: push p95 <= 35 ms',
                 *_verdict(p95, p95 is not None and p95 <= 35, f'{p95:.1f} ms' if p95 else '')])
    ratio = None if vio is None else vio.get('node_vs_engine')
    rows.append(['vio-ekf-rendered, fp32: node vs engine >= 0.90',
                 *_verdict(ratio, ratio is not None and ratio >= 0.9, f'{ratio:.2f}' if ratio else '')])
    for model in ('vio-rendered', 'vio-ekf-rendered'):
        entry = _measured(doc, model, 'fp32')
        fps = None if entry is None else entry.get('node_fps')
        least = 30 if model == 'vio-ekf-rendered' else 10
        rows.append([f'{model}, fp32: >= {least} frames/s through the node',
                     *_verdict(fps, fps is not None and fps >= least, f'{fps:.2f}' if fps else '')])
    long_run = doc.get('long_run')
    growth = None if not long_run else long_run.get('rss_growth_pct')
    rows.append(['node RSS growth from frame 100 to the last < 5 %',
                 *_verdict(growth, growth is not None and growth < 5, f'{growth:+.1f} %' if growth is not None
                           else '')])
    realtime = data['bench_realtime.json'].get('realtime')
    fraction = None if not realtime else realtime.get('model_fraction')
    rows.append([f"real time at rate 1 (paper size, {realtime['precision'] if realtime else 'n/a'}): the model's own "
                 'odometry for >= 95 % of the frames',
                 *_verdict(fraction, fraction is not None and fraction >= 0.95,
                           f'{100 * fraction:.0f} %' if fraction is not None else '')])
    lines = ['| target | this run | verdict |', '|---|---|---|']
    lines += [f'| {target} | {value} | {verdict} |' for target, value, verdict in rows]
    return '\n'.join(lines) + '\n'


@dataclass(frozen=True)
class Table:
    """One generated table: its JSON ``sources`` (under docs/results), ``render`` and the ``command`` (Markdown)
    that writes the JSON."""

    name: str
    sources: tuple[str, ...]
    render: Callable[[Loaded], str]
    command: str


_EVAL_TEST = ('`vift_eval --checkpoint inertial --kitti-root data/kitti --sequences 05 07 10 --out out/eval_inertial '
              '--json docs/results/metrics.json` (18 s; its plots `out/eval_inertial/XX.png` are '
              '`docs/results/XX.png`)')
_VIO = ('`vift_render_kitti --kitti-root data/kitti --sequences 05 --frames 1000:2000 --seed 11 --out '
        'out/render_05_s11`, then `vift_eval --checkpoint M --kitti-root out/render_05_s11 --sequences 05 --out '
        'out/eval_M --json docs/results/vio_05_s11/M.json` for M = vio-ekf-rendered, vio-rendered (`--no-baselines`), '
        'inertial (`--no-baselines`); 2 min in all')
TABLES = {t.name: t for t in (
    Table('inertial-summary', ('metrics.json',), _inertial_summary, _EVAL_TEST),
    Table('inertial-test', ('metrics.json',), _inertial_test, _EVAL_TEST),
    Table('inertial-trainval', ('inertial_trainval.json',), _per_sequence,
          '`vift_eval --checkpoint inertial --kitti-root data/kitti --sequences 00 01 02 04 06 08 09 --no-baselines '
          '--out out/eval_inertial_trainval --json docs/results/inertial_trainval.json` (21 s)'),
    Table('inertial-variants', ('inertial_variants.json', 'metrics.json'), _variants,
          '`tools/inertial_study.py run --sequences 05 07 10 --variants fixed fixed_v0 noise fixed_stop noise_stop '
          'speed --json docs/results/inertial_variants.json` (30 s; baselines from `docs/results/metrics.json`)'),
    Table('vio-summary', tuple(VIO_RUNS.values()), _vio_summary, _VIO),
    Table('vio-test', tuple(VIO_RUNS.values()), _vio_test, _VIO),
    Table('real-snippets', ('real_snippets.json',), _real_snippets,
          '`vift_eval --real-snippets --json docs/results/real_snippets.json` (10 s)'),
    Table('speed', ('bench_quick.json',), _speed,
          '`vift_bench --quick --json docs/results/bench_quick.json` (about 7 min on 2 cores)'),
    Table('node-time', ('bench_quick.json',), _node_time,
          '`vift_bench --quick --json docs/results/bench_quick.json` (about 7 min on 2 cores)'),
    Table('speed-avx2', ('bench_avx2.json', 'bench_realtime_avx2.json'), _speed_avx2,
          '`OV_CPU_MAX_ISA=AVX2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 vift_bench --quick '
          '--encoder-repeats 20 --models random vio-ekf-rendered --precision fp32 int8 --no-variants '
          '--no-precision-table --json docs/results/bench_avx2.json` (5 min) and, under the same limits, `vift_bench '
          '--models random --precision int8 --no-node --no-variants --no-precision-table --realtime 60 --long-frames 0 '
          '--long-model random --long-precision int8 --json docs/results/bench_realtime_avx2.json` (3 min)'),
    Table('speed-targets', ('bench_quick.json', 'bench_realtime.json'), _speed_targets,
          '`vift_bench --quick --json docs/results/bench_quick.json` (no long run: its target says "not measured"; '
          '`vift_bench --json` runs it) and `vift_bench --models random --precision int8 --no-node --no-variants '
          '--realtime 60 --long-frames 0 --long-model random --long-precision int8 --json '
          'docs/results/bench_realtime.json` (a 10 Hz rendered camera + IMU at rate 1; 2 min)'),
    Table('soak', ('soak.json', 'soak_vio.json'), _soak,
          '`tools/soak.py --json docs/results/soak.json` (20 s) and `vift_render_kitti --kitti-root data/kitti '
          '--sequences 05 --frames 1000:2000 --seed 11 --out out/render_05_s11`, then `tools/soak.py --model '
          'vio-ekf-rendered --kitti-root out/render_05_s11 --camera image_2 --work out/soak_vio --json '
          'docs/results/soak_vio.json` (3 min)'),
    Table('int8-accuracy', tuple(f'vio_05_s11{suffix}/{m}.json' for m in INT8_RUNS for suffix in ('', '_int8')),
          _int8_accuracy,
          f'{_VIO} (fp32), and the same `vift_eval` with `--precision int8 --json '
          'docs/results/vio_05_s11_int8/M.json` for M = vio-rendered, vio-ekf-rendered (int8)'),
    Table('int8-agreement', ('int8_agreement.json',), _int8_agreement,
          '`tools/precision_agreement.py --json docs/results/int8_agreement.json` (15 s)'),
    Table('int8-recipes', ('int8_recipes.json',), _int8_recipes,
          '`tools/precision_agreement.py --recipe-study out/val_s7/00:00 out/val_s7/02:02 out/val_s7/08:08 '
          'out/val_s7/09:09 --models vio-rendered --json docs/results/int8_recipes.json` (3 min)'),
    Table('checkpoints', ('checkpoints.json',), _checkpoints,
          '`tools/docs_tables.py --export-checkpoints` (from the packaged checkpoints\' metadata)'),
)}


def load_sources(table: Table, root: Path = REPO) -> Loaded:
    return {source: json.loads((root / RESULTS / source).read_text()) for source in table.sources}


def render_block(name: str, root: Path = REPO) -> str:
    """What lies between the markers of table ``name``: the table, then the line naming its JSON and command."""
    table = TABLES[name]
    return (f'{table.render(load_sources(table, root))}\nGenerated from {source_names(table)}, '
            f'written by {table.command}.\n')


def source_names(table: Table) -> str:
    """The table's JSON files in Markdown; several in one folder as ``folder/*.json``."""
    folders = {Path(s).parent for s in table.sources}
    if len(table.sources) > 1 and len(folders) == 1 and folders != {Path('.')}:
        return f'`{RESULTS / folders.pop() / "*.json"}`'
    return ' and '.join(f'`{RESULTS / s}`' for s in table.sources)


# ------------------------------------------------------------------------------------------------- the pages
@dataclass(frozen=True)
class Marked:
    """One marked table in a page: its name and the character span of its content."""

    name: str
    start: int
    end: int


def marked_tables(text: str, where: str = 'page') -> list[Marked]:
    """The marked tables of ``text``, in order; a marker without its pair or an unknown name is a ValueError."""
    found, open_name, start = [], None, 0
    for match in MARKER.finditer(text):
        name, edge = match.groups()
        if name not in TABLES:
            raise ValueError(f'{where}: unknown table {name!r} (known: {", ".join(TABLES)})')
        if edge == 'begin':
            if open_name is not None:
                raise ValueError(f'{where}: table {name!r} begins inside table {open_name!r}')
            open_name, start = name, match.end() + 1
        else:
            if open_name != name:
                raise ValueError(f'{where}: "table:{name} end" without its begin')
            found.append(Marked(name, start, match.start()))
            open_name = None
    if open_name is not None:
        raise ValueError(f'{where}: table {open_name!r} has no end marker')
    return found


def _relative(page: Path, root: Path) -> str:
    return str(page.relative_to(root))


def stale(root: Path = REPO) -> list[str]:
    """``'PAGE: NAME'`` for every marked table whose text differs from what its JSON renders."""
    out = []
    for page in pages(root):
        text = page.read_text()
        for marked in marked_tables(text, _relative(page, root)):
            if text[marked.start:marked.end] != render_block(marked.name, root):
                out.append(f'{_relative(page, root)}: {marked.name}')
    return out


def rewrite(root: Path = REPO) -> list[str]:
    """Render every marked table in place; returns the ``'PAGE: NAME'`` that changed."""
    changed = []
    for page in pages(root):
        text = page.read_text()
        parts, last = [], 0
        for marked in marked_tables(text, _relative(page, root)):
            block = render_block(marked.name, root)
            if text[marked.start:marked.end] != block:
                changed.append(f'{_relative(page, root)}: {marked.name}')
            parts += [text[last:marked.start], block]
            last = marked.end
        new = ''.join(parts) + text[last:]
        if new != text:
            page.write_text(new)
    return changed


FIGURE_HEADER = re.compile(r't_rel|r_rel|\bATE\b|NEES|\bms\b|frames/s|GFLOP|speed-up|RSS|latency|\(%\)', re.I)
NUMBER_CELL = re.compile(r'^\**-?\d+(\.\d+)?\s*(%|x|ms|m|s)?\**$')


def _tables_outside_markers(text: str) -> list[tuple[int, list[str]]]:
    """(line number, lines) of every Markdown table outside code blocks and outside table markers."""
    spans = [(m.start, m.end) for m in marked_tables(text)]
    found, block, fence, offset = [], [], False, 0
    for number, line in enumerate(text.splitlines(keepends=True), 1):
        inside = any(a <= offset < b for a, b in spans)
        offset += len(line)
        if line.startswith('```'):
            fence = not fence
        if not fence and not inside and line.startswith('|'):
            block.append(line.rstrip('\n'))
            continue
        if block:
            found.append((number - len(block), block))
        block = []
    if block:
        found.append((number - len(block) + 1, block))
    return found


def is_figure_table(lines: list[str]) -> bool:
    """A table of measured figures: a header naming a measured quantity, or mostly bare numbers in its body."""
    if FIGURE_HEADER.search(lines[0]):
        return True
    cells = [c.strip() for row in lines[2:] for c in row.strip('|').split('|')]
    return bool(cells) and sum(bool(NUMBER_CELL.match(c)) for c in cells) >= 0.4 * len(cells)


def unmarked_figure_tables(root: Path = REPO) -> list[str]:
    """``'PAGE:LINE: header'`` of every table of figures that no marker generates."""
    out = []
    for page in pages(root):
        for line, lines in _tables_outside_markers(page.read_text()):
            if is_figure_table(lines):
                out.append(f'{_relative(page, root)}:{line}: {lines[0]}')
    return out


# ------------------------------------------------------------------------------------------------- checkpoints
def _stage(meta: dict[str, Any], data: str, storage: str | None) -> dict[str, Any]:
    config = meta['train_config']
    stage = {'inertial': 'inertial branch, end to end', 'pairs': '1: encoders on frame pairs',
             'latent': '2: pose transformer on cached latents'}.get(config['mode'], config['mode'])
    if config['mode'] != 'inertial' and not config.get('use_imu', True):
        stage += ' (visual only)'
    if config.get('qat'):
        stage += f', {config["qat"]} QAT'
    return {'stage': stage, 'mode': config['mode'], 'data': data, 'epochs': config['epochs'],
            'selected_epoch': meta['best_epoch'] + 1, 'selected_by': meta['selected_by'],
            'val_t_rel': meta['val']['val_t_rel'], 'val_r_rel': meta['val']['val_r_rel'],
            'storage': storage}


def _worlds(seeds: Any) -> str:
    seeds = seeds if isinstance(seeds, list) else [seeds]
    return 'rendered, world' + ('s ' if len(seeds) > 1 else ' ') + ' and '.join(str(s) for s in seeds)


def export_checkpoints() -> dict[str, list[dict[str, Any]]]:
    """The training figures of the packaged networks, as their metadata stores them (no paths: the runs' folders
    belong to the machine that trained them). ``selected_epoch`` counts from 1; ``storage`` is the packaged file's
    (``None`` for a first stage, which ships only inside the second)."""
    from vift_ros.checkpoints import load_model

    out: dict[str, list[dict[str, Any]]] = {}
    meta = load_model('vift-inertial').metadata
    out['vift-inertial'] = [_stage(meta, 'real KITTI IMU', meta.get('storage', 'fp32'))]
    meta = load_model('vio-rendered').metadata
    worlds = _worlds(meta['render_seed'])
    out['vio-rendered'] = [_stage(meta['encoder_metadata'], worlds, None), _stage(meta, worlds, meta['storage'])]
    fused = load_model('vio-ekf-rendered')
    meta, worlds = fused.visual.metadata, _worlds(fused.metadata['render_seed'])
    out['vio-ekf-rendered'] = [_stage(meta['encoder_metadata'], worlds, None), _stage(meta, worlds, meta['storage'])]
    return out


def write_checkpoints(root: Path = REPO) -> Path:
    path = root / RESULTS / 'checkpoints.json'
    path.write_text(json.dumps(export_checkpoints(), indent=1) + '\n')
    return path


__all__ = ['TABLES', 'Table', 'export_checkpoints', 'is_figure_table', 'marked_tables', 'pages', 'render_block',
           'rewrite', 'source_names', 'stale', 'unmarked_figure_tables', 'write_checkpoints']
