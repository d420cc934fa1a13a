"""Launch vift_node with config/vift.yaml (full ROS 2 installs: `ros2 launch vift_ros vift.launch.py`).

Arguments: the node parameters of ARGUMENTS (their defaults are the node's own, NodeConfig) and use_sim_time (true for
`ros2 bag play --clock`).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from vift_ros.ros.params import NodeConfig

ARGUMENTS = ('model_path', 'device', 'image_topic', 'imu_topic', 'use_sim_time')


def generate_launch_description() -> LaunchDescription:
    params_file = os.path.join(get_package_share_directory('vift_ros'), 'config', 'vift.yaml')
    defaults = NodeConfig()
    arguments = {name: str(getattr(defaults, name)) for name in ARGUMENTS if name != 'use_sim_time'}
    arguments['use_sim_time'] = 'false'
    overrides = {name: LaunchConfiguration(name) for name in arguments}
    return LaunchDescription([
        *[DeclareLaunchArgument(name, default_value=value) for name, value in arguments.items()],
        Node(
            package='vift_ros',
            executable='vift_node',
            name='vift_node',
            output='screen',
            parameters=[params_file, overrides],
        ),
    ])
