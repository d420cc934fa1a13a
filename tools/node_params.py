#!/usr/bin/env python3
"""Write what is generated from vift_node's one parameter definition (vift_ros/ros/params.py, NodeConfig):
config/vift.yaml and the parameter table of docs/node.md. --check: exit 1, naming the stale file, instead."""
import argparse
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vift_ros.ros.params import params_markdown, params_yaml  # noqa: E402

BEGIN, END = '<!-- generated:parameters begin -->', '<!-- generated:parameters end -->'


def node_page(text: str) -> str:
    """docs/node.md with its parameter table regenerated between the markers."""
    pattern = re.compile(re.escape(BEGIN) + r'\n.*?' + re.escape(END), flags=re.S)
    if not pattern.search(text):
        raise ValueError(f'docs/node.md has no {BEGIN} ... {END} block')
    return pattern.sub(lambda _: f'{BEGIN}\n{params_markdown()}{END}', text)


def expected(root: Path = REPO) -> dict[Path, str]:
    return {root / 'config' / 'vift.yaml': params_yaml(),
            root / 'docs' / 'node.md': node_page((root / 'docs' / 'node.md').read_text())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--check', action='store_true', help='only compare; exit 1 when a file is stale')
    args = parser.parse_args(argv)
    stale = [path for path, text in expected().items() if path.read_text() != text]
    if args.check:
        for path in stale:
            print(f'stale: {path.relative_to(REPO)} (run tools/node_params.py)')
        return 1 if stale else 0
    for path in stale:
        path.write_text(expected()[path])
        print(f'wrote {path.relative_to(REPO)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
