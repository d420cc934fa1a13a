#!/usr/bin/env python3
"""int8 (or bf16) against fp32 for VIFT networks on the real grey frames of 06: latent and per-frame pose agreement.

    tools/precision_agreement.py --json docs/results/int8_agreement.json     # random paper size, vio-rendered
    tools/precision_agreement.py --models runs/official.pt --precision int8  # imported official weights
    tools/precision_agreement.py --recipe-study out/val_s7/00:00 out/val_s7/02:02 out/val_s7/08:08 \
        out/val_s7/09:09 --models vio-rendered --json docs/results/int8_recipes.json

Each model runs through the streaming engine twice on the same frames (fp32, then --precision); see
analysis/precision_agreement.py for what is compared. No training and no evaluation data is involved: the int8
encoder is calibrated on rendered frames (vift_ros.engines.int8). --recipe-study ROOT:SEQ ... compares the int8
recipes of RECIPES (pairs per world, world seeds, layers kept in float) on rendered validation roots (the last 10 %
of 00 02 08 09 rendered in world 7 by vift_render_kitti --frames, as docs/training.md does): t_rel of int8 against
fp32, and the per-frame translation difference.
"""
import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.precision_agreement import agreement, recipe_study  # noqa: E402
from vift_ros.checkpoints import load_model  # noqa: E402
from vift_ros.data import KittiSequence  # noqa: E402
from vift_ros.engines.int8 import Int8Recipe  # noqa: E402
from vift_ros.engines.precision import cpu_info  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _worlds(first: int, count: int) -> tuple[tuple[int, int], ...]:
    return tuple((2027, k) for k in range(first, first + count))


def _label(recipe: Int8Recipe) -> str:
    worlds = len(recipe.seeds)
    kept = [name for name, flag in (('first convolution', recipe.float_first_convolution),
                                    ('head', recipe.float_head)) if flag]
    return (f'{worlds} world{"s" * (worlds > 1)} x {recipe.pairs_per_world} pairs; in float: '
            f'{" and ".join(kept) or "nothing"}')


RECIPES = {_label(recipe): recipe for recipe in (
    *(Int8Recipe(pairs, _worlds(5, worlds)) for pairs, worlds in ((32, 1), (32, 3), (16, 6), (8, 12))),
    Int8Recipe(16, _worlds(5, 6), float_first_convolution=False),
    Int8Recipe(16, _worlds(5, 6), float_first_convolution=False, float_head=False))}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='precision_agreement', description=__doc__.split('\n\n')[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split('\n\n', 1)[1])
    parser.add_argument('--models', nargs='+', default=['random', 'vio-rendered'],
                        help="packaged models or checkpoint paths (default: random (paper size) vio-rendered)")
    parser.add_argument('--precision', default='int8', choices=['int8', 'bf16'], help='against fp32 (default int8)')
    parser.add_argument('--root', type=Path, default=REPO / 'data' / 'kitti_gray51',
                        help='KITTI root of the real frames (default data/kitti_gray51)')
    parser.add_argument('--sequence', default='06', help='sequence (default 06)')
    parser.add_argument('--frames', type=int, default=21, help='frames from the first (default 21)')
    parser.add_argument('--recipe-study', nargs='+', metavar='ROOT:SEQ',
                        help='compare the int8 recipes of RECIPES on these rendered validation roots')
    parser.add_argument('--json', type=Path, metavar='OUT', help='write the result here')
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.recipe_study:
        return _recipe_study(parser, args, argv)
    seq = KittiSequence(args.root, args.sequence, camera='image_0', frames=(0, args.frames))
    cpu = cpu_info()
    doc = {'command': 'tools/precision_agreement.py ' + ' '.join(argv if argv is not None else sys.argv[1:]),
           'frames': f'{args.root.name} {args.sequence}, frames 0-{args.frames - 1} (image_0)',
           'machine': {'cpu': cpu.model, 'flags': cpu.reported_flags(), 'python': platform.python_version()},
           'models': {}}
    for name in args.models:
        try:
            model = load_model(name)
        except (OSError, ValueError) as err:
            print(f'precision_agreement: {name}: {err}', file=sys.stderr)
            return 2
        result = agreement(model, seq, args.precision)
        doc['models'][name] = result
        print(f"{name} ({result['precision']} vs fp32, {result['frames']} frames): latent relative error median "
              f"{result['latent_relative_error']['median']:.4f}, max {result['latent_relative_error']['max']:.4f}; "
              f"per frame translation max {result['translation_m']['max']:.4f} m (fp32 moves "
              f"{result['translation_per_frame_fp32_m']:.3f} m), rotation max {result['rotation_deg']['max']:.4f} deg",
              flush=True)
    _write(args.json, doc)
    return 0


def _recipe_study(parser: argparse.ArgumentParser, args, argv) -> int:
    sequences = []
    for item in args.recipe_study:
        root, _, sequence = item.rpartition(':')
        if not root or not sequence:
            parser.error(f'--recipe-study takes ROOT:SEQ, got {item!r}')
        try:
            sequences.append(KittiSequence(Path(root), sequence, camera='image_2'))
        except (OSError, ValueError) as err:
            parser.error(f'--recipe-study {item}: {err}')
    doc = {'command': 'tools/precision_agreement.py ' + ' '.join(argv if argv is not None else sys.argv[1:]),
           'machine': {'cpu': cpu_info().model, 'flags': cpu_info().reported_flags()}, 'models': {}}
    for name in args.models:
        result = recipe_study(load_model(name), sequences, RECIPES)
        doc['models'][name] = result
        for label, entry in result['recipes'].items():
            print(f"{name}, {label}: mean |t_rel int8 - fp32| {entry['mean_abs_t_rel_difference']:.3f} points, "
                  f"per-frame translation difference median {entry['translation_difference_m']['median'] * 1e3:.2f} "
                  f"mm, p99 {entry['translation_difference_m']['p99'] * 1e3:.2f} mm", flush=True)
    _write(args.json, doc)
    return 0


def _write(path: Path | None, doc: dict) -> None:
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=1) + '\n')
        print(f'precision_agreement: wrote {path}')


if __name__ == '__main__':
    sys.exit(main())
