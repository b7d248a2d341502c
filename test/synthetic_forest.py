"""A tiny, fast synthetic forest sequence for the evaluation's own tests and examples.

Not the simulator (``forestlpr_ros.sim`` ray-casts a detailed forest); this one only needs to be
geometrically consistent so that a revisited place produces a similar submap: a fixed set of
trunks (vertical cylinders) on gently sloping ground, sampled around each pose of a trajectory
that goes round a loop several times. Points are sampled (no occlusion), denser near the sensor.

Frames: the world is z-up metres; a submap is in the sensor frame (origin at the sensor,
``sensor_height`` above the ground, x forward along the heading, z up), like Wild-Places
submaps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SyntheticForest:
    """Trunk positions (T, 2) and radii (T,) in metres, ground slope (2,) in m/m."""

    trunk_xy: np.ndarray
    trunk_radius: np.ndarray
    trunk_height: np.ndarray
    slope: np.ndarray

    def ground(self, xy: np.ndarray) -> np.ndarray:
        return xy @ self.slope


def make_forest(seed: int = 0, half_size: float = 80.0, density: float = 0.03) -> SyntheticForest:
    """Trunks uniformly at random over a square of side ``2 * half_size`` metres."""
    rng = np.random.default_rng(seed)
    count = int(density * (2 * half_size) ** 2)
    return SyntheticForest(
        trunk_xy=rng.uniform(-half_size, half_size, (count, 2)),
        trunk_radius=rng.uniform(0.08, 0.4, count),
        trunk_height=rng.uniform(6.0, 18.0, count),
        slope=rng.uniform(-0.04, 0.04, 2),
    )


def scan(
    forest: SyntheticForest,
    x: float,
    y: float,
    yaw: float,
    *,
    rng: np.random.Generator,
    num_points: int = 40_000,
    radius: float = 30.0,
    sensor_height: float = 1.5,
) -> np.ndarray:
    """A submap (num_points, 3) float32 in the sensor frame at world pose (x, y, yaw rad)."""
    centre = np.array([x, y])
    near = np.hypot(*(forest.trunk_xy - centre).T) < radius
    trunks = forest.trunk_xy[near]
    trunk_r = forest.trunk_radius[near]
    trunk_h = forest.trunk_height[near]
    n_ground = num_points // 3
    # ground: range ~ gamma so that most points are close, like a real scan
    r = np.minimum(rng.gamma(2.0, 5.0, n_ground), radius * 0.999)
    a = rng.uniform(-np.pi, np.pi, n_ground)
    g_xy = centre + np.stack([r * np.cos(a), r * np.sin(a)], 1)
    g_z = forest.ground(g_xy) + rng.normal(0, 0.03, n_ground)
    parts = [np.column_stack([g_xy, g_z])]
    n_trunk = num_points - n_ground
    if len(trunks):
        dist = np.hypot(*(trunks - centre).T)
        weight = (trunk_r + 0.1) / (1.0 + dist / 5.0)
        pick = rng.choice(len(trunks), n_trunk, p=weight / weight.sum())
        facing = np.arctan2(centre[1] - trunks[pick, 1], centre[0] - trunks[pick, 0])
        theta = facing + np.arcsin(rng.uniform(-1, 1, n_trunk))
        t_xy = trunks[pick] + trunk_r[pick, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
        t_z = forest.ground(trunks[pick]) + rng.uniform(0, 1, n_trunk) * trunk_h[pick]
        parts.append(np.column_stack([t_xy, t_z]))
    world = np.concatenate(parts)
    base_z = forest.ground(centre[None])[0] + sensor_height
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = world[:, 0] - x, world[:, 1] - y
    local = np.column_stack([c * dx + s * dy, -s * dx + c * dy, world[:, 2] - base_z])
    return local.astype(np.float32)


def loop_trajectory(
    num_submaps: int,
    laps: float = 2.0,
    radius: float = 20.0,
    seconds_per_submap: float = 10.0,
    *,
    seed: int = 0,
    jitter_m: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """A circle driven ``laps`` times: (stamps_ns (N,) int64, poses (N, 4, 4) float64)."""
    rng = np.random.default_rng(seed)
    phase = np.linspace(0, 2 * np.pi * laps, num_submaps, endpoint=False)
    xy = radius * np.stack([np.cos(phase), np.sin(phase)], 1) + rng.normal(
        0, jitter_m, (num_submaps, 2)
    )
    yaw = phase + np.pi / 2
    poses = np.tile(np.eye(4), (num_submaps, 1, 1))
    poses[:, 0, 0] = np.cos(yaw)
    poses[:, 0, 1] = -np.sin(yaw)
    poses[:, 1, 0] = np.sin(yaw)
    poses[:, 1, 1] = np.cos(yaw)
    poses[:, :2, 3] = xy
    stamps_ns = (1_700_000_000 + np.arange(num_submaps) * seconds_per_submap) * 1_000_000_000
    return stamps_ns.astype(np.int64), poses


def synthetic_sequence(
    forest: SyntheticForest,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    *,
    seed: int = 0,
    num_points: int = 40_000,
) -> list[np.ndarray]:
    """Submaps (list of (M, 3) float32) scanned at the given poses."""
    rng = np.random.default_rng(seed)
    yaws = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    return [
        scan(forest, float(p[0, 3]), float(p[1, 3]), float(yaw), rng=rng, num_points=num_points)
        for p, yaw in zip(poses, yaws)
    ]


__all__ = ['SyntheticForest', 'loop_trajectory', 'make_forest', 'scan', 'synthetic_sequence']
