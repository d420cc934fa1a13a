#!/usr/bin/env python3
"""Thin wrapper: same as the ``vift_train`` console script."""
import sys

from vift_ros.train.cli import main

if __name__ == '__main__':
    sys.exit(main())
