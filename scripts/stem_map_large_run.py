"""Simulate a large inventoried forest: a synthetic stem map and a long walk through it.

Writes an inventory CSV (clustered stems, log-normal DBH, heights, kinds and leans measured
for some trees only, as in a field plot) and a walk (a meandering route bent around the
trunks, one pose every 0.5 m, 'stamp x y z qx qy qz qw'), then runs the simulator along it
with ``--stems`` and ``--trajectory`` and prints what it measured as JSON: submaps/s, peak
RSS and the RSS over the run (to show it stays bounded), and the CPU.

    python scripts/stem_map_large_run.py --out /tmp/stem_map_run
    python scripts/stem_map_large_run.py --out /tmp/x --hectares 0.16 --stems-per-ha 550 \\
        --walk-km 0 --inventory-only       # the small example of docs/
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import threading
import time
from pathlib import Path

import numpy as np


def synthetic_inventory(hectares: float, stems_per_ha: float, seed: int) -> dict[str, np.ndarray]:
    """Clustered stem positions (a Thomas process thinned to keep trunks apart) and traits."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    side = math.sqrt(hectares * 1e4)
    wanted = int(round(stems_per_ha * hectares))
    parents = rng.uniform(0.0, side, (max(wanted // 12, 1), 2))
    clustered = parents[rng.integers(0, parents.shape[0], 2 * wanted)] + rng.normal(
        0.0, 5.0, (2 * wanted, 2)
    )
    scattered = rng.uniform(0.0, side, (wanted, 2))
    candidates = np.concatenate([clustered, scattered])[rng.permutation(3 * wanted)]
    inside = np.all((candidates >= 0.0) & (candidates <= side), axis=1)
    candidates = candidates[inside]
    dbh = np.clip(0.25 * np.exp(rng.normal(0.0, 0.5, candidates.shape[0])), 0.07, 1.4)
    # greedy thinning: keep a candidate if it stands 0.8 m clear of the trunks kept before it
    tree = cKDTree(candidates)
    taken = np.zeros(candidates.shape[0], dtype=bool)
    keep = []
    for index in range(candidates.shape[0]):
        if len(keep) >= wanted:
            break
        near = tree.query_ball_point(candidates[index], 0.8 + 1.4)
        near = [k for k in near if taken[k]]
        if near:
            gap = np.linalg.norm(candidates[near] - candidates[index], axis=1)
            if np.any(gap < 0.8 + (dbh[near] + dbh[index]) / 2.0):
                continue
        taken[index] = True
        keep.append(index)
    keep = np.asarray(keep)
    xy, dbh = candidates[keep], np.round(dbh[keep], 3)
    n = xy.shape[0]
    height = 1.3 + 28.0 * (1.0 - np.exp(-dbh / 0.3)) * rng.uniform(0.85, 1.15, n)
    measured_height = rng.uniform(size=n) < 0.3
    conifer_share = 0.5 + 0.45 * np.sin(xy[:, 0] / 60.0) * np.cos(xy[:, 1] / 80.0)
    kind = np.where(rng.uniform(size=n) < conifer_share, 'conifer', 'broadleaf')
    kind = np.where(rng.uniform(size=n) < 0.1, '', kind)
    measured_lean = rng.uniform(size=n) < 0.2
    return {
        'x': np.round(xy[:, 0], 2),
        'y': np.round(xy[:, 1], 2),
        'dbh': dbh,
        'height': np.where(measured_height, np.round(height, 1), np.nan),
        'kind': kind,
        'lean_deg': np.where(measured_lean, np.round(np.abs(rng.normal(0, 4, n)), 1), np.nan),
        'lean_azimuth_deg': np.where(measured_lean, np.round(rng.uniform(0, 360, n)), np.nan),
    }


def write_inventory(path: Path, trees: dict[str, np.ndarray], hectares: float) -> None:
    from forestlpr_ros.io.atomic import atomic_write_text

    def cell(value) -> str:
        if isinstance(value, str):
            return value
        return '' if not np.isfinite(value) else f'{value:g}'

    names = ['x', 'y', 'dbh', 'height', 'kind', 'lean_deg', 'lean_azimuth_deg']
    lines = [
        f'# synthetic inventory: {trees["x"].shape[0]} stems over {hectares:g} ha; metres and '
        'degrees; empty cells were not measured',
        'tree_id,' + ','.join(names),
    ]
    for index in range(trees['x'].shape[0]):
        lines.append(f'{index + 1},' + ','.join(cell(trees[name][index]) for name in names))
    atomic_write_text(path, '\n'.join(lines) + '\n')


def meandering_walk(
    trees: dict[str, np.ndarray], side: float, length_m: float, seed: int
) -> np.ndarray:
    """A smooth wandering path (n, 2) inside the square, bent around the trunks."""
    from forestlpr_ros.sim.trajectory import avoid_obstacles

    rng = np.random.default_rng(seed + 1)
    step = 0.2
    count = int(length_m / step)
    position = np.array([side / 2.0, side / 2.0])
    heading = rng.uniform(0.0, 2.0 * np.pi)
    turn = 0.0
    path = np.empty((count, 2))
    for index in range(count):
        turn = 0.97 * turn + rng.normal(0.0, 0.004)
        to_centre = np.array([side / 2.0, side / 2.0]) - position
        margin = min(position.min(), side - position.max())
        if margin < 25.0:  # steer back towards the middle near the edge
            wanted = math.atan2(to_centre[1], to_centre[0])
            turn += 0.02 * math.sin(wanted - heading)
        heading += turn
        position = position + step * np.array([math.cos(heading), math.sin(heading)])
        path[index] = position
    centres = np.stack([trees['x'], trees['y']], 1)
    radii = trees['dbh'] * 0.65
    hard = np.ones(centres.shape[0], dtype=bool)
    return avoid_obstacles(path, centres, radii, hard, 0.7, closed=False)


def write_walk(path: Path, walk: np.ndarray, speed_mps: float = 1.0) -> int:
    """Poses every 0.5 m of the walk as 'stamp x y z qx qy qz qw' (body poses, z ignored)."""
    from forestlpr_ros.io.atomic import atomic_write_text

    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(walk, axis=0), axis=1))])
    targets = np.arange(0.0, travelled[-1], 0.5)
    x = np.interp(targets, travelled, walk[:, 0])
    y = np.interp(targets, travelled, walk[:, 1])
    yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    lines = ['# stamp_s x y z qx qy qz qw']
    for t, xi, yi, a in zip(targets / speed_mps, x, y, yaw):
        lines.append(
            f'{t:.3f} {xi:.3f} {yi:.3f} 0 0 0 {math.sin(a / 2):.6f} {math.cos(a / 2):.6f}'
        )
    atomic_write_text(path, '\n'.join(lines) + '\n')
    return targets.shape[0]


def rss_mib() -> float:
    with open('/proc/self/statm') as handle:
        return int(handle.read().split()[1]) * resource.getpagesize() / 2**20


def cpu_model() -> str:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', required=True, help='folder for the inputs and the dataset')
    parser.add_argument('--hectares', type=float, default=40.0)
    parser.add_argument('--stems-per-ha', type=float, default=1000.0)
    parser.add_argument('--walk-km', type=float, default=3.0)
    parser.add_argument('--submaps', type=int, default=None, help='first N submaps only')
    parser.add_argument('--preset', default='venman')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    parser.add_argument('--inventory-only', action='store_true', help='write the CSV only')
    args = parser.parse_args()

    from forestlpr_ros.config import parse_override, with_overrides
    from forestlpr_ros.sim.config import preset
    from forestlpr_ros.sim.dataset import simulate_dataset

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    trees = synthetic_inventory(args.hectares, args.stems_per_ha, args.seed)
    stems_path = out / 'stems.csv'
    write_inventory(stems_path, trees, args.hectares)
    if args.inventory_only:
        print(json.dumps({'stems': str(stems_path), 'count': int(trees['x'].shape[0])}))
        return
    side = math.sqrt(args.hectares * 1e4)
    walk_path = out / 'walk.txt'
    poses = write_walk(walk_path, meandering_walk(trees, side, args.walk_km * 1000.0, args.seed))
    inputs_s = time.perf_counter() - start

    config = preset(args.preset)
    if args.set:
        config = with_overrides(config, dict(parse_override(item) for item in args.set))
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(2.0):
            samples.append((time.perf_counter() - start, rss_mib()))

    sampler = threading.Thread(target=sample, daemon=True)
    rss_before = rss_mib()
    sampler.start()
    tic = time.perf_counter()
    folders = simulate_dataset(
        out / 'dataset',
        config,
        sequences=1,
        submaps=args.submaps,
        seed=args.seed,
        trajectory=walk_path,
        stems=stems_path,
        progress=True,
    )
    wall = time.perf_counter() - tic
    done.set()
    sampler.join()
    count = sum(len(list((f / 'Clouds').glob('*.pcd'))) for f in folders)
    quarters = [
        samples[min(len(samples) - 1, int(q * len(samples)))][1] for q in (0.25, 0.5, 0.75)
    ]
    print(
        json.dumps(
            {
                'stems': int(trees['x'].shape[0]),
                'hectares': args.hectares,
                'walk_km': args.walk_km,
                'trajectory_poses': poses,
                'preset': args.preset,
                'submaps': count,
                'seconds': round(wall, 1),
                'submaps_per_s': round(count / wall, 2),
                'inputs_s': round(inputs_s, 1),
                'peak_rss_mib': round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                'rss_before_mib': round(rss_before),
                'rss_at_quarters_mib': [round(v) for v in quarters] if samples else [],
                'cpu': cpu_model(),
                'load_average_1min_at_end': round(os.getloadavg()[0], 2),
            },
            indent=1,
        )
    )


if __name__ == '__main__':
    main()
