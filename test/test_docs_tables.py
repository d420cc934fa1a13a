"""Every table of measured figures in README.md, docs/*.md and the model card is generated from the JSON committed
under docs/results/ (analysis/docs_tables.py; `tools/docs_tables.py` regenerates them all): the pages equal what the
JSON renders, no table of figures sits outside the markers, and the JSON agrees with the packaged checkpoints."""
from __future__ import annotations

import fnmatch
import importlib.util
import json
import re
import shutil
from pathlib import Path

import pytest

from analysis.docs_tables import (
    CARD,
    RESULTS,
    TABLES,
    VIO_RUNS,
    export_checkpoints,
    marked_tables,
    pages,
    render_block,
    rewrite,
    source_names,
    stale,
    unmarked_figure_tables,
)

REPO = Path(__file__).resolve().parents[1]
MACHINE_PATH = re.compile(r'(?<![\w.])/(?:work|tmp|home|root|data|mnt)/')


def _cli():
    spec = importlib.util.spec_from_file_location('docs_tables_cli', REPO / 'tools' / 'docs_tables.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    """The pages and docs/results of this checkout, in a scratch root."""
    shutil.copy(REPO / 'README.md', tmp_path / 'README.md')
    (tmp_path / 'docs').mkdir()
    for page in (REPO / 'docs').glob('*.md'):
        shutil.copy(page, tmp_path / 'docs' / page.name)
    shutil.copytree(REPO / RESULTS, tmp_path / RESULTS, ignore=shutil.ignore_patterns('*.png'))
    (tmp_path / CARD).parent.mkdir(parents=True)
    shutil.copy(REPO / CARD, tmp_path / CARD)
    return tmp_path


def test_every_marked_table_equals_what_its_json_renders() -> None:
    assert stale() == [], 'stale tables: run tools/docs_tables.py'


def test_no_table_of_figures_outside_the_markers() -> None:
    assert unmarked_figure_tables() == [], 'tables of figures pasted by hand: generate them from docs/results JSON'


def test_every_table_is_placed_and_the_pages_with_figures_have_theirs() -> None:
    placed = {page.relative_to(REPO).as_posix(): {m.name for m in marked_tables(page.read_text(), page.name)}
              for page in pages()}
    assert set().union(*placed.values()) == set(TABLES)
    assert {'inertial-summary', 'vio-summary'} <= placed['README.md']
    assert {'inertial-test', 'inertial-trainval', 'inertial-variants', 'vio-test'} <= placed['docs/results.md']
    assert 'checkpoints' in placed['docs/training.md']
    assert {'inertial-variants', 'vio-test'} <= placed[CARD.as_posix()]


def test_each_generated_table_names_its_json_and_the_command_behind_it() -> None:
    for name, table in TABLES.items():
        last = render_block(name).rstrip('\n').splitlines()[-1]
        assert last.startswith(f'Generated from {source_names(table)}, written by `'), name
        named = [Path(p) for p in re.findall(r'`(docs/results/[^`]+)`', source_names(table))]
        for source in table.sources:
            assert (REPO / RESULTS / source).is_file(), (name, source)
            assert any(fnmatch.fnmatch(str(RESULTS / source), str(p)) for p in named), (name, source)


def test_a_changed_figure_is_stale_and_named_by_check(copy: Path, capsys) -> None:
    page = copy / 'docs' / 'results.md'
    text = page.read_text()
    marked = next(m for m in marked_tables(text) if m.name == 'inertial-test')
    body = text[marked.start:marked.end]
    page.write_text(text[:marked.start] + body.replace('3.13', '2.13', 1) + text[marked.end:])
    assert stale(copy) == ['docs/results.md: inertial-test']
    cli = _cli()
    assert cli.main(['--check', '--root', str(copy)]) == 1
    assert 'stale: docs/results.md: inertial-test' in capsys.readouterr().err
    assert cli.main(['--root', str(copy)]) == 0  # rewrite
    assert page.read_text() == text and cli.main(['--check', '--root', str(copy)]) == 0


def test_a_changed_json_makes_its_tables_stale(copy: Path) -> None:
    path = copy / RESULTS / 'inertial_trainval.json'
    metrics = json.loads(path.read_text())
    metrics['sequences']['00']['t_rel'] += 1.0
    path.write_text(json.dumps(metrics))
    assert stale(copy) == ['docs/results.md: inertial-trainval']
    assert rewrite(copy) == ['docs/results.md: inertial-trainval'] and stale(copy) == []


def test_a_pasted_table_of_figures_is_found(copy: Path) -> None:
    page = copy / 'docs' / 'speed.md'
    page.write_text(page.read_text() + '\n| model | engine frames/s |\n|---|---|\n| random | 9.3 |\n')
    found = unmarked_figure_tables(copy)
    assert len(found) == 1 and found[0].startswith('docs/speed.md:') and 'frames/s' in found[0]
    page.write_text(page.read_text() + '\n| run | a | b |\n|---|---|---|\n| x | 1.25 | 3 % |\n')  # no keyword
    assert len(unmarked_figure_tables(copy)) == 2


def test_markers_must_pair_and_name_a_known_table() -> None:
    with pytest.raises(ValueError, match='unknown table'):
        marked_tables('<!-- table:nope begin -->\n<!-- table:nope end -->\n')
    with pytest.raises(ValueError, match='no end marker'):
        marked_tables('<!-- table:checkpoints begin -->\n')
    with pytest.raises(ValueError, match='without its begin'):
        marked_tables('<!-- table:checkpoints end -->\n')


def test_the_json_agrees_with_the_packaged_checkpoints() -> None:
    import torch

    from vift_ros.checkpoints import default_model_path
    metrics = json.loads((REPO / RESULTS / 'metrics.json').read_text())
    stored = torch.load(default_model_path('inertial'), weights_only=True)['metadata']['test']
    for key in ('sequences', 'offline_sequences', 'baselines', 'engine', 'imu_time_offset_s'):
        assert metrics[key] == stored[key], key
    assert json.loads((REPO / RESULTS / 'checkpoints.json').read_text()) == export_checkpoints(), \
        'run tools/docs_tables.py --export-checkpoints'


def test_the_vio_runs_share_one_rendered_root() -> None:
    runs = [json.loads((REPO / RESULTS / source).read_text()) for source in VIO_RUNS.values()]
    assert len({r['kitti_root'] for r in runs}) == 1 and not Path(runs[0]['kitti_root']).is_absolute()
    assert len({tuple(r['sequences']) for r in runs}) == 1
    assert [r['checkpoint'] for r in runs] == [Path(s).stem for s in VIO_RUNS.values()]


def test_pages_name_no_machine_path() -> None:
    for page in pages():
        for number, line in enumerate(page.read_text().splitlines(), 1):
            assert not MACHINE_PATH.search(line), f'{page.relative_to(REPO)}:{number}: {line.strip()}'
    for path in (REPO / RESULTS).glob('**/*.json'):
        assert not MACHINE_PATH.search(path.read_text()), path.relative_to(REPO)
