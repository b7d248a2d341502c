"""Synthetic forest LiDAR benchmark: procedural worlds, a simulated VLP-16, routes with revisits.

Entry points (see :mod:`forestlpr_ros.sim.dataset`):

- :func:`simulate_sequence` -- one sequence in memory: (stamp_ns, points (N, 3) float32,
  pose (4, 4)) per submap;
- :func:`build_sequence` -- the same as a :class:`~forestlpr_ros.sim.submaps.SubmapSimulator`
  (keyframe poses without simulating, chosen keyframes only, labels and intensity);
- :func:`simulate_dataset` -- sequences written in the Wild-Places layout (and bags);
- :func:`~forestlpr_ros.sim.world.world_at` -- the world of a seed at a month;
- :func:`~forestlpr_ros.sim.config.preset` -- 'venman', 'karawatha', 'anymal', 'botanic'.
- :func:`~forestlpr_ros.sim.stems.read_stem_map` -- a real inventory's trees (``stems=``
  of the entry points above) in place of the procedural ones.

Only numpy and scipy are needed to import this package; open3d is imported when rays are
cast.
"""

from forestlpr_ros.sim.config import PRESETS, SimConfig, preset
from forestlpr_ros.sim.dataset import (
    SimSubmap,
    build_sequence,
    simulate_dataset,
    simulate_sequence,
)
from forestlpr_ros.sim.world import world_at

__all__ = [
    'PRESETS',
    'SimConfig',
    'SimSubmap',
    'build_sequence',
    'preset',
    'simulate_dataset',
    'simulate_sequence',
    'world_at',
]
