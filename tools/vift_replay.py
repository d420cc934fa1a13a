#!/usr/bin/env python3
"""Thin wrapper of ``vift_replay`` (vift_ros.ros.replay)."""
import sys

from vift_ros.ros.replay import main

if __name__ == '__main__':
    sys.exit(main())
