#!/usr/bin/env python3
"""Thin wrapper of ``vift_node`` (vift_ros.ros.node)."""
import sys

from vift_ros.ros.node import main

if __name__ == '__main__':
    sys.exit(main())
