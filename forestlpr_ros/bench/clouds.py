"""Fast, deterministic synthetic forest-like submaps for benchmarks and tests.

A real handheld Wild-Places submap (docs/design.md §4) has ~300k points, is 60 m across, spans
z from about -2 m to 20 m in the sensor frame and is dominated by close points (median
horizontal distance from the sensor 6.3 m, 90th percentile 15 m, 99th 26 m). This module
builds a cloud with the same gross statistics from simple parts, all in numpy:

- a tilted, bumpy terrain ``z = -sensor_height + g . (x, y) + sum_i A_i sin(k_i . (x, y) +
  phi_i)`` (:class:`Terrain`), sampled with a gamma(2) distribution of horizontal range so
  that most points lie near the sensor, plus a few centimetres of litter roughness;
- tree trunks: vertical cylinders of diameter 0.1-0.8 m, only their half facing the sensor,
  more points on near and thick trunks;
- shrubs (ellipsoids up to ~2.4 m above the terrain), loose understorey foliage blobs in
  the 1-6 m band and canopy blobs 7-19 m above the terrain;
- a small fraction of isolated outliers (in the air and a few below the terrain, like
  multipath returns) that denoising should remove.

The frame is the submap frame of the pipeline: sensor at the origin, x forward, y left, z up,
metres. Everything is drawn from ``numpy.random.default_rng(seed)``, so a seed gives the same
cloud on every machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Label values of :attr:`ForestScene.labels`.
GROUND, SHRUB, TRUNK, CANOPY, OUTLIER, FOLIAGE = 0, 1, 2, 3, 4, 5


@dataclass(frozen=True)
class Terrain:
    """Ground height z(x, y) in metres: a tilted plane plus a few sinusoidal bumps."""

    offset: float
    gradient: tuple[float, float]
    amplitudes: tuple[float, ...]
    wave_vectors: tuple[tuple[float, float], ...]
    phases: tuple[float, ...]

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain height (float64, shape of ``x``) at horizontal positions ``x``, ``y`` (m)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = self.offset + self.gradient[0] * x + self.gradient[1] * y
        for amplitude, (kx, ky), phase in zip(self.amplitudes, self.wave_vectors, self.phases):
            z = z + amplitude * np.sin(kx * x + ky * y + phase)
        return z


def random_terrain(rng: np.random.Generator, sensor_height: float = 1.5) -> Terrain:
    """A terrain tilted by 2-4 degrees with three bumps of 0.15-0.4 m, 8-25 m wavelength."""
    slope = rng.uniform(0.035, 0.07)
    direction = rng.uniform(-np.pi, np.pi)
    wavelengths = rng.uniform(8.0, 25.0, 3)
    angles = rng.uniform(-np.pi, np.pi, 3)
    wave_numbers = 2 * np.pi / wavelengths
    return Terrain(
        offset=-sensor_height,
        gradient=(float(slope * np.cos(direction)), float(slope * np.sin(direction))),
        amplitudes=tuple(float(a) for a in rng.uniform(0.15, 0.4, 3)),
        wave_vectors=tuple(
            (float(k * np.cos(a)), float(k * np.sin(a))) for k, a in zip(wave_numbers, angles)
        ),
        phases=tuple(float(p) for p in rng.uniform(-np.pi, np.pi, 3)),
    )


@dataclass(frozen=True)
class ForestScene:
    """A synthetic submap with what made it: points (N,3) float32, labels (N,) uint8."""

    points: np.ndarray
    labels: np.ndarray
    terrain: Terrain
    trunk_xy: np.ndarray  # (T, 2) float64 trunk axis positions, m
    trunk_radius: np.ndarray  # (T,) float64, m


def _ball_offsets(
    rng: np.random.Generator, balls: int, count: int, radial_power: float
) -> tuple[np.ndarray, np.ndarray]:
    """(ball index (count,), offsets (count, 3) in the unit ball) of points scattered over
    ``balls`` balls; the radius is uniform ** ``radial_power`` (1/3: uniform in volume)."""
    which = rng.integers(0, balls, count)
    offsets = rng.normal(size=(len(which), 3))
    offsets /= np.linalg.norm(offsets, axis=1, keepdims=True)
    offsets *= rng.random((len(which), 1)) ** radial_power
    return which, offsets


def _ranges(rng: np.random.Generator, n: int, half_size: float, scale: float) -> np.ndarray:
    """n horizontal positions (n,2) with gamma(2, scale) range, inside the square, r >= 1 m."""
    out = np.empty((0, 2))
    while len(out) < n:
        m = int((n - len(out)) * 1.3) + 16
        r = rng.gamma(2.0, scale, m)
        theta = rng.uniform(-np.pi, np.pi, m)
        xy = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
        keep = (r >= 1.0) & (np.abs(xy) <= half_size).all(axis=1)
        out = np.concatenate([out, xy[keep]])
    return out[:n]


def _split(total: int, fractions: dict[int, float]) -> dict[int, int]:
    counts = {label: int(total * f) for label, f in fractions.items()}
    counts[TRUNK] += total - sum(counts.values())
    return counts


def forest_scene(
    num_points: int = 300_000,
    seed: int = 0,
    *,
    half_size: float = 30.0,
    sensor_height: float = 1.5,
    range_scale: float = 3.6,
    tree_density: float = 0.035,
    outlier_fraction: float = 0.001,
    terrain: Terrain | None = None,
) -> ForestScene:
    """Build a forest-like submap of exactly ``num_points`` points (see the module docstring).

    All points lie in the square |x|, |y| <= ``half_size`` (60 m across by default).

    ``terrain``: any object with ``height(x, y)`` (default: :func:`random_terrain`).
    ``range_scale`` is the gamma(2) scale of the horizontal range in metres (3.6 gives a
    median of ~6 m as in the real submap); ``tree_density`` is trunks per square metre.
    """
    if num_points < 100:
        raise ValueError(f'num_points must be >= 100, got {num_points!r}')
    rng = np.random.default_rng(seed)
    terrain = random_terrain(rng, sensor_height) if terrain is None else terrain
    # A few per cent more than asked: blobs near the edge poke out of the square and go.
    counts = _split(
        int(num_points * 1.04) + 64,
        {
            GROUND: 0.07,
            SHRUB: 0.07,
            TRUNK: 0.0,
            FOLIAGE: 0.2,
            CANOPY: 0.09,
            OUTLIER: outlier_fraction,
        },
    )
    parts: list[np.ndarray] = []
    labels: list[np.ndarray] = []

    # Ground: close points dominate; a little litter roughness above the terrain.
    xy = _ranges(rng, counts[GROUND], half_size, range_scale)
    z = terrain.height(xy[:, 0], xy[:, 1]) + np.abs(rng.normal(0.0, 0.03, len(xy)))
    parts.append(np.column_stack([xy, z]))
    labels.append(np.full(len(xy), GROUND, np.uint8))

    # Trunks: Poisson positions, away from the sensor; points on the visible half.
    num_trees = max(int(rng.poisson(tree_density * (2 * half_size) ** 2)), 4)
    trunk_xy = rng.uniform(-half_size, half_size, (num_trees, 2))
    dist = np.hypot(trunk_xy[:, 0], trunk_xy[:, 1])
    trunk_xy = trunk_xy[dist > 1.5]
    dist = dist[dist > 1.5]
    trunk_radius = rng.uniform(0.05, 0.4, len(trunk_xy))
    trunk_height = rng.uniform(9.0, 17.0, len(trunk_xy))
    # Returns per trunk ~ its angular width, thinned with range by occlusion (dense forest):
    # near, thick trunks win.
    weight = (trunk_radius + 0.05) / dist * np.exp(-dist / (1.5 * range_scale))
    weight /= weight.sum()
    tree = rng.choice(len(trunk_xy), counts[TRUNK], p=weight)
    facing = np.arctan2(-trunk_xy[tree, 1], -trunk_xy[tree, 0])
    theta = facing + np.arcsin(rng.uniform(-1.0, 1.0, len(tree)))
    ring_x = trunk_xy[tree, 0] + trunk_radius[tree] * np.cos(theta)
    ring_y = trunk_xy[tree, 1] + trunk_radius[tree] * np.sin(theta)
    # A scanner ~1.5 m up sees the lower trunk best: most returns below 7 m, thinning upwards.
    # Litter and grass hide the lowest ~0.2 m of a trunk.
    low = rng.random(len(tree)) < 0.95
    fraction = rng.random(len(tree))
    above = 0.2 + fraction * (np.where(low, 6.5, trunk_height[tree]) - 0.2)
    ground_at_trunk = terrain.height(trunk_xy[:, 0], trunk_xy[:, 1])
    parts.append(np.column_stack([ring_x, ring_y, ground_at_trunk[tree] + above]))
    labels.append(np.full(len(tree), TRUNK, np.uint8))

    # Shrubs: ellipsoids hugging the terrain, some reaching into the 1-2 m slice.
    num_shrubs = 80
    shrub_xy = _ranges(rng, num_shrubs, half_size, 2 * range_scale)
    shrub_r = rng.uniform(0.3, 1.2, num_shrubs)
    shrub_h = rng.uniform(0.3, 2.2, num_shrubs)
    which, u = _ball_offsets(rng, num_shrubs, counts[SHRUB], 1 / 3)  # uniform in the ball
    sx = shrub_xy[which, 0] + u[:, 0] * shrub_r[which]
    sy = shrub_xy[which, 1] + u[:, 1] * shrub_r[which]
    sz = terrain.height(sx, sy) + 0.15 + shrub_h[which] * 0.5 * (1 + u[:, 2])
    parts.append(np.column_stack([sx, sy, sz]))
    labels.append(np.full(len(which), SHRUB, np.uint8))

    # Understorey foliage: saplings and branches filling the 1-6 m band in loose blobs.
    num_blobs = 220
    blob_xy = _ranges(rng, num_blobs, half_size, 2 * range_scale)
    blob_r = rng.uniform(0.4, 1.8, num_blobs)
    blob_h = rng.uniform(1.2, 5.5, num_blobs)
    which, u = _ball_offsets(rng, num_blobs, counts[FOLIAGE], 0.5)  # denser outside, like leaves
    fx = blob_xy[which, 0] + u[:, 0] * blob_r[which]
    fy = blob_xy[which, 1] + u[:, 1] * blob_r[which]
    fz = terrain.height(fx, fy) + blob_h[which] + 0.6 * blob_r[which] * u[:, 2]
    parts.append(np.column_stack([fx, fy, fz]))
    labels.append(np.full(len(which), FOLIAGE, np.uint8))

    # Canopy: blobs around the tree tops, 7-19 m above the terrain.
    tops = rng.choice(len(trunk_xy), counts[CANOPY], p=weight)
    u = rng.normal(size=(len(tops), 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.random((len(tops), 1)) ** (1 / 3)
    crown_r = 1.5 + 4 * trunk_radius[tops]
    cx = trunk_xy[tops, 0] + u[:, 0] * crown_r
    cy = trunk_xy[tops, 1] + u[:, 1] * crown_r
    cz = ground_at_trunk[tops] + np.maximum(trunk_height[tops] - 1.0, 10.0) + 2.5 * u[:, 2]
    parts.append(np.column_stack([cx, cy, cz]))
    labels.append(np.full(len(tops), CANOPY, np.uint8))

    # Outliers: isolated points in the air, a tenth of them 1-3 m below the terrain.
    n_out = counts[OUTLIER]
    ox = rng.uniform(-half_size, half_size, n_out)
    oy = rng.uniform(-half_size, half_size, n_out)
    oz = terrain.height(ox, oy) + rng.uniform(2.0, 18.0, n_out)
    below = rng.random(n_out) < 0.1
    oz[below] = terrain.height(ox[below], oy[below]) - rng.uniform(1.0, 3.0, below.sum())
    parts.append(np.column_stack([ox, oy, oz]))
    labels.append(np.full(n_out, OUTLIER, np.uint8))

    points = np.concatenate(parts).astype(np.float32)
    label_array = np.concatenate(labels)
    inside = np.flatnonzero((np.abs(points[:, :2]) <= half_size).all(axis=1))
    # Real clouds are not sorted by kind: a random subset of exactly num_points, shuffled.
    order = inside[rng.permutation(len(inside))[:num_points]]
    if len(order) < num_points:  # cannot happen with the surplus above, but never silently
        raise RuntimeError(f'generated {len(order)} points inside the square, need {num_points}')
    return ForestScene(
        points=points[order],
        labels=label_array[order],
        terrain=terrain,
        trunk_xy=trunk_xy,
        trunk_radius=trunk_radius,
    )


def forest_like_cloud(num_points: int = 300_000, seed: int = 0) -> np.ndarray:
    """Points (num_points, 3) float32 of a forest-like submap (see :func:`forest_scene`)."""
    return forest_scene(num_points, seed).points
