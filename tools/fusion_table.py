#!/usr/bin/env python3
"""The README's fusion table from vift_eval runs:
``tools/fusion_table.py VIO=out/eval_vio inertial=out/eval_default``."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vift_ros.eval.fusion import main  # noqa: E402

if __name__ == '__main__':
    sys.exit(main())
