"""`forestlpr replay BAG`: the node's detector over a rosbag2, offline, as fast as it goes.

Feed every submap of a rosbag2 (MCAP or sqlite3) to the same LoopClosureDetector lpr_node
runs, as fast as it goes; print the closures, write them as CSV, and with ground-truth poses
score and plot them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SUMMARY = 'run loop-closure detection over a rosbag2 offline'

EPILOG = """examples:
  forestlpr replay results/demo/forest.bag
  forestlpr replay forest.bag --out closures.csv --evaluate --plot
  forestlpr replay run2.bag --topic /lidar/submap --odom '' --set policy.distance_threshold=0.3

With --evaluate the bag's odometry is taken as ground truth: a closure is true when its two
submaps are closer than 3 m; recall counts the revisits (an older eligible submap within 3 m)
that got a true closure.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from forestlpr_ros.cli.common import add_config_options

    parser.add_argument('bag', metavar='BAG', help='rosbag2 folder (or its .mcap / .db3 file)')
    parser.add_argument('--topic', default='/submap', help='PointCloud2 topic (default /submap)')
    parser.add_argument(
        '--odom',
        default='/odom',
        help="odometry topic for poses, '' for none (default /odom)",
    )
    parser.add_argument('--out', metavar='CSV', help='write the closures to this CSV file')
    parser.add_argument(
        '--evaluate',
        action='store_true',
        help='score the closures against the bag poses (precision, recall)',
    )
    parser.add_argument(
        '--plot',
        nargs='?',
        const='',
        default=None,
        metavar='PNG',
        help='plot the trajectory with the closures (default path: beside --out, else '
        'loop_closures.png)',
    )
    parser.add_argument(
        '--checkpoint', metavar='PT', help='model checkpoint (default: the shipped weights)'
    )
    parser.add_argument(
        '--threshold-m',
        type=float,
        default=3.0,
        help='true-closure distance for --evaluate in metres (default 3)',
    )
    parser.add_argument('--json', action='store_true', help='print the summary as one JSON line')
    add_config_options(parser)
    parser.set_defaults(func=run)


def detector_overrides(args: argparse.Namespace) -> dict:
    """Run-time sections of --config plus every --set, as dotted overrides for the detector
    (preprocessing, BEV and model come from the checkpoint unless --set names them)."""
    from forestlpr_ros.config import flatten, load_config, parse_override

    overrides = {}
    if getattr(args, 'config', None):
        for name, value in flatten(load_config(args.config)).items():
            if name.split('.')[0] in ('database', 'policy', 'verification'):
                overrides[name] = value
    for item in getattr(args, 'set', None) or []:
        key, value = parse_override(item)
        overrides[key] = value
    return overrides


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from forestlpr_ros.cli.common import print_json
    from forestlpr_ros.errors import BadDataset
    from forestlpr_ros.evaluation.closure_plots import plot_trajectory
    from forestlpr_ros.evaluation.closures import evaluate_closures
    from forestlpr_ros.io.bag import bag_topics
    from forestlpr_ros.loop_closure.detector import LoopClosureDetector
    from forestlpr_ros.loop_closure.replay import replay_bag, write_closures_csv

    topics = bag_topics(args.bag)
    if args.topic not in topics:
        raise BadDataset(f'bag {args.bag!r} has no topic {args.topic!r}; it has {sorted(topics)}')
    odom = args.odom or None
    if odom is not None and odom not in topics:
        print(f'note: bag has no {odom!r}; replaying without poses', file=sys.stderr)
        odom = None
    detector = LoopClosureDetector.from_checkpoint(
        args.checkpoint or None, overrides=detector_overrides(args)
    )
    bar = tqdm(
        total=topics[args.topic].count,
        unit='submap',
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
    )

    def on_submap(stamp_ns: int, closures: list) -> None:
        bar.update(1)
        for closure in closures:
            tqdm.write(
                f'closure {closure.query_stamp_ns / 1e9:.3f} s -> '
                f'{closure.match_stamp_ns / 1e9:.3f} s  distance {closure.distance:.3f}  '
                f'{"verified" if closure.verified else "unverified"}',
                file=sys.stdout if not args.json else sys.stderr,
            )

    try:
        result = replay_bag(detector, args.bag, topic=args.topic, odom_topic=odom,
                            on_submap=on_submap)  # fmt: skip
    finally:
        bar.close()

    summary = {
        'bag': str(args.bag),
        'submaps': int(result.stamps_ns.size),
        'skipped': len(result.skipped),
        'closures': len(result.closures),
        'median_ms': round(result.median_ms('total'), 1),
        'wall_s': round(result.wall_s, 2),
    }
    if args.out:
        summary['csv'] = str(write_closures_csv(args.out, result.closures))
    evaluation = None
    if args.evaluate or args.plot is not None:
        if result.poses is None:
            raise BadDataset(
                f'bag {args.bag!r} has no pose for every submap (odometry {odom!r}); '
                'cannot evaluate or plot'
            )
        database = detector.config.database if hasattr(detector, 'config') else None
        evaluation = evaluate_closures(
            result.stamps_ns,
            result.poses,
            result.closures,
            exclude_recent_s=database.exclude_recent_s if database else 0.0,
            exclude_recent_n=database.exclude_recent_n if database else 0,
            threshold_m=args.threshold_m,
        )
        if args.evaluate:
            summary.update(evaluation.summary())
    if args.plot is not None:
        if args.plot:
            png = Path(args.plot)
        elif args.out:
            png = Path(args.out).with_suffix('.png')
        else:
            png = Path('loop_closures.png')
        summary['plot'] = str(
            plot_trajectory(
                png,
                result.stamps_ns,
                result.poses,
                result.closures,
                evaluation,
                title=Path(args.bag).name,
            )  # fmt: skip
        )
    if args.json:
        print_json(summary)
    else:
        line = (
            f'{summary["submaps"]} submaps ({summary["skipped"]} skipped), '
            f'{summary["closures"]} closures, median {summary["median_ms"]} ms per submap'
        )
        print(line)
        if args.evaluate and evaluation is not None:
            print(
                f'precision {_pct(evaluation.precision)} '
                f'({evaluation.true_closures}/{evaluation.num_closures} closures true), '
                f'recall {_pct(evaluation.recall)} '
                f'({evaluation.found_revisits}/{evaluation.num_revisits} revisits found)'
            )
        for key in ('csv', 'plot'):
            if key in summary:
                print(f'{key}: {summary[key]}')
    return 0


def _pct(value: float) -> str:
    import math

    return 'n/a' if not math.isfinite(value) else f'{100 * value:.1f}%'
