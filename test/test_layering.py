"""The core is ROS-free: importing every module outside vift_ros/ros must not load rclpy."""
import pkgutil
import subprocess
import sys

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
