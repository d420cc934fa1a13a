"""The core is ROS-free: importing every module outside vift_ros/ros must not load rclpy."""
import subprocess
import sys

CORE = ['vift_ros.geometry', 'vift_ros.model', 'vift_ros.model.rpmg', 'vift_ros.model.losses', 'vift_ros.inference',
        'vift_ros.inference.imu', 'vift_ros.data', 'vift_ros.data.windows', 'vift_ros.eval', 'vift_ros.eval.cli',
        'vift_ros.eval.run', 'vift_ros.eval.baselines', 'vift_ros.bag', 'vift_ros.bag.cli', 'vift_ros.train',
        'vift_ros.train.cli', 'vift_ros.processes', 'vift_ros.demo']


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
