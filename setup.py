"""ament_python package definition for vift_ros."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'vift_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'analysis', 'analysis.*']),
    package_data={PACKAGE: ['checkpoints/packaged/*.pt', 'checkpoints/packaged/*.md', 'data/calib/README.md',
                            'data/calib/SHA256SUMS', 'data/calib/*/calib.txt', 'fastdds.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/launch', glob('launch/*launch.[pxy][yma]*')),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + ['vift_ros/fastdds.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='vift_ros maintainers',
    maintainer_email='vift_ros@example.com',
    description='VIFT deep visual-inertial odometry as a ROS 2 node, with KITTI tools.',
    license='MIT',
    entry_points={
        'console_scripts': [
            'vift_node = vift_ros.ros.node:main',
            'vift_replay = vift_ros.ros.replay:main',
            'vift_record = vift_ros.ros.record:main',
            'vift_eval = vift_ros.eval.cli:main',
            'vift_kitti_to_bag = vift_ros.bag.cli:main',
            'vift_train = vift_ros.train.cli:main',
            'vift_import_official = vift_ros.checkpoints.cli:main',
            'vift_bench = vift_ros.bench.cli:main',
            'vift_render_kitti = vift_ros.render.cli:main',
        ],
    },
)
