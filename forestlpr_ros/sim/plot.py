"""Pictures of a simulated environment: the stem map with the trajectories, and BEV slices.

Matplotlib with the Agg backend; files are written atomically as PNG.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from forestlpr_ros.io.atomic import atomic_write_bytes
from forestlpr_ros.sim.submaps import SimulatedSubmap
from forestlpr_ros.sim.world import WorldState


def render_stem_map(
    state: WorldState,
    paths: list[np.ndarray],
    submaps: list[np.ndarray],
    margin: float = 15.0,
) -> bytes:
    """PNG of the stems (circles scaled by DBH; fallen trees as crosses), the trajectories
    and the submap positions.

    ``paths``: per sequence the trajectory (n, 2), ``submaps``: per sequence the submap
    positions (m, 2), world frame (metres). A stem map's whole extent is shown.
    """
    import matplotlib

    matplotlib.use('Agg')
    from matplotlib.figure import Figure

    everything = np.concatenate([p for p in paths + submaps if len(p)] or [np.zeros((1, 2))])
    lo = everything.min(axis=0) - margin
    hi = everything.max(axis=0) + margin
    stem_map = getattr(state.world, 'stem_map', None)
    if stem_map is not None:
        x0, y0, x1, y1 = stem_map.extent
        lo = np.minimum(lo, [x0 - 2.0, y0 - 2.0])
        hi = np.maximum(hi, [x1 + 2.0, y1 + 2.0])
    stems = state.stems(lo[0], lo[1], hi[0], hi[1])
    figure = Figure(figsize=(8, 8 * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0) + 0.5), dpi=110)
    axis = figure.subplots()
    standing = stems.state == 0
    # trunks drawn 3x their true size (a DBH is invisible at map scale), at least 1 pt wide
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
    points_per_m = 0.8 * 72.0 * 8.0 / span
    diameter_pt = np.maximum(stems.dbh[standing] * points_per_m * 3.0, 1.0)
    axis.scatter(
        stems.x[standing],
        stems.y[standing],
        s=diameter_pt**2,
        c=stems.height[standing],
        cmap='Greens',
        vmin=0.0,
        vmax=35.0,
        edgecolors='k',
        linewidths=0.3 if span <= 300.0 else 0.0,
        label='stems (size: DBH, colour: height)',
    )
    axis.scatter(
        stems.x[~standing], stems.y[~standing], marker='x', c='brown', s=12, label='fallen'
    )
    for index, (path, positions) in enumerate(zip(paths, submaps)):
        colour = f'C{index % 10}'
        if len(path):
            label = f'sequence {index + 1:02d}'
            axis.plot(path[:, 0], path[:, 1], lw=1.0, color=colour, alpha=0.8, label=label)
            axis.plot(path[0, 0], path[0, 1], 'o', ms=4, color='k')
        if len(positions):
            axis.scatter(positions[:, 0], positions[:, 1], s=4, color=colour, zorder=3)
    axis.set_xlim(lo[0], hi[0])
    axis.set_ylim(lo[1], hi[1])
    axis.set_aspect('equal')
    axis.set_xlabel('x [m]')
    axis.set_ylabel('y [m]')
    source = f' ({Path(stem_map.source).name})' if stem_map is not None else ''
    axis.set_title(
        f'{state.config.name}: stem map{source} at month {state.months:g}, '
        f'trajectories and submaps (dots)'
    )
    legend = axis.legend(loc='upper right', fontsize=7)
    for handle in legend.legend_handles:
        if hasattr(handle, 'set_sizes'):
            handle.set_sizes([20.0])
    buffer = io.BytesIO()
    figure.savefig(buffer, format='png')
    return buffer.getvalue()


def submap_slices(points: np.ndarray, config=None) -> tuple[np.ndarray, object]:
    """BEV density slices of a submap through the real pipeline (CSF, height, density).

    Returns (slices (S, G, G) float32, the BevConfig used).
    """
    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.frontend import Frontend

    config = config or ForestLPRConfig()
    return Frontend(config).slices(points), config.bev


def plot_dataset(
    folder: Path,
    state: WorldState,
    paths: list[np.ndarray],
    submaps: list[np.ndarray],
    example: SimulatedSubmap | None,
) -> list[Path]:
    """Write ``stem_map.png`` and (given an example submap) ``bev_slices.png``; their paths.

    ``paths`` and ``submaps``: per sequence the trajectory and the submap positions (n, 2).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / 'stem_map.png']
    atomic_write_bytes(written[0], render_stem_map(state, paths, submaps))
    if example is not None:
        from forestlpr_ros.bev.plot import render_slices_png

        slices, bev = submap_slices(example.points)
        title = f'{state.config.name} submap {example.stamp_ns} ({example.points.shape[0]} points)'
        written.append(folder / 'bev_slices.png')
        atomic_write_bytes(written[1], render_slices_png(slices, bev, title))
    return written
