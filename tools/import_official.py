#!/usr/bin/env python3
"""Convert the published VIFT weights into one vift_ros checkpoint (same as the `vift_import_official` console
script)."""
import sys

from vift_ros.checkpoints.cli import main

if __name__ == '__main__':
    sys.exit(main())
