"""The simulator's public entry points: in-memory sequences and Wild-Places-layout datasets.

Sequence ``i`` of an environment scans the same world (one seed) at ``config.month_of(i)``
months, along the route that ``config.route.plan`` gives it (the base route, the same route
reversed, an alternative route through overlapping ground), so that submaps of different
sequences re-localise against each other. Everything is a pure function of the arguments:
two runs with the same seed write the same bytes.

On disk (read back by :mod:`forestlpr_ros.io.dataset`)::

    <out>/<env>/simulation.yaml                 the configuration and seed used
    <out>/<env>/<seq>/Clouds/<stamp_ns>.pcd     binary_compressed x y z (or .bin x y z i)
    <out>/<env>/<seq>/poses.csv                 %time,x,y,z,qx,qy,qz,qw (world_T_submap)
    <out>/<env>/<seq>/bag/                      with bag=True: rosbag2 MCAP, /submap + /odom
    <out>/<env>/plots/                          with plot=True: stem map, BEV slices

With a stem map (``stems``, see :mod:`forestlpr_ros.sim.stems`) the trees are the
inventory's and generated routes are laid inside its extent.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from forestlpr_ros.errors import BadConfig
from forestlpr_ros.sim.config import SimConfig, preset
from forestlpr_ros.sim.layout import World
from forestlpr_ros.sim.stems import StemMap, StemMapWorld, make_world
from forestlpr_ros.sim.submaps import SimulatedSubmap, SubmapSimulator
from forestlpr_ros.sim.trajectory import (
    generate_route,
    read_trajectory_file,
    sequence_start_ns,
    trajectory_from_poses,
)

LOG = logging.getLogger(__name__)
FORMATS = ('pcd', 'bin')
# pose-file stamps below this (~11.6 days) are relative times, not epoch stamps
RELATIVE_STAMP_LIMIT_NS = 10**15


class SimSubmap(NamedTuple):
    """A simulated submap: key-scan stamp (int ns), points (N, 3) float32 in the submap frame
    (level, sensor at the origin), ground-truth pose world_T_submap (4, 4) float64."""

    stamp_ns: int
    points: np.ndarray
    pose: np.ndarray


def resolve_config(preset_or_config: str | SimConfig) -> SimConfig:
    """A preset name or a :class:`SimConfig` -> a :class:`SimConfig`."""
    if isinstance(preset_or_config, SimConfig):
        return preset_or_config
    if isinstance(preset_or_config, str):
        return preset(preset_or_config)
    raise BadConfig(f'expected a preset name or a SimConfig, got {preset_or_config!r}')


def sequence_name(sequence: int) -> str:
    """Folder name of sequence ``sequence`` (0-based): '01', '02', ..."""
    return f'{sequence + 1:02d}'


def route_length_m(config: SimConfig, submaps: int) -> float:
    """Path length a generated route needs for ``submaps`` keyframes plus the window ends."""
    run_in = config.route.speed_mps * (1.0 + config.route.speed_variation) * config.submap.window_s
    return max(submaps - 1, 0) * config.submap.keyframe_spacing_m * 1.02 + 2.0 * run_in + 2.0


def build_sequence(
    preset_or_config: str | SimConfig = 'anymal',
    *,
    seed: int = 0,
    sequence: int = 0,
    submaps: int | None = 100,
    trajectory: str | os.PathLike | None = None,
    trajectory_as: str = 'body',
    world: World | None = None,
    stems: str | os.PathLike | StemMap | None = None,
) -> SubmapSimulator:
    """The simulator of one sequence (iterate it for :class:`SimulatedSubmap` with labels).

    ``trajectory``: a pose file to follow instead of a generated route (see
    :func:`forestlpr_ros.sim.trajectory.read_trajectory_file`); ``trajectory_as`` 'body' or
    'sensor' (see :func:`~forestlpr_ros.sim.trajectory.trajectory_from_poses`). ``submaps``
    None with a trajectory file: every keyframe the file allows. ``world``: reuse a
    :class:`World` (same config and seed) to share its cached tiles between sequences.
    ``stems``: a stem map (CSV path or :class:`~forestlpr_ros.sim.stems.StemMap`) whose
    trees replace the procedural ones; a generated route must fit inside its extent.
    """
    config = resolve_config(preset_or_config)
    if submaps is not None and submaps < 1:
        raise BadConfig(f'submaps must be >= 1, got {submaps!r}')
    if sequence < 0:
        raise BadConfig(f'sequence must be >= 0, got {sequence!r}')
    if world is None:
        world = make_world(config, seed, stems)
    elif world.seed != int(seed) or world.config is not config:
        raise BadConfig('world was built for another seed or configuration')
    elif stems is not None and getattr(world, 'stem_map', None) is not stems:
        raise BadConfig('give the stem map or a world built with it, not both')
    area = world.stem_map.extent if isinstance(world, StemMapWorld) else None
    months = config.month_of(sequence)
    state = world.at(months)
    start_ns = sequence_start_ns(months, sequence)
    if trajectory is not None:
        stamps, poses = read_trajectory_file(trajectory)
        if stamps[0] < RELATIVE_STAMP_LIMIT_NS:
            # times from zero (not epoch stamps): start at the sequence's date instead, so
            # sequences are months apart and file names read back as nanoseconds
            stamps = stamps - stamps[0] + start_ns
        motion_path = trajectory_from_poses(
            stamps, poses, config, state, seed, sequence, poses_are=trajectory_as
        )
    else:
        if submaps is None:
            raise BadConfig('submaps must be given for a generated route')
        motion_path = generate_route(
            config, state, seed, sequence, route_length_m(config, submaps), start_ns, area
        )
    simulator = SubmapSimulator(state, motion_path, config, seed, sequence, submaps)
    if area is not None and trajectory is not None:
        _warn_outside(simulator, world.stem_map, sequence)
    return simulator


def _warn_outside(simulator: SubmapSimulator, stem_map: StemMap, sequence: int) -> None:
    """A real walk may start outside the inventoried plot; say how much of it does."""
    x0, y0, x1, y1 = stem_map.extent
    xy = simulator.keyframe_poses()[:, :2, 3]
    outside = (xy[:, 0] < x0) | (xy[:, 0] > x1) | (xy[:, 1] < y0) | (xy[:, 1] > y1)
    if outside.any():
        LOG.warning(
            'sequence %s: %d of %d submaps lie outside the stem map (x [%.1f, %.1f] '
            'y [%.1f, %.1f]): no trees there',
            sequence_name(sequence),
            int(outside.sum()),
            outside.size,
            x0,
            x1,
            y0,
            y1,
        )


def simulate_sequence(
    preset_or_config: str | SimConfig = 'anymal', **options: Any
) -> Iterator[SimSubmap]:
    """Simulate one sequence in memory, yielding (stamp_ns, points (N, 3) float32, pose);
    ``options`` are :func:`build_sequence`'s (seed, sequence, submaps, trajectory, ...)."""
    for submap in build_sequence(preset_or_config, **options):
        yield SimSubmap(submap.stamp_ns, submap.points, submap.pose)


def _write_cloud(path: Path, submap: SimulatedSubmap, fmt: str) -> None:
    if fmt == 'pcd':
        from forestlpr_ros.io.pcd import write_pcd

        write_pcd(path, submap.points, encoding='binary_compressed')
    else:
        from forestlpr_ros.io.kitti_bin import write_bin

        values = np.concatenate([submap.points, submap.intensity[:, None]], axis=1)
        write_bin(path, values.astype(np.float32))


def simulate_dataset(
    out_dir: str | os.PathLike,
    preset_or_config: str | SimConfig = 'anymal',
    sequences: int = 2,
    submaps: int | None = 300,
    seed: int = 0,
    *,
    fmt: str = 'pcd',
    bag: bool = False,
    plot: bool = False,
    trajectory: str | os.PathLike | None = None,
    trajectory_as: str = 'body',
    stems: str | os.PathLike | StemMap | None = None,
    progress: bool = False,
) -> list[Path]:
    """Write ``sequences`` sequences of ``submaps`` submaps each; returns their folders.

    ``fmt`` 'pcd' (binary_compressed x y z) or 'bin' (float32 x y z intensity); ``bag`` also
    writes a rosbag2 MCAP per sequence; ``plot`` writes pictures (stem map with the
    trajectories and submap positions, one submap's BEV slices); ``stems`` a stem map whose
    trees replace the procedural ones. Every input (stem map, trajectory file, routes) is
    checked before anything is written. Existing cloud files of the same names are replaced.
    """
    from forestlpr_ros.config import dump_config
    from forestlpr_ros.io.atomic import atomic_write_text
    from forestlpr_ros.io.poses import write_poses_csv

    config = resolve_config(preset_or_config)
    if fmt not in FORMATS:
        raise BadConfig(f'format must be one of {list(FORMATS)!r}, got {fmt!r}')
    if sequences < 1:
        raise BadConfig(f'sequences must be >= 1, got {sequences!r}')
    world = make_world(config, seed, stems)
    one_sequence = functools.partial(
        build_sequence, config, seed=seed, submaps=submaps, world=world
    )
    pending: list[SubmapSimulator | None] = [
        one_sequence(sequence=index, trajectory=trajectory, trajectory_as=trajectory_as)
        for index in range(sequences)
    ]
    paths = [simulator.trajectory.path_xy() for simulator in pending]
    total = sum(len(simulator) for simulator in pending)
    env_dir = Path(out_dir) / config.name
    env_dir.mkdir(parents=True, exist_ok=True)
    header = (
        f'# forestlpr simulate: environment {config.name!r}, seed {int(seed)}, '
        f'{sequences} sequence(s), months {[config.month_of(i) for i in range(sequences)]}\n'
    )
    if isinstance(world, StemMapWorld):
        stem_map = world.stem_map
        header += (
            f'# stem map {stem_map.source!r}: {stem_map.describe()}, sha256 {stem_map.digest}\n'
        )
    atomic_write_text(env_dir / 'simulation.yaml', header + dump_config(config))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit='submap', desc=f'simulate {config.name}')
    folders: list[Path] = []
    routes: list[np.ndarray] = []
    example: SimulatedSubmap | None = None
    try:
        for sequence in range(sequences):
            # released once written: a finished sequence's tile meshes are not kept
            simulator, pending[sequence] = pending[sequence], None
            folder = env_dir / sequence_name(sequence)
            clouds_dir = folder / 'Clouds'
            clouds_dir.mkdir(parents=True, exist_ok=True)
            stamps, poses, cloud_paths = [], [], []
            for submap in simulator:
                path = clouds_dir / f'{submap.stamp_ns}.{fmt}'
                _write_cloud(path, submap, fmt)
                stamps.append(submap.stamp_ns)
                poses.append(submap.pose)
                cloud_paths.append(path)
                if example is None and submap.index == len(simulator) // 2:
                    example = submap
                if bar is not None:
                    bar.update(1)
            stamps_arr = np.asarray(stamps, dtype=np.int64)
            poses_arr = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
            write_poses_csv(folder / 'poses.csv', stamps_arr, poses_arr)
            if bag:
                _write_bag(folder / 'bag', stamps_arr, poses_arr, cloud_paths)
            routes.append(poses_arr[:, :2, 3])
            folders.append(folder)
            LOG.info('sequence %s: %d submaps in %s', sequence_name(sequence), len(stamps), folder)
    finally:
        if bar is not None:
            bar.close()
    if plot:
        from forestlpr_ros.sim.plot import plot_dataset

        plot_dataset(env_dir / 'plots', world.at(config.month_of(0)), paths, routes, example)
    return folders


def _write_bag(path: Path, stamps: np.ndarray, poses: np.ndarray, cloud_paths: list[Path]) -> None:
    """One MCAP bag per sequence, clouds read back from disk one at a time."""
    from forestlpr_ros.io.bag import write_sequence_bag
    from forestlpr_ros.io.dataset import load_cloud_xyz

    clouds = (load_cloud_xyz(p) for p in cloud_paths)
    write_sequence_bag(path, stamps, clouds, poses, storage='mcap', overwrite=True)


__all__ = [
    'SimSubmap',
    'build_sequence',
    'resolve_config',
    'route_length_m',
    'sequence_name',
    'simulate_dataset',
    'simulate_sequence',
]
