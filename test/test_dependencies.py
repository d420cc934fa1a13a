"""Every third-party import is declared: in package.xml (ROS packages and rosdep keys, installed by apt / rosdep on a
full ROS 2 install) or in requirements-pip.txt (the pip-only packages, which have no rosdep key).

The imports are read with ast from the sources (nothing is imported), including imports inside functions (the node
imports tf2_ros lazily). The standard library (sys.stdlib_module_names) and the repository's own modules are left out.
"""
from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PIP_ONLY_FILE = 'requirements-pip.txt'
VENV_FILE = 'requirements-venv.txt'

# Import name -> the package.xml key that provides it, where the two differ. A ROS package whose Python module has
# the package's own name (rclpy, sensor_msgs, rcl_interfaces, launch_ros, ament_index_python, ...) needs no entry.
# The python3-* keys were checked against ros/rosdistro rosdep/python.yaml (all map to the Debian/Ubuntu package of
# the same name); tf2_ros_py is the ROS 2 package of the Python tf2_ros module (tf2_ros itself is the C++ library).
IMPORT_TO_KEY = {
    'numpy': 'python3-numpy',
    'cv2': 'python3-opencv',
    'PIL': 'python3-pil',
    'scipy': 'python3-scipy',
    'tqdm': 'python3-tqdm',
    'matplotlib': 'python3-matplotlib',
    'yaml': 'python3-yaml',
    'ruamel': 'python3-ruamel.yaml',
    'pytest': 'python3-pytest',
    'tf2_ros': 'tf2_ros_py',
}
# pip distribution name -> import name, where they differ (none of the pip-only packages so far).
PIP_TO_IMPORT: dict[str, str] = {}

# Installed by colcon and run by users: their imports need <depend> or <exec_depend>.
RUNTIME_DIRS = ('vift_ros', 'launch')
# Tests and developer scripts (not installed): <test_depend> counts too.
DEV_DIRS = ('test', 'tools', 'bench')
# Modules that exist only while a test runs.
GENERATED = {'fake_vift_src': 'test_checkpoint.py writes this package into tmp_path and imports it'}
OWN = {'vift_ros', 'analysis'}  # the package, and the studies beside it

RUNTIME_TAGS = ('depend', 'exec_depend')
TEST_TAGS = RUNTIME_TAGS + ('test_depend',)


@dataclass(frozen=True)
class Import:
    path: Path
    line: int
    name: str  # top-level module name

    def __str__(self) -> str:
        return f'{self.path.relative_to(REPO) if self.path.is_relative_to(REPO) else self.path}:{self.line}: ' \
               f'import {self.name}'


def declared(tags: tuple[str, ...], package_xml: Path = REPO / 'package.xml') -> set[str]:
    """The keys of package.xml under ``tags``."""
    root = ET.parse(package_xml).getroot()
    return {el.text.strip() for tag in tags for el in root.findall(tag) if el.text}


def requirement_names(path: Path) -> list[str]:
    """Distribution names in a pip requirements file (comments, options and ``-r`` lines skipped)."""
    names = []
    for raw in path.read_text().splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line or line.startswith('-'):
            continue
        names.append(re.match(r'[A-Za-z0-9._-]+', line).group(0))
    return names


def pip_only_imports() -> set[str]:
    return {PIP_TO_IMPORT.get(name, name.replace('-', '_')) for name in requirement_names(REPO / PIP_ONLY_FILE)}


def _is_local(name: str, source: Path) -> bool:
    """A module next to the importing file (test helpers such as ros_harness, conftest) or the package itself."""
    folder = source.parent
    return name in OWN or (folder / f'{name}.py').is_file() or (folder / name / '__init__.py').is_file()


def third_party_imports(source: Path) -> list[Import]:
    """Top-level names of every absolute import in ``source`` that is neither stdlib nor local."""
    tree = ast.parse(source.read_text(), filename=str(source))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == 'import_module'
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names = [node.args[0].value]  # importlib.import_module('literal')
        else:
            continue
        for name in names:
            top = name.split('.')[0]
            if top in sys.stdlib_module_names or top in GENERATED or _is_local(top, source):
                continue
            found.append(Import(source, node.lineno, top))
    return found


def uncovered(dirs: tuple[str, ...], keys: set[str], pip_only: set[str], root: Path = REPO) -> list[Import]:
    """Imports under ``dirs`` that neither a package.xml key in ``keys`` nor the pip-only list provides."""
    missing = []
    for folder in dirs:
        for source in sorted((root / folder).rglob('*.py')):
            for imp in third_party_imports(source):
                key = IMPORT_TO_KEY.get(imp.name, imp.name)
                if key not in keys and imp.name not in pip_only:
                    missing.append(imp)
    return missing


def _report(missing: list[Import], where: str) -> str:
    lines = [f'{imp}  (declare {IMPORT_TO_KEY.get(imp.name, imp.name + " or its rosdep key")} in {where}, '
             f'or add the pip distribution to {PIP_ONLY_FILE} if it has no rosdep key)' for imp in missing]
    return 'imports not covered by package.xml or requirements-pip.txt:\n' + '\n'.join(lines)


def test_installed_code_imports_only_declared_run_time_dependencies() -> None:
    missing = uncovered(RUNTIME_DIRS, declared(RUNTIME_TAGS), pip_only_imports())
    assert not missing, _report(missing, 'package.xml as <exec_depend> (or <depend>)')


def test_tests_and_tools_import_only_declared_dependencies() -> None:
    missing = uncovered(DEV_DIRS, declared(TEST_TAGS), pip_only_imports())
    assert not missing, _report(missing, 'package.xml as <test_depend>')


def test_the_scan_names_file_line_and_module(tmp_path: Path) -> None:
    """The checker itself: lazy imports inside functions count; stdlib, local and relative imports do not."""
    pkg = tmp_path / 'pkg'
    pkg.mkdir()
    (pkg / 'helper.py').write_text('')
    (pkg / 'mod.py').write_text('import os\nimport helper\nfrom . import x\nimport numpy as np\n\n'
                                'def f():\n    from tf2_ros import TransformBroadcaster\n    import not_declared.sub\n')
    missing = uncovered(('pkg',), {'python3-numpy', 'tf2_ros_py'}, set(), root=tmp_path)
    assert [(imp.line, imp.name) for imp in missing] == [(8, 'not_declared')]
    assert str(missing[0]).endswith('pkg/mod.py:8: import not_declared')
    assert [imp.name for imp in uncovered(('pkg',), set(), {'numpy'}, root=tmp_path)] == ['tf2_ros', 'not_declared']


def test_pip_only_file_holds_only_packages_without_a_rosdep_key() -> None:
    """On a full install apt provides everything with a rosdep key; pip must not install a second copy of it."""
    names = requirement_names(REPO / PIP_ONLY_FILE)
    assert 'torch' in names and {'rosbags', 'evo'} <= set(names)
    assert 'torch==2.13.0' in (REPO / PIP_ONLY_FILE).read_text().split()
    with_keys = set(IMPORT_TO_KEY) | declared(TEST_TAGS)
    assert not pip_only_imports() & with_keys, pip_only_imports() & with_keys
    for name in names:  # no ROS wheels, colcon or the libraries apt provides
        assert not name.startswith(('ros-', 'colcon')), name
        assert name.lower() not in {'numpy', 'scipy', 'matplotlib', 'pillow', 'opencv-python', 'opencv-python-headless',
                                    'pyyaml', 'tqdm', 'pytest', 'rclpy'}, name


def test_package_xml_python_keys_are_the_checked_ones() -> None:
    """A python3-* key that is not in the checked mapping is a typo or an unchecked key (rosdep would fail on it)."""
    keys = {key for key in declared(TEST_TAGS) if key.startswith('python3-')}
    assert keys <= set(IMPORT_TO_KEY.values()), keys - set(IMPORT_TO_KEY.values())
    assert 'tf2_ros' not in declared(TEST_TAGS), 'tf2_ros is the C++ package; the Python module is tf2_ros_py'


def test_package_xml_description_names_the_pip_only_packages() -> None:
    text = ET.parse(REPO / 'package.xml').getroot().findtext('description')
    assert PIP_ONLY_FILE in text
    for name in requirement_names(REPO / PIP_ONLY_FILE):
        assert name in text, name


def test_venv_requirements_include_the_pip_only_file_and_make_installs_them() -> None:
    venv = (REPO / VENV_FILE).read_text().splitlines()
    assert f'-r {PIP_ONLY_FILE}' in venv
    assert not (REPO / 'requirements.txt').exists(), 'one home per dependency: requirements-pip.txt / -venv.txt'
    makefile = (REPO / 'Makefile').read_text()
    stamp_rule = next(line for line in makefile.splitlines() if line.startswith('$(STAMP):'))
    assert VENV_FILE in stamp_rule and PIP_ONLY_FILE in stamp_rule
    assert f'-r {VENV_FILE}' in makefile
