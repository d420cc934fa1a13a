#!/usr/bin/env python3
"""Thin wrapper of ``vift_eval`` (vift_ros.eval.cli)."""
import sys

from vift_ros.eval.cli import main

if __name__ == '__main__':
    sys.exit(main())
