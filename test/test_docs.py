"""README.md and docs/*.md: the README stays short, every relative link (and its #anchor) resolves, and every command
of their shell code blocks runs as written: each console script exists and accepts the options used (README: the
whole command line parses; docs: every option is one of the tool's), `make` targets exist, `ros2 run` / `ros2 launch`
name this package's executables, launch file and arguments, `-p name:=value` names a node parameter of the right type.
In-process argparse, no subprocess: seconds."""
from __future__ import annotations

import ast
import importlib
import re
import shlex
import unicodedata
from pathlib import Path

import pytest
import yaml

from vift_ros.ros.node import parameter_table

REPO = Path(__file__).resolve().parents[1]
README = REPO / 'README.md'
PAGES = [README, *sorted((REPO / 'docs').glob('*.md'))]
README_LIMIT = 10 * 1024

# Commands of other software the pages show (install steps, ROS tools): not ours to check.
EXTERNAL = {'sudo', 'apt', 'rosdep', 'mkdir', 'cd', 'git', 'source', 'touch', 'pip', 'evo_traj', 'export'}
EXTERNAL_PREFIXES = (('python3', '-m', 'venv'), ('python', '-m', 'colcon'), ('ros2', 'bag'))


def _console_scripts() -> dict[str, str]:
    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'entry_points':
            entries = ast.literal_eval(node.value)['console_scripts']
            return {name: target.split(':')[0] for name, target in (e.replace(' ', '').split('=') for e in entries)}
    raise AssertionError('setup.py has no entry_points')


SCRIPTS = _console_scripts()


def _code_blocks(text: str) -> list[str]:
    return re.findall(r'^```(?:bash|sh|shell|console)\n(.*?)^```', text, flags=re.M | re.S)


def _commands(block: str) -> list[str]:
    """The commands of a shell block: continuation lines joined, comments dropped, split at `&&`, `;` and `&`."""
    block = block.replace('\\\n', ' ')
    commands = []
    for line in block.splitlines():
        line = re.sub(r'(^|\s)#.*$', '', line).strip()
        commands += [c.strip() for c in re.split(r'\s(?:&&|;|&)(?:\s|$)|\s&$', line) if c.strip()]
    return commands


def _all_commands(page: Path) -> list[str]:
    return [c for block in _code_blocks(page.read_text()) for c in _commands(block)]


def _parser(script: str):
    module = importlib.import_module(SCRIPTS[script])
    assert hasattr(module, 'build_parser'), f'{script}: {SCRIPTS[script]} has no build_parser()'
    return module, module.build_parser()


def _check_node_args(words: list[str], where: str) -> None:
    """vift_node: nothing but --ros-args (-p name:=value with a declared parameter of the right type, --params-file of
    a shipped file)."""
    params = {name: default for name, default, _ in parameter_table()} | {'use_sim_time': False}
    if not words:
        return
    assert words[0] in ('--ros-args', '--help', '-h'), f'{where}: vift_node takes only --ros-args: {words}'
    it = iter(words[1:])
    for word in it:
        if word == '-p':
            name, sep, value = next(it).partition(':=')
            assert sep and name in params, f'{where}: -p {name}: not a vift_node parameter'
            default, parsed = params[name], yaml.safe_load(value)
            if isinstance(default, bool):
                assert isinstance(parsed, bool), f'{where}: -p {name}:={value} is not a bool'
            elif isinstance(default, (int, float)):
                assert isinstance(parsed, (int, float)) and not isinstance(parsed, bool), f'{where}: {name}:={value}'
                assert isinstance(default, float) or isinstance(parsed, int), f'{where}: {name}:={value} not an int'
            elif isinstance(default, list):
                assert isinstance(parsed, list) and len(parsed) == len(default), f'{where}: {name}:={value}'
        elif word == '--params-file':
            path = next(it)
            assert (REPO / path.removeprefix('src/vift_ros/')).is_file(), f'{where}: --params-file {path}'
        else:
            raise AssertionError(f'{where}: unexpected ROS argument {word!r}')


def _check_script(script: str, args: list[str], where: str, exact: bool) -> None:
    """``exact``: the whole command line parses as written (the README's runnable commands); otherwise (reference
    pages, with placeholders such as `[--align none|se3|sim3|7dof]`) every --option is one of the tool's."""
    assert script in SCRIPTS, f'{where}: {script} is not a console script of setup.py'
    if script == 'vift_node':
        _check_node_args(args, where)
        return
    module, parser = _parser(script)
    if not exact:
        options = {o for word in args for o in re.findall(r'(?<![\w-])(--[a-z][a-z0-9-]*)', word)}
        unknown = options - set(parser._option_string_actions)
        assert not unknown, f'{where}: {script} has no option {sorted(unknown)}'
        return
    try:
        parsed = parser.parse_args(args)
    except SystemExit as exc:  # argparse's error exit
        raise AssertionError(f'{where}: {script} refuses {args}') from exc
    for checker in ('_unused_options', '_ignored'):  # the tools' own post-parse refusals
        if hasattr(module, checker):
            assert not getattr(module, checker)(parser, parsed), f'{where}: {script} refuses {args}'


def _makefile_targets() -> set[str]:
    return set(re.findall(r'^([A-Za-z][\w.-]*):', (REPO / 'Makefile').read_text(), flags=re.M))


def _launch_arguments(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', None) == 'ARGUMENTS':
            return set(ast.literal_eval(node.value))
    raise AssertionError(f'{path}: no ARGUMENTS tuple')


def check_command(command: str, where: str, exact: bool) -> None:
    words = shlex.split(command)
    if words[0] in EXTERNAL or any(tuple(words[:len(p)]) == p for p in EXTERNAL_PREFIXES):
        return
    if words[0] == 'make':
        missing = set(words[1:]) - _makefile_targets()
        assert not missing, f'{where}: no Makefile target {sorted(missing)}'
    elif words[:3] == ['ros2', 'run', 'vift_ros']:
        _check_script(words[3], words[4:], where, exact)
    elif words[:3] == ['ros2', 'launch', 'vift_ros']:
        launch = REPO / 'launch' / words[3]
        assert launch.is_file(), f'{where}: no launch/{words[3]}'
        names = {w.partition(':=')[0] for w in words[4:]}
        assert names <= _launch_arguments(launch), f'{where}: undeclared launch arguments {names}'
    elif words[0] == 'torchrun':
        module = words[words.index('-m') + 1]
        script = next(name for name, target in SCRIPTS.items() if target == module)
        _check_script(script, words[words.index('-m') + 2:], where, exact=False)
    elif words[0].startswith('tools/'):
        assert (REPO / words[0]).is_file(), f'{where}: no {words[0]}'
    else:
        _check_script(words[0], words[1:], where, exact)


def _where(page: Path, command: str) -> str:
    return f'{page.relative_to(REPO)}: {command}'


def test_readme_stays_short() -> None:
    size = len(README.read_bytes())
    assert size < README_LIMIT, f'README.md is {size} bytes; move reference material to docs/'


def test_readme_commands_run_as_written() -> None:
    commands = _all_commands(README)
    assert commands[:2] == ['make demo', 'make test']  # the first screen
    for name in ('vift_kitti_to_bag', 'vift_node', 'vift_replay', 'vift_record', 'vift_eval'):  # the quick start
        assert any(shlex.split(c)[0] == name for c in commands), name
    for command in commands:
        check_command(command, _where(README, command), exact=True)


@pytest.mark.parametrize('page', [p for p in PAGES if p != README], ids=lambda p: p.name)
def test_docs_commands_name_real_tools_and_options(page: Path) -> None:
    for command in _all_commands(page):
        check_command(command, _where(page, command), exact=False)
    # inline usage lines in the prose, e.g. `vift_record --topic /odom --out FILE ...`
    prose = re.sub(r'^```.*?^```', '', page.read_text(), flags=re.M | re.S)
    for span in re.findall(r'`([^`]+)`', prose):
        words = span.split()
        if words[0] in SCRIPTS and len(words) > 1 and words[0] != 'vift_node':
            _check_script(words[0], words[1:], _where(page, span), exact=False)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = unicodedata.normalize('NFC', heading.strip().lower())
    return re.sub(r'[^\w\- ]', '', text).replace(' ', '-')


def _anchors(page: Path) -> set[str]:
    text = re.sub(r'^```.*?^```', '', page.read_text(), flags=re.M | re.S)
    return {_slug(h) for h in re.findall(r'^#{1,6} (.+)$', text, flags=re.M)}


@pytest.mark.parametrize('page', PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page: Path) -> None:
    text = re.sub(r'^```.*?^```', '', page.read_text(), flags=re.M | re.S)
    links = re.findall(r'\]\(([^)\s]+)\)', text)
    assert links or page.name in ('ARCHITECTURE.md', 'conventions.md'), f'{page.name} links nowhere'
    for link in links:
        if re.match(r'[a-z]+:', link):  # http(s):, mailto:
            continue
        path, _, anchor = link.partition('#')
        target = (page.parent / path).resolve() if path else page
        assert target.is_file(), f'{page.name}: link {link} -> {target} does not exist'
        if anchor and target.suffix == '.md':
            assert anchor in _anchors(target), f'{page.name}: link {link}: no heading #{anchor} in {target.name}'


def test_readme_links_every_docs_page() -> None:
    text = README.read_text()
    for page in PAGES[1:]:
        assert f'(docs/{page.name})' in text, page.name


def test_training_page_shows_the_command_that_made_vift_inertial() -> None:
    import torch

    from vift_ros.checkpoints import default_model_path
    meta = torch.load(default_model_path('vift-inertial'), weights_only=True)['metadata']
    commands = _all_commands(REPO / 'docs' / 'training.md')
    assert ' '.join(meta['training_command'].split()) in [' '.join(c.split()) for c in commands]
