"""The core is ROS-free: importing every module outside vift_ros/ros must not load rclpy."""
import configparser
import pkgutil
import subprocess
import sys
from pathlib import Path

import vift_ros

# every module of the package outside vift_ros.ros (the one layer that talks ROS)
CORE = sorted(info.name for info in pkgutil.walk_packages(vift_ros.__path__, 'vift_ros.')
              if not info.name.startswith('vift_ros.ros'))


def test_core_modules_do_not_import_rclpy():
    code = ('import importlib, sys\n'
            f'for name in {CORE!r}:\n'
            '    importlib.import_module(name)\n'
            'print(sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "rosidl_runtime_py")))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == '[]', out.stdout


def test_ros_layer_does_import_rclpy():
    code = 'import sys, vift_ros.ros.node; print("rclpy" in sys.modules)'
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == 'True'


def test_import_linter_contracts_hold(repo_root) -> None:
    """setup.cfg's [importlinter] contracts: the layers point one way, the package never imports analysis/."""
    lint = Path(sys.executable).with_name('lint-imports')
    out = subprocess.run([str(lint), '--config', str(repo_root / 'setup.cfg')], capture_output=True, text=True,
                         timeout=300, cwd=repo_root)
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'Contracts: 2 kept, 0 broken.' in out.stdout


def test_the_layer_contract_names_every_subpackage(repo_root) -> None:
    """A new top-level module or subpackage of vift_ros must be placed in a layer, not left outside the contract."""
    config = configparser.ConfigParser()
    config.read(repo_root / 'setup.cfg')
    layers = config['importlinter:contract:layers']['layers'].split()
    named = {name for name in layers if name != '|'}
    tops = {info.name for info in pkgutil.iter_modules(vift_ros.__path__)}
    assert tops == named, f'outside the contract: {sorted(tops - named)}; not in the package: {sorted(named - tops)}'
