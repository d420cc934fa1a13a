#!/usr/bin/env python3
"""Convert a KITTI odometry sequence into a ROS 2 bag (same as the `vift_kitti_to_bag` console script)."""
import sys

from vift_ros.bag.cli import main

if __name__ == '__main__':
    sys.exit(main())
