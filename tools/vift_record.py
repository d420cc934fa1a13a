#!/usr/bin/env python3
"""Thin wrapper of ``vift_record`` (vift_ros.ros.record)."""
import sys

from vift_ros.ros.record import main

if __name__ == '__main__':
    sys.exit(main())
