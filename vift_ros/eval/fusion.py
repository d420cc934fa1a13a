"""The fusion table: t_rel / r_rel of several ``vift_eval --checkpoint`` runs on the same sequences side by side.

Each run's ``metrics.json`` gives its streaming ``sequences`` row; the first run that holds baselines adds the gyro +
ground-truth-speed oracle. Used for the README's VIO / visual-only / inertial-only comparison.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ORACLE = 'gyro_oracle_speed'


def read_metrics(run: Path) -> dict[str, Any]:
    """``metrics.json`` of a ``vift_eval --checkpoint --out RUN`` folder (or the file itself)."""
    path = run / 'metrics.json' if run.is_dir() else run
    if not path.is_file():
        raise FileNotFoundError(f'no vift_eval metrics at {path}')
    metrics = json.loads(path.read_text())
    if 'sequences' not in metrics:
        raise ValueError(f"{path} has no 'sequences': not a vift_eval --checkpoint metrics file")
    return metrics


def _cell(values: dict[str, Any] | None, key: str) -> str:
    value = None if values is None else values.get(key)
    return 'n/a' if value is None else f'{value:.2f}'


def fusion_table(runs: dict[str, dict[str, Any]], oracle: bool = True) -> str:
    """Markdown rows ``label | XX t_rel | XX r_rel ...`` over the sequences of the first run (streaming protocol);
    a run without a sequence shows n/a. ``oracle`` appends the gyro + GT-speed oracle of the first run having it."""
    if not runs:
        raise ValueError('no runs to tabulate')
    names = list(next(iter(runs.values()))['sequences'])
    rows = [(label, metrics['sequences']) for label, metrics in runs.items()]
    if oracle:
        found = next((m['baselines'][ORACLE] for m in runs.values() if ORACLE in m.get('baselines', {})), None)
        if found is not None:
            rows.append(('gyro + GT speed (oracle)', found))
    lines = ['| model | ' + ' | '.join(f'{s} t_rel (%) | {s} r_rel (°/100 m)' for s in names) + ' |',
             '|' + '---|' * (1 + 2 * len(names))]
    for label, values in rows:
        cells = [f'{_cell(values.get(s), "t_rel")} | {_cell(values.get(s), "r_rel")}' for s in names]
        lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='fusion_table', description=__doc__.split('\n\n')[0])
    parser.add_argument('runs', nargs='+', metavar='LABEL=DIR',
                        help='a label and a vift_eval --checkpoint --out folder (or its metrics.json)')
    parser.add_argument('--no-oracle', action='store_true', help='leave out the gyro + GT-speed oracle row')
    args = parser.parse_args(argv)
    runs = {}
    for item in args.runs:
        label, sep, folder = item.partition('=')
        if not sep or not label or not folder:
            parser.error(f'expected LABEL=DIR, got {item!r}')
        try:
            runs[label] = read_metrics(Path(folder))
        except (FileNotFoundError, ValueError, json.JSONDecodeError) as exc:
            parser.error(str(exc))
    print(fusion_table(runs, oracle=not args.no_oracle), end='')
    return 0


if __name__ == '__main__':
    sys.exit(main())
