"""The `colcon build` / `ros2 run` layout (with the packaged model), the console scripts, the launch file, and the
figures that the model card and the README quote from the packaged checkpoint."""
from __future__ import annotations

import ast
import os
import py_compile
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from vift_ros.checkpoints import default_model_path, save_checkpoint
from vift_ros.eval.evaluate import format_tables
from vift_ros.model import VIFT, VIFTConfig
from vift_ros.processes import console_script, isolated_ros_env, start_logged, stop, wait_for_log
from vift_ros.ros.log_lines import NODE_READY
from vift_ros.ros.node import parameter_table

PACKAGE_FILES = ('setup.py', 'setup.cfg', 'package.xml', 'resource', 'vift_ros', 'launch', 'config')


def _console_scripts(repo_root: Path) -> dict[str, str]:
    """``name -> module:function`` of setup.py's console_scripts, read with ast (setup.py is not run)."""
    tree = ast.parse((repo_root / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'entry_points':
            scripts = ast.literal_eval(node.value)['console_scripts']
            return dict(entry.replace(' ', '').split('=') for entry in scripts)
    raise AssertionError('setup.py has no entry_points')


@pytest.fixture(scope='module')
def colcon_install(repo_root, tmp_path_factory) -> Path:
    """`colcon build` of a copy of the package (packaged model included) in a temporary workspace; returns the
    install base. colcon runs on this interpreter (`python -m colcon`, as docs/install.md's full install does), so the
    installed console scripts start with it."""
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'vift_ros'
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__')
    for name in PACKAGE_FILES:
        path = repo_root / name
        (shutil.copytree(path, src / name, ignore=ignore) if path.is_dir() else shutil.copy2(path, src / name))
    result = subprocess.run([sys.executable, '-m', 'colcon', 'build', '--base-paths', 'src', '--build-base', 'build',
                             '--install-base', 'install'], cwd=ws, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return ws / 'install'


def _installed_env(install: Path) -> dict[str, str]:
    """What `source install/setup.bash` adds for this package: its ament prefix and site-packages, in front of the
    underlay's (an apt ROS's /opt/ros/jazzy, where there is one)."""
    prefix = install / 'vift_ros'
    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / 'site-packages'

    def prepend(name: str, value: Path) -> str:
        return os.pathsep.join([str(value)] + [p for p in os.environ.get(name, '').split(os.pathsep) if p])

    return {**os.environ, 'AMENT_PREFIX_PATH': prepend('AMENT_PREFIX_PATH', prefix),
            'PYTHONPATH': prepend('PYTHONPATH', site), 'PYTHONUNBUFFERED': '1'}


def _installed_site(install: Path) -> Path:
    return install / 'vift_ros' / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / 'site-packages'


def test_colcon_install_tree_has_the_ament_layout(colcon_install) -> None:
    prefix = colcon_install / 'vift_ros'
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'vift_ros').is_file()
    for name in ('package.xml', 'launch/vift.launch.py', 'config/vift.yaml', 'config/fastdds.xml'):
        assert (prefix / 'share' / 'vift_ros' / name).is_file(), name
    # the demo's and the bench's DDS profile, beside the code that points Fast DDS at it
    assert (_installed_site(colcon_install) / 'vift_ros' / 'fastdds.xml').is_file()
    for exe in ('vift_node', 'vift_replay', 'vift_record', 'vift_eval', 'vift_kitti_to_bag', 'vift_render_kitti'):
        path = prefix / 'lib' / 'vift_ros' / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    installed = _installed_site(colcon_install) / 'vift_ros' / 'checkpoints' / 'packaged'
    assert (installed / 'inertial.pt').read_bytes() == default_model_path().read_bytes()
    assert (installed / 'README.md').is_file()
    calib = _installed_site(colcon_install) / 'vift_ros' / 'data' / 'calib'  # vift_render_kitti's calibrations
    assert sorted(p.parent.name for p in calib.glob('*/calib.txt')) == [f'{s:02d}' for s in range(11)]
    assert (calib / 'README.md').is_file() and (calib / 'SHA256SUMS').is_file()


def test_ros2_run_finds_and_starts_the_node(colcon_install, ros_domain, tmp_path) -> None:
    """What `ros2 run vift_ros vift_node` does: ament index prefix + lib/<package>/<executable>."""
    env = _installed_env(colcon_install)
    probe = subprocess.run(
        [sys.executable, '-c', 'import os, vift_ros; from ament_index_python import get_package_prefix; '
                               'print(get_package_prefix("vift_ros")); print(os.path.dirname(vift_ros.__file__))'],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    prefix, module_dir = probe.stdout.split()
    assert Path(prefix) == colcon_install / 'vift_ros'
    assert Path(module_dir).is_relative_to(colcon_install)  # the installed copy, not the source tree
    exe = Path(prefix) / 'lib' / 'vift_ros' / 'vift_node'
    shown = subprocess.run([str(exe), '--help'], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    for name, _, _ in parameter_table():
        assert name in shown.stdout
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / 'inertial.pt', VIFT(VIFTConfig.inertial()))
    log = tmp_path / 'node.log'
    proc = start_logged([str(exe), '--ros-args', '-p', f'model_path:={ckpt}', '-p', 'device:=cpu'], log,
                        isolated_ros_env(ros_domain, env))
    try:
        text = wait_for_log(log, NODE_READY, proc)  # fully started: a SIGINT now is a clean stop
    finally:
        assert stop(proc) == 0
    assert f"model_path: '{ckpt}'" in text
    for name, _, _ in parameter_table():  # every parameter logged once at start-up
        assert text.count(f'\n  {name}: ') == 1, name


def test_installed_node_starts_on_the_packaged_default_model_and_stops_on_sigint(colcon_install, ros_domain,
                                                                                 tmp_path) -> None:
    """`ros2 run vift_ros vift_node` with model_path:=default: the install tree's own copy of inertial.pt."""
    env = isolated_ros_env(ros_domain, _installed_env(colcon_install))
    probe = subprocess.run([sys.executable, '-c',
                            'from vift_ros.checkpoints import default_model_path as p; print(p())'],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    assert Path(probe.stdout.strip()) == (_installed_site(colcon_install) / 'vift_ros' / 'checkpoints' / 'packaged'
                                          / 'inertial.pt')
    exe = colcon_install / 'vift_ros' / 'lib' / 'vift_ros' / 'vift_node'
    log = tmp_path / 'node.log'
    proc = start_logged([str(exe), '--ros-args', '-p', 'model_path:=default', '-p', 'device:=cpu'], log, env)
    try:
        wait_for_log(log, "model 'default': modality=inertial, window=none (filter), device=cpu", proc, timeout=120)
        wait_for_log(log, NODE_READY, proc, timeout=60)  # fully started: a SIGINT now is a clean stop
    finally:
        code = stop(proc)
    text = log.read_text(errors='replace')
    assert code == 0, text
    assert "model_path: 'default'" in text and 'Traceback' not in text, text


@pytest.mark.parametrize('script', ['vift_node', 'vift_replay', 'vift_record'])
def test_console_script_help(script: str, repo_root) -> None:
    assert script in _console_scripts(repo_root)
    result = subprocess.run([console_script(script), '--help'], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.startswith(f'usage: {script}')
    wrapper = subprocess.run([sys.executable, str(repo_root / 'tools' / f'{script}.py'), '--help'],
                             capture_output=True, text=True, timeout=60)
    assert wrapper.returncode == 0 and wrapper.stdout.split('\n', 1)[1] == result.stdout.split('\n', 1)[1]


def test_launch_file_compiles_and_names_only_existing_things(repo_root) -> None:
    launch = repo_root / 'launch' / 'vift.launch.py'
    py_compile.compile(str(launch), doraise=True)
    tree = ast.parse(launch.read_text())
    nodes = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, 'id', None) == 'Node']
    assert len(nodes) == 1
    keywords = {k.arg: k.value for k in nodes[0].keywords}
    assert ast.literal_eval(keywords['package']) == 'vift_ros'
    assert ast.literal_eval(keywords['executable']) in _console_scripts(repo_root)
    assert ast.literal_eval(keywords['name']) == 'vift_node'
    arguments = next(ast.literal_eval(n.value) for n in ast.walk(tree)
                     if isinstance(n, ast.Assign) and getattr(n.targets[0], 'id', None) == 'ARGUMENTS')
    declared = {name for name, _, _ in parameter_table()} | {'use_sim_time'}
    assert set(arguments) <= declared, set(arguments) - declared
    # its defaults are the node's own: NodeConfig, not literals
    assert any(isinstance(n, ast.Call) and getattr(n.func, 'id', None) == 'NodeConfig' for n in ast.walk(tree))
    assert not any(isinstance(n, ast.Constant) and n.value in ('default', '/imu/data') for n in ast.walk(tree))
    # The parameters file it loads is the one shipped and installed by setup.py.
    assert any(isinstance(n, ast.Constant) and n.value == 'vift.yaml' for n in ast.walk(tree))
    assert (repo_root / 'config' / 'vift.yaml').is_file()
    assert "glob('config/*.yaml')" in (repo_root / 'setup.py').read_text()


def test_params_yaml_and_the_docs_table_are_generated_from_node_config(repo_root, tmp_path) -> None:
    """config/vift.yaml and docs/node.md's parameter table equal what tools/node_params.py writes from NodeConfig
    (and --check notices a stale copy)."""
    check = [sys.executable, str(repo_root / 'tools' / 'node_params.py'), '--check']
    result = subprocess.run(check, capture_output=True, text=True, timeout=120, cwd=repo_root)
    assert result.returncode == 0, result.stdout + result.stderr
    shipped = yaml.safe_load((repo_root / 'config' / 'vift.yaml').read_text())['vift_node']['ros__parameters']
    assert shipped == {name: default for name, default, _ in parameter_table()}
    copy = tmp_path / 'repo'
    for part in ('tools', 'config', 'docs'):
        shutil.copytree(repo_root / part, copy / part)
    (copy / 'config' / 'vift.yaml').write_text((copy / 'config' / 'vift.yaml').read_text().replace('max_queue: 5',
                                                                                                   'max_queue: 6'))
    stale = subprocess.run([sys.executable, str(copy / 'tools' / 'node_params.py'), '--check'], capture_output=True,
                           text=True, timeout=120, cwd=copy)
    assert stale.returncode == 1 and 'stale: config/vift.yaml' in stale.stdout


def test_node_docs_document_every_parameter(repo_root) -> None:
    """docs/node.md (linked from the README) has a parameter table row for every declared parameter, and no row for
    a parameter that does not exist."""
    text = (repo_root / 'docs' / 'node.md').read_text()
    section = _section(text, 'node')
    declared = {name for name, _, _ in parameter_table()} | {'use_sim_time'}
    for name in declared:
        assert f'| `{name}` |' in section, name
    rows = set(re.findall(r'^\| `(\w+)` \|', section, flags=re.M))
    assert rows == declared, rows ^ declared
    assert '(docs/node.md)' in (repo_root / 'README.md').read_text()


def _section(text: str, name: str) -> str:
    return text[text.index(f'<!-- section:{name} -->'):text.index(f'<!-- /section:{name} -->')]


def test_model_card_and_readme_figures_come_from_the_packaged_checkpoint(repo_root) -> None:
    """Every figure the card and the README quote about inertial.pt (the inertial filter) is its metadata's."""
    raw = torch.load(default_model_path(), weights_only=True)
    assert raw['engine'] == 'inertial_ekf' and raw['ekf_config']['imu_time_offset'] == 0.0
    meta = raw['metadata']
    card = ' '.join((repo_root / 'vift_ros' / 'checkpoints' / 'packaged' / 'README.md').read_text().split())
    readme = (repo_root / 'README.md').read_text()
    streamed = meta['test']['sequences']
    quoted = re.findall(r'(\d\d) (?:t_rel )?(\d+\.\d\d) %, (?:r_rel )?(\d+\.\d\d)', card)
    assert {s: (f'{v["t_rel"]:.2f}', f'{v["r_rel"]:.2f}') for s, v in streamed.items()} == \
        {s: (t, r) for s, t, r in quoted}
    nees = ' / '.join(f'{streamed[s]["nees"]:.2f}' for s in ('05', '07', '10'))
    assert f'NEES 05 / 07 / 10: {nees}' in card
    assert meta['command'] in card and meta['variant'] == 'fixed'
    assert meta['cue_train_sequences'] == ['00', '01', '02', '08', '09'] and meta['calibrated_on'] == ['04', '06']
    # docs/results.md: the results tables are exactly what vift_eval prints for the stored test metrics (and
    # docs/results/table.md); the README quotes the first (t_rel / r_rel per sequence) verbatim
    table = format_tables(meta['test'])
    assert table in _section((repo_root / 'docs' / 'results.md').read_text(), 'results')
    assert table == (repo_root / 'docs' / 'results' / 'table.md').read_text()
    summary = table.split('\n\n')[0].strip()
    assert summary.startswith('| method | 05 t_rel') and summary in _section(readme, 'results')
    s07, nees = streamed['07'], sorted(f'{streamed[s]["nees"]:.2f}' for s in ('05', '07', '10'))
    assert f't_rel {s07["t_rel"]:.2f} %, r_rel {s07["r_rel"]:.2f} deg/100 m' in readme  # the quick start's eval line
    assert f'relative-pose NEES is {nees[0]}–{nees[-1]}' in readme
