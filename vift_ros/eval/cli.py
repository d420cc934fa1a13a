"""``vift_eval``: KITTI metrics of an estimated trajectory file against a ground-truth file."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from vift_ros.data.kitti import KITTI_MAT_IMU_TIME_OFFSET_S
from vift_ros.data.trajectory import FORMATS, TrajectoryError, match_frames, read_times, read_trajectory
from vift_ros.engines.precision import PRECISIONS
from vift_ros.eval.metrics import ALIGN_MODES, METRIC_KEYS, METRIC_UNITS, Evaluation, evaluate_detailed
from vift_ros.io import atomic_write_bytes

PROG = 'vift_eval'
DEFAULT_MAX_DT = 0.01
# Options of one mode, with their flags: each is refused in the other mode rather than ignored.
FILE_ONLY = (('gt', '--gt'), ('est', '--est'), ('gt_format', '--gt-format'), ('est_format', '--est-format'),
             ('gt_times', '--gt-times'), ('gt_time_offset', '--gt-time-offset'), ('max_dt', '--max-dt'),
             ('align', '--align'), ('plot', '--plot'), ('title', '--title'))
CHECKPOINT_ONLY = (('kitti_root', '--kitti-root'), ('sequences', '--sequences'), ('out', '--out'),
                   ('no_baselines', '--no-baselines'), ('device', '--device'), ('precision', '--precision'),
                   ('imu_time_offset', '--imu-time-offset'))
SNIPPET_ONLY = (('models', '--models'), ('data_root', '--data-root'))
SNIPPET_MODELS = ('inertial', 'vio-ekf-rendered', 'vio-rendered')  # vift_ros.eval.snippets.MODELS
DATA_ROOT = Path(__file__).resolve().parents[2] / 'data'
COLUMN_TITLES = {'t_rel': 't_rel', 'r_rel': 'r_rel', 't_rmse': 't_rmse', 'r_rmse': 'r_rmse', 'ate': 'ATE',
                 'rpe_t': 'RPE_t', 'rpe_r': 'RPE_r'}


@dataclass(frozen=True)
class FileEvaluation:
    """Result of :func:`evaluate_files`: the metrics and what they were computed on."""

    evaluation: Evaluation
    gt_path: str
    est_path: str
    num_gt: int
    num_est: int

    def to_json(self) -> dict:
        """The JSON document: the seven metrics at the top level (NaN as null), details under ``info``."""
        doc: dict = {key: _finite_or_none(value) for key, value in self.evaluation.metrics().items()}
        doc['units'] = dict(METRIC_UNITS)
        doc['info'] = {'gt': self.gt_path, 'est': self.est_path, 'align': self.evaluation.align,
                       'scale': self.evaluation.scale, 'gt_poses': self.num_gt, 'est_poses': self.num_est,
                       'matched_poses': self.evaluation.num_frames, 'relative_pairs': self.evaluation.num_pairs,
                       'segments': len(self.evaluation.segments)}
        return doc


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def write_json(path: str | os.PathLike, document: Mapping) -> None:
    """Write ``document`` as indented JSON, atomically."""
    atomic_write_bytes(path, (json.dumps(document, indent=2) + '\n').encode())


def evaluate_files(gt_path: str | os.PathLike, est_path: str | os.PathLike, *, align: str = 'none',
                   gt_format: str = 'auto', est_format: str = 'auto', gt_times: str | os.PathLike | None = None,
                   gt_time_offset: float | None = None, max_dt: float | None = None,
                   json_path: str | os.PathLike | None = None,
                   plot_path: str | os.PathLike | None = None, title: str | None = None,
                   est_label: str = 'estimate') -> FileEvaluation:
    """Read both files, match poses (:func:`~vift_ros.data.trajectory.match_frames`), compute every metric,
    and optionally write the JSON and the plot. Raises :class:`TrajectoryError` / ``ValueError`` on bad input.

    ``gt_times`` (one time per ground-truth pose, e.g. KITTI ``times.txt``) gives a KITTI ground truth the stamps a
    TUM estimate is matched against, and the plot its 5 s markers; ``gt_time_offset`` (default 0) is added to the
    ground-truth stamps first (a bag's start time). ``gt_time_offset`` and ``max_dt`` (default ``DEFAULT_MAX_DT``)
    apply to matching by stamp, so they are refused with an estimate that has none (KITTI); so is ``gt_times`` when
    neither a TUM estimate nor a plot uses it.
    """
    gt = read_trajectory(gt_path, gt_format)
    est = read_trajectory(est_path, est_format)
    if est.stamps is None:
        unused = [name for name, value in (('--gt-time-offset', gt_time_offset), ('--max-dt', max_dt))
                  if value is not None] + (['--gt-times'] if gt_times is not None and plot_path is None else [])
        if unused:
            raise ValueError(f'{", ".join(unused)} would be ignored: {est_path} has no stamps (KITTI), so its poses '
                             'are matched by frame' + (' and no --plot uses the ground-truth times'
                                                       if '--gt-times' in unused else ''))
    stamps = gt.stamps
    if gt_times is not None:
        if gt.stamps is not None:
            raise TrajectoryError(f'{gt_path} is a TUM file with its own stamps; --gt-times is for KITTI files')
        stamps = read_times(gt_times)
        if len(stamps) != len(gt):
            raise TrajectoryError(f'{gt_times} has {len(stamps)} times but {gt_path} has {len(gt)} poses')
    if stamps is not None:
        stamps = stamps + (gt_time_offset or 0.0)
    est_index, gt_index = match_frames(gt, est, gt_stamps=stamps,
                                       max_dt=DEFAULT_MAX_DT if max_dt is None else max_dt)
    evaluation = evaluate_detailed(gt.poses, est.poses[est_index], align=align, est_frames=gt_index)
    result = FileEvaluation(evaluation=evaluation, gt_path=str(gt_path), est_path=str(est_path), num_gt=len(gt),
                            num_est=len(est))
    if json_path is not None:
        write_json(json_path, result.to_json())
    if plot_path is not None:
        from vift_ros.eval.plot import plot_trajectories  # matplotlib only when a plot is asked for

        plot_trajectories(gt.poses, (est.poses[est_index], gt_index), plot_path, stamps=stamps,
                          title=title or f'{Path(est_path).name} vs {Path(gt_path).name}', est_label=est_label)
    return result


def format_table(rows: Mapping[str, Mapping[str, float]], keys: Sequence[str] = METRIC_KEYS) -> str:
    """Aligned text table: one row per name, one column per metric (with its unit); NaN/None print as ``n/a``."""
    headers = ['', *(f'{COLUMN_TITLES.get(k, k)} [{METRIC_UNITS[k]}]' if k in METRIC_UNITS else k for k in keys)]
    body = [[name, *(_format_value(metrics.get(k)) for k in keys)] for name, metrics in rows.items()]
    widths = [max(len(row[i]) for row in [headers, *body]) for i in range(len(headers))]
    lines = [[cell.ljust(widths[0]) if i == 0 else cell.rjust(widths[i]) for i, cell in enumerate(row)]
             for row in [headers, *body]]
    return '\n'.join('  '.join(line).rstrip() for line in lines)


def _format_value(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return 'n/a'
    return f'{value:.4f}' if abs(value) < 1000 else f'{value:.1f}'


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (extended by the checkpoint mode of the training pipeline)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description='KITTI odometry metrics of an estimated trajectory: the devkit segment errors t_rel (%%) and '
                    'r_rel (deg/100 m) over 100..800 m, VIFT\'s per-frame t_rmse (m) / r_rmse (deg), ATE (m) and '
                    'per-frame RPE (m, deg). Files: KITTI (12 values per line, or 13 with a leading frame index '
                    'where frames may be missing) or TUM (t x y z qx qy qz qw), detected by the column count.',
        epilog='Examples:\n'
               '  vift_eval --gt data/kitti/poses/05.txt --est est_05.txt --plot 05.png --json 05.json\n'
               '  vift_eval --gt data/kitti/poses/05.txt --gt-times data/kitti/sequences/05/times.txt '
               '--est traj.tum\n'
               'Exit status: 0 on success, 1 for a missing or malformed input, 2 for bad options.',
        formatter_class=argparse.RawDescriptionHelpFormatter)
    files = parser.add_argument_group('trajectory files')
    files.add_argument('--gt', metavar='FILE', help='ground-truth trajectory (KITTI poses/XX.txt or TUM)')
    files.add_argument('--est', metavar='FILE', help='estimated trajectory (KITTI or TUM)')
    files.add_argument('--gt-format', choices=FORMATS, default='auto', help='format of --gt (default: auto)')
    files.add_argument('--est-format', choices=FORMATS, default='auto', help='format of --est (default: auto)')
    files.add_argument('--gt-times', metavar='FILE',
                       help='frame times of a KITTI ground truth (sequences/XX/times.txt): needed to match a TUM '
                            'estimate by stamp, and for the plot\'s 5 s markers')
    files.add_argument('--gt-time-offset', type=float, metavar='S',
                       help='seconds added to the ground-truth times before matching a TUM estimate (e.g. the '
                            'start time of a bag whose stamps are times.txt + S; default 0)')
    files.add_argument('--max-dt', type=float, metavar='S',
                       help='largest stamp difference for a TUM pose to match a ground-truth pose '
                            f'(default {DEFAULT_MAX_DT})')
    parser.add_argument('--align', choices=ALIGN_MODES, default='none',
                        help='none; se3 / sim3: Umeyama alignment for ATE only; 7dof: Sim(3) Umeyama on the '
                             'positions applied to the estimate before every metric (default: none)')
    parser.add_argument('--json', metavar='FILE', help='write the metrics as JSON (keys t_rel, r_rel, t_rmse, '
                                                       'r_rmse, ate, rpe_t, rpe_r; checkpoint mode: the '
                                                       'document of --out/metrics.json)')
    parser.add_argument('--plot', metavar='PNG', help='write the top view and height plot')
    parser.add_argument('--title', help='plot title (default: the file names)')
    model = parser.add_argument_group('checkpoint mode (instead of --gt/--est): run a model over whole sequences')
    model.add_argument('--checkpoint', metavar='C', help="a vift_ros checkpoint file or a packaged model: 'inertial' "
                                                         "(alias 'default'), 'vift-inertial', 'vio-ekf-rendered', "
                                                         "'vio-rendered'")
    model.add_argument('--kitti-root', metavar='R', help='KITTI root: poses/, imus/, sequences/XX/times.txt '
                                                         '(+ image_2/ for a visual-inertial checkpoint)')
    model.add_argument('--sequences', nargs='+', default=['05', '07', '10'], metavar='XX',
                       help='sequences to evaluate (default: 05 07 10)')
    model.add_argument('--out', metavar='DIR', default='out/eval',
                       help='trajectories, metrics.json, table.md and plots (default: out/eval)')
    model.add_argument('--no-baselines', action='store_true', help='skip the strapdown / gyro baselines')
    model.add_argument('--device', default='cpu', help='cpu or cuda (default: cpu)')
    model.add_argument('--precision', choices=PRECISIONS, default='fp32',
                       help="the streaming engine's precision, as the node's precision parameter: fp32, bf16 (the "
                            "image encoder in bfloat16), int8 (the image encoder quantized, run by OpenVINO) or auto "
                            "(as the node chooses it: vift_bench's measured table, else bf16 where native); the "
                            "offline protocol stays fp32, the inertial filter float64 (default: fp32)")
    model.add_argument('--imu-time-offset', type=float, metavar='S', default=KITTI_MAT_IMU_TIME_OFFSET_S,
                       help='IMU time offset of the data given to the inertial filter (s; default '
                            f'{KITTI_MAT_IMU_TIME_OFFSET_S}: the KITTI .mat IMU is late against the ground truth)')
    snippets = parser.add_argument_group('real-snippet report (instead of --gt/--est or --checkpoint)')
    snippets.add_argument('--real-snippets', action='store_true',
                          help='every --models on the real KITTI frames of --data-root (06 and 01 grey, 00 and 08 '
                               'colour): ATE, end error, path-length ratio, worst per-frame rotation error, NEES and '
                               'the filter updates accepted / rejected per cue; --json writes the report')
    snippets.add_argument('--models', nargs='+', metavar='M', default=list(SNIPPET_MODELS),
                          help=f'packaged models or checkpoint paths (default: {" ".join(SNIPPET_MODELS)})')
    snippets.add_argument('--data-root', metavar='DIR', default=str(DATA_ROOT),
                          help='the folder holding kitti/, kitti_gray51/ and kitti_colour10/ (default: the '
                               "repository's data/)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vift_eval``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.real_snippets:
        return _snippets_main(parser, args)
    given = _given(parser, args, SNIPPET_ONLY)
    if given:
        parser.error(f'{", ".join(given)} {_apply(given)} to --real-snippets only')
    if args.checkpoint:
        return _checkpoint_main(parser, args)
    given = _given(parser, args, CHECKPOINT_ONLY)
    if given:
        parser.error(f'{", ".join(given)} {_apply(given)} to checkpoint mode only (--checkpoint)')
    if not args.gt or not args.est:
        parser.error('--gt and --est are required (or --checkpoint with --kitti-root)')
    if args.title is not None and not args.plot:
        parser.error('--title applies to --plot only')
    if args.max_dt is not None and args.max_dt <= 0:
        parser.error(f'--max-dt must be positive, got {args.max_dt}')
    try:
        result = evaluate_files(args.gt, args.est, align=args.align, gt_format=args.gt_format,
                                est_format=args.est_format, gt_times=args.gt_times,
                                gt_time_offset=args.gt_time_offset, max_dt=args.max_dt, json_path=args.json,
                                plot_path=args.plot, title=args.title)
    except (TrajectoryError, ValueError, OSError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 1
    ev = result.evaluation
    print(f'{result.est_path} vs {result.gt_path}: {ev.num_frames} of {result.num_gt} ground-truth poses matched '
          f'({result.num_est} estimated), {len(ev.segments)} segments, align {ev.align}'
          + (f' (scale {ev.scale:.6f})' if ev.align in ('sim3', '7dof') else ''))
    print(format_table({Path(result.est_path).name: ev.metrics()}))
    for label, path in (('json', args.json), ('plot', args.plot)):
        if path:
            print(f'{label}: {path}')
    return 0


def _given(parser: argparse.ArgumentParser, args: argparse.Namespace, options: Sequence[tuple[str, str]]) -> list[str]:
    """The flags of ``options`` whose values differ from their defaults."""
    return [flag for dest, flag in options if getattr(args, dest) != parser.get_default(dest)]


def _apply(flags: Sequence[str]) -> str:
    return 'applies' if len(flags) == 1 else 'apply'


def _checkpoint_main(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``--checkpoint C --kitti-root R --sequences ... --out DIR [--json FILE]``: both protocols, baselines, table,
    plots; ``--json`` gets the document of ``metrics.json`` too."""
    given = _given(parser, args, FILE_ONLY)
    if given:
        parser.error(f'{", ".join(given)} {_apply(given)} to --gt/--est only; checkpoint mode scores every sequence '
                     'without alignment and writes its trajectories and plots into --out')
    if not args.kitti_root:
        parser.error('--checkpoint needs --kitti-root')
    from vift_ros.checkpoints import CheckpointError
    from vift_ros.eval.evaluate import evaluate_checkpoint
    try:
        report = evaluate_checkpoint(args.checkpoint, args.kitti_root, args.sequences, args.out,
                                     baselines=not args.no_baselines, device=args.device,
                                     imu_time_offset=args.imu_time_offset, precision=args.precision)
    except (CheckpointError, TrajectoryError, ValueError, OSError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 1
    if args.json:
        try:
            write_json(args.json, report.metrics)
        except OSError as exc:
            print(f'{PROG}: error: cannot write --json {args.json}: {exc}', file=sys.stderr)
            return 1
    print(report.table, end='')
    for label, path in report.files.items():
        if label.startswith('plot/') or label in ('json', 'table'):
            print(f'{label}: {path}')
    if args.json:
        print(f'--json: {args.json}')
    return 0


def _snippets_main(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``--real-snippets [--models ...] [--data-root DIR] [--out DIR] [--json FILE]``: the report's table."""
    others = [*FILE_ONLY, *(option for option in CHECKPOINT_ONLY if option[0] != 'out'), ('checkpoint', '--checkpoint')]
    given = _given(parser, args, others)
    if given:
        parser.error(f'{", ".join(given)} {_apply(given)} to the other modes, not to --real-snippets')
    from vift_ros.checkpoints import CheckpointError
    from vift_ros.eval.snippets import format_report, real_snippets
    try:
        report = real_snippets(args.data_root, Path(args.out) / 'snippets', args.models)
        if args.json:
            write_json(args.json, report)
    except (CheckpointError, TrajectoryError, ValueError, OSError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 1
    print(format_report(report), end='')
    if args.json:
        print(f'--json: {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
