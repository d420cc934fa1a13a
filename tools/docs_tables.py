#!/usr/bin/env python3
"""Regenerate every table of measured figures in README.md, docs/*.md and the model card from docs/results/*.json.

    tools/docs_tables.py                        # rewrite the tables between <!-- table:NAME begin/end --> markers
    tools/docs_tables.py --check                # exit 1, naming each stale table, when a page differs from its JSON
    tools/docs_tables.py --export-checkpoints   # docs/results/checkpoints.json from the packaged checkpoints,
                                                # then rewrite

Each table's JSON comes from the command named under it (vift_eval, tools/inertial_study.py run, ...); this tool
only renders (analysis/docs_tables.py).
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis import docs_tables  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='docs_tables', description=__doc__.split('\n\n')[0],
                                     epilog='tables: ' + ', '.join(docs_tables.TABLES),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument('--check', action='store_true',
                      help='change nothing; exit 1 and name every stale table or unmarked table of figures')
    mode.add_argument('--export-checkpoints', action='store_true',
                      help='first write docs/results/checkpoints.json from the packaged checkpoints\' metadata')
    parser.add_argument('--root', type=Path, default=docs_tables.REPO,
                        help='repository root whose pages and docs/results to use (default: this one)')
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.check:
            problems = [f'stale: {s}' for s in docs_tables.stale(args.root)]
            problems += [f'not generated: {s}' for s in docs_tables.unmarked_figure_tables(args.root)]
            for line in problems:
                print(line, file=sys.stderr)
            if problems:
                print('run tools/docs_tables.py to regenerate the stale tables', file=sys.stderr)
            return 1 if problems else 0
        if args.export_checkpoints:
            print('wrote', docs_tables.write_checkpoints(args.root).relative_to(args.root))
        changed = docs_tables.rewrite(args.root)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        print(f'docs_tables: {exc}', file=sys.stderr)
        return 2
    for line in changed:
        print('rewrote', line)
    if not changed:
        print('every table is up to date')
    return 0


if __name__ == '__main__':
    sys.exit(main())
