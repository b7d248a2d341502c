"""`forestlpr simulate`: write a synthetic forest LiDAR dataset (Wild-Places layout, bags).

Scan procedural forests with a simulated VLP-16 along routes that revisit places, accumulate
1 s windows into 60 m submaps and write them in the Wild-Places layout
<out>/<env>/<seq>/Clouds/<stamp_ns>.pcd + poses.csv.
"""

from __future__ import annotations

import argparse

SUMMARY = 'simulate a forest LiDAR dataset (submaps, poses, bags)'

EPILOG = """examples:
  forestlpr simulate --preset anymal --sequences 2 --submaps 300 --seed 7 --out data/sim
  forestlpr simulate --preset karawatha --submaps 200 --out data/sim --bag --plot
  forestlpr simulate --preset venman --trajectory walk.txt --out data/sim --format bin
  forestlpr simulate --preset botanic --out data/sim --set submap.voxel_size_m=0.1
  forestlpr simulate --preset venman --stems plot.csv --trajectory walk.txt --out data/sim
  forestlpr simulate --preset anymal --stems docs/stem_map_example.csv --out sim --plot

Sequence i scans the same world at months 0, 6, 14, ... (--set 'months=[0, 3]') along the
preset's route plan: the base route, the same route reversed, an alternative route through
overlapping ground. A trajectory file has lines 'stamp x y z qx qy qz qw' (or is a
Wild-Places pose CSV); its poses are the platform's (--trajectory-as body: the body stands on
the terrain, the preset's mount and motion apply) or the sensor's (--trajectory-as sensor).
A stem map (--stems) is a CSV with a header naming at least x, y, dbh (metres, the frame
of the trajectory or route), optionally height, kind or species (conifer / broadleaf),
lean_deg, lean_azimuth_deg: those trees stand exactly there, the rest is drawn from the
preset; generated routes are laid inside its extent. A bad file is reported with its row and
column and nothing is written. The same arguments always write the same bytes.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from forestlpr_ros.sim.config import PRESETS

    parser.add_argument('--preset', choices=sorted(PRESETS), default='anymal', help='environment')
    parser.add_argument('--sequences', type=int, default=2, help='sequences (default 2)')
    parser.add_argument(
        '--submaps',
        type=int,
        default=None,
        help='submaps per sequence (default 300; a trajectory file: all it allows)',
    )
    parser.add_argument('--seed', type=int, default=0, help='world and route seed (default 0)')
    parser.add_argument('--out', required=True, metavar='DIR', help='output root folder')
    parser.add_argument('--format', choices=('pcd', 'bin'), default='pcd', help='cloud files')
    parser.add_argument(
        '--bag', action='store_true', help='also write a rosbag2 MCAP per sequence'
    )
    parser.add_argument('--plot', action='store_true', help='write the stem map and BEV slices')
    parser.add_argument('--trajectory', metavar='FILE', help='follow this pose file')
    parser.add_argument(
        '--stems',
        metavar='FILE',
        help="a forest inventory's stem map (CSV: x, y, dbh, ...) whose trees replace the "
        "preset's",
    )
    parser.add_argument(
        '--trajectory-as',
        choices=('body', 'sensor'),
        default='body',
        help='what the trajectory poses are (default body)',
    )
    parser.add_argument(
        '--set',
        metavar='KEY=VALUE',
        action='append',
        default=[],
        help='override a simulator setting, e.g. --set trees.density_per_ha=900',
    )
    parser.add_argument('--json', action='store_true', help='print a JSON summary')
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from forestlpr_ros.cli.common import print_json
    from forestlpr_ros.config import parse_override, with_overrides
    from forestlpr_ros.errors import BadConfig
    from forestlpr_ros.sim.config import preset
    from forestlpr_ros.sim.dataset import simulate_dataset

    config = preset(args.preset)
    overrides = dict(parse_override(item) for item in args.set)
    if overrides:
        config = with_overrides(config, overrides)
    submaps = args.submaps
    if submaps is None and args.trajectory is None:
        submaps = 300
    if submaps is not None and submaps < 1:
        raise BadConfig(f'--submaps must be >= 1, got {submaps!r}')
    start = time.perf_counter()
    folders = simulate_dataset(
        args.out,
        config,
        sequences=args.sequences,
        submaps=submaps,
        seed=args.seed,
        fmt=args.format,
        bag=args.bag,
        plot=args.plot,
        trajectory=args.trajectory,
        trajectory_as=args.trajectory_as,
        stems=args.stems,
        progress=True,
    )
    elapsed = time.perf_counter() - start
    counts = [len(list((folder / 'Clouds').glob(f'*.{args.format}'))) for folder in folders]
    if args.json:
        print_json(
            {
                'preset': args.preset,
                'seed': args.seed,
                'sequences': [str(folder) for folder in folders],
                'submaps': counts,
                'seconds': round(elapsed, 2),
                **({'stems': args.stems} if args.stems else {}),
            }
        )
    else:
        for folder, count in zip(folders, counts):
            print(f'{folder}: {count} submaps')
        print(f'{sum(counts)} submaps in {elapsed:.1f} s')
    return 0
