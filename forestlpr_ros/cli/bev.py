"""`forestlpr bev CLOUD --out slices.png [--npy slices.npy]`: a submap's BEV density slices.

Preprocess one point cloud (.pcd or float32 .bin in the sensor frame: denoise, CSF ground,
height above ground, 1-6 m band) and write its BEV density slices side by side as a PNG
(forward +x up, left +y on the left).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from forestlpr_ros.cli.common import add_config_options, config_from_args

SUMMARY = "write a point cloud's BEV density slices as a picture (and .npy)"

EPILOG = """examples:
  forestlpr bev submap.pcd --out slices.png
  forestlpr bev 000123.bin --out slices.png --npy slices.npy --set bev.num_slices=4
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('cloud', metavar='CLOUD', help='point cloud file (.pcd or .bin)')
    parser.add_argument('--out', required=True, metavar='PNG', help='picture to write')
    parser.add_argument(
        '--npy', metavar='NPY', help='also write the slices, (S, G, G) float32 in [0, 1]'
    )
    add_config_options(parser)
    parser.set_defaults(func=run)


def read_cloud(path: str | Path):
    """Points (N,3) float32 of a .pcd or .bin file (BadPointCloud for other suffixes)."""
    from forestlpr_ros.errors import BadPointCloud

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == '.pcd':
        from forestlpr_ros.io.pcd import read_pcd_xyz

        return read_pcd_xyz(path)
    if suffix == '.bin':
        from forestlpr_ros.io.kitti_bin import read_bin

        return read_bin(path)[:, :3]
    raise BadPointCloud(
        f'unknown point cloud format {suffix!r} of {str(path)!r}: use .pcd or .bin'
    )


def run(args: argparse.Namespace) -> int:
    import io

    import numpy as np

    from forestlpr_ros.bev import bev_counts
    from forestlpr_ros.bev.plot import save_slices_png, slice_labels
    from forestlpr_ros.frontend import Frontend
    from forestlpr_ros.io.atomic import atomic_write_bytes

    config = config_from_args(args)
    points = read_cloud(args.cloud)
    seen = Frontend(config).run(points)
    result, slices = seen.result, seen.slices
    counts = bev_counts(result.points, config.bev)
    title = (
        f'{Path(args.cloud).name}: {len(points)} points, {len(result.ground)} ground, '
        f'{len(result.points)} in the band'
    )
    save_slices_png(slices, args.out, config.bev, title=title)
    print(f'wrote {args.out}')
    if args.npy:
        buffer = io.BytesIO()
        np.save(buffer, slices)
        atomic_write_bytes(args.npy, buffer.getvalue())
        print(f'wrote {args.npy} {tuple(slices.shape)} float32')
    per_slice = ', '.join(
        f'{label}: {int(n)}' for label, n in zip(slice_labels(config.bev), counts.sum((1, 2)))
    )
    print(
        f'{len(points)} points -> {len(result.points)} in '
        f'{config.preprocess.h_min:g}-{config.preprocess.h_max:g} m ({per_slice}); '
        f'preprocessing {result.timings_ms["total"]:.0f} ms'
    )
    return 0
