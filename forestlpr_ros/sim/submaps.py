"""Scans along a trajectory, accumulated into submaps as the paper's supplement describes.

A keyframe every ``keyframe_spacing_m`` of travel (snapped to a scan; standing still makes
none); its submap holds the scans of a ``window_s`` window around it, moved into the level
frame of the key scan with the ground-truth poses (optionally smeared by odometry drift),
cropped to ``crop_radius_m`` horizontally and optionally voxel-downsampled. Each scan is cast
once, when the first submap needs it, with all rays of several scans in one Embree call;
scenes are rebuilt only when the sensor leaves the area the current one covers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from forestlpr_ros.sim import meshes
from forestlpr_ros.sim.config import SimConfig
from forestlpr_ros.sim.scene import SceneCache
from forestlpr_ros.sim.seeding import hash_uniform, make_rng, zigzag
from forestlpr_ros.sim.sensor import Lidar, cos_incidence
from forestlpr_ros.sim.world import WorldState

# leaves, grass and twigs: rays may pass them (see SubmapSimulator._cast_through_leaves)
SOFT_LABELS = np.array([meshes.BRANCH, meshes.FOLIAGE, meshes.SHRUB, meshes.SAPLING, meshes.GRASS])
STREAM_SCAN = 50
STREAM_DRIFT = 51


@dataclass
class SimulatedSubmap:
    """One submap: points (N, 3) float32 in the submap frame (level, sensor at the origin,
    x along the heading), its ground-truth pose world_T_submap (4, 4) float64, the key scan's
    stamp (int ns), per-point intensity (N,) float32 (0-255) and semantic labels (N,) uint8
    (see ``forestlpr_ros.sim.meshes.LABELS``)."""

    index: int
    stamp_ns: int
    points: np.ndarray
    pose: np.ndarray
    intensity: np.ndarray
    labels: np.ndarray
    key_scan: int


@dataclass
class _Scan:
    points: np.ndarray  # (m, 3) float32, world frame relative to the simulator's anchor
    times: np.ndarray  # (m,) float64 seconds
    intensity: np.ndarray
    labels: np.ndarray


@dataclass
class SimulationStats:
    """Work counters and timings (seconds) of one run."""

    scans_cast: int = 0
    rays_cast: int = 0
    scenes_built: int = 0
    triangles_per_scene: list[int] = field(default_factory=list)
    cast_s: float = 0.0
    scene_s: float = 0.0
    assemble_s: float = 0.0


def _rotate_rows(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``points @ rotation.T`` for (n, 3) float32 points, element-wise.

    (BLAS for an (n, 3) x (3, 3) product is ~20x slower here when the CPUs are shared: its
    threads spin waiting for each other.)
    """
    rotation = np.asarray(rotation, dtype=np.float32)
    out = np.empty_like(points)
    for row in range(3):
        out[:, row] = (
            points[:, 0] * rotation[row, 0]
            + points[:, 1] * rotation[row, 1]
            + points[:, 2] * rotation[row, 2]
        )
    return out


def voxel_downsample(
    points: np.ndarray, size: float, intensity: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One point per occupied voxel of edge ``size``: the centroid (mean intensity, the
    label of the voxel's first point); voxels in sorted key order (deterministic)."""
    keys = np.floor(points / size).astype(np.int64) + (1 << 20)
    packed = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
    _, first, inverse = np.unique(packed, return_index=True, return_inverse=True)
    count = np.bincount(inverse).astype(np.float64)
    centroid = np.stack(
        [np.bincount(inverse, weights=points[:, k]) / count for k in range(3)], axis=1
    )
    mean_intensity = np.bincount(inverse, weights=intensity) / count
    return centroid, mean_intensity.astype(np.float32), labels[first]


class SubmapSimulator:
    """Submaps of one trajectory through one world state.

    ``trajectory`` is a :class:`~forestlpr_ros.sim.trajectory.Trajectory` or
    :class:`~forestlpr_ros.sim.trajectory.PoseTableTrajectory`; ``max_submaps`` caps the
    keyframes (None: as many as the trajectory allows). Iterating yields
    :class:`SimulatedSubmap` in time order.
    """

    def __init__(
        self,
        state: WorldState,
        trajectory,
        config: SimConfig,
        seed: int,
        sequence: int,
        max_submaps: int | None = None,
    ) -> None:
        self.state = state
        self.trajectory = trajectory
        self.config = config
        self.seed = int(seed)
        self.sequence = int(sequence)
        self.lidar = Lidar(config.lidar)
        self.stats = SimulationStats()
        rate = self.lidar.rate_hz
        window = max(1, int(round(config.submap.window_s * rate)))
        self.before = window // 2
        self.after = window - self.before - 1
        self.num_scans = max(int(math.floor(trajectory.duration * rate)) - 1, 0)
        self.keyframe_scans = self._keyframes(max_submaps)
        scan_positions = trajectory.sensor_poses(np.arange(self.num_scans) / rate)[:, :3, 3]
        margin = 0.0
        for k in self.keyframe_scans:
            window_positions = scan_positions[k - self.before : k + self.after + 1]
            margin = max(
                margin, float(np.max(np.linalg.norm(window_positions - scan_positions[k], axis=1)))
            )
        self.key_margin = margin + 0.5
        # rays, scenes and scan points are float32 relative to this world point (the start)
        self.anchor = np.round(trajectory.sensor_poses(np.zeros(1))[0, :3, 3])
        reuse = config.scene.reuse_distance_m
        coverage = config.submap.crop_radius_m + reuse + self.key_margin
        self.scenes = SceneCache(state, coverage, reuse, self.anchor)

    def __len__(self) -> int:
        return int(self.keyframe_scans.shape[0])

    def _keyframes(self, max_submaps: int | None) -> np.ndarray:
        rate = self.lidar.rate_hz
        first, last = self.before, self.num_scans - 1 - self.after
        if last < first:
            return np.zeros(0, dtype=np.int64)
        travelled = self.trajectory.travelled(np.arange(self.num_scans) / rate)
        spacing = self.config.submap.keyframe_spacing_m
        count = int(math.floor((travelled[last] - travelled[first]) / spacing)) + 1
        if max_submaps is not None:
            count = min(count, int(max_submaps))
        targets = travelled[first] + spacing * np.arange(count)
        scans = np.searchsorted(travelled[first : last + 1], targets - 1e-9, side='left') + first
        scans = np.unique(scans[scans <= last])
        return scans.astype(np.int64)

    # -- casting

    def _scene_centre(self, t: float) -> np.ndarray:
        """A scene centre ahead on the path: 0.8 x reuse metres of travel after time t."""
        traj = self.trajectory
        target = float(traj.travelled(np.array([t]))[0]) + 0.8 * self.scenes.reuse
        t_ahead = float(np.interp(target, traj.travelled_table, traj.times))
        return traj.sensor_poses(np.array([t_ahead]))[0, :2, 3]

    def _cast(self, scans: list[int], cache: dict[int, _Scan]) -> None:
        lidar = self.lidar
        rate = lidar.rate_hz
        scans_arr = np.asarray(scans)
        times = scans_arr[:, None] / rate + lidar.column_times[None, :]
        poses, frames = self.trajectory.poses_and_frames(times.reshape(-1))
        poses = poses.reshape(*times.shape, 4, 4)
        frames = frames.reshape(*times.shape, 4, 4)
        origins_xy = poses[:, :, :2, 3]
        start = 0
        while start < len(scans):
            covered = np.array(
                [self.scenes.covers(origins_xy[k]).all() for k in range(start, len(scans))]
            )
            run = int(np.argmin(covered)) if not covered.all() else covered.size
            if run == 0:
                tic = time.perf_counter()
                self.scenes.rebuild(self._scene_centre(float(times[start, 0])))
                self.stats.scenes_built += 1
                self.stats.triangles_per_scene.append(self.scenes.scene.num_triangles)
                self.stats.scene_s += time.perf_counter() - tic
                if not self.scenes.covers(origins_xy[start]).all():
                    raise RuntimeError('scene does not cover the scan it was built for')
                continue
            part = slice(start, start + run)
            origins, directions = lidar.scan_rays(poses[part], self.anchor)
            tic = time.perf_counter()
            ray_scans = np.repeat(np.asarray(scans[part]), lidar.rays_per_scan)
            t_hit, labels, normals = self._cast_through_leaves(origins, directions, ray_scans)
            occluded = lidar.occluded(directions, frames[part])
            if occluded is not None:
                t_hit[occluded] = np.inf
            self.stats.cast_s += time.perf_counter() - tic
            self.stats.rays_cast += origins.shape[0]
            per_scan = lidar.rays_per_scan
            ray_times = np.repeat(times[part].reshape(-1), lidar.config.beams)
            cosine = cos_incidence(directions, normals)
            for offset, scan in enumerate(scans[part]):
                rays = slice(offset * per_scan, (offset + 1) * per_scan)
                rng = make_rng(self.seed, STREAM_SCAN, self.sequence, int(scan))
                keep, ranges, intensity = lidar.returns(
                    t_hit[rays], cosine[rays], labels[rays], rng
                )
                o, d = origins[rays][keep], directions[rays][keep]
                cache[int(scan)] = _Scan(
                    o + ranges[keep, None] * d,
                    ray_times[rays][keep],
                    intensity[keep],
                    labels[rays][keep],
                )
                self.stats.scans_cast += 1
            start += run

    def _cast_through_leaves(
        self, origins: np.ndarray, directions: np.ndarray, ray_scans: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast, letting rays continue past vegetation that would not stop them.

        Leaves, grass and twigs nearer than ``min_range_m`` are pushed aside by the platform
        walking through them (they neither block the view nor return). Further away, a leaf
        patch (a triangle standing for a cluster of leaves) lets a ray through a gap with
        probability ``leaf_transmission``, decided per ray by a hash of (seed, sequence,
        scan, ray, pass), so it does not depend on how scans are batched. Solid things (stems,
        logs, rocks, the ground) always stop a ray. ``ray_scans`` (n,): each ray's scan.
        """
        scene = self.scenes.scene
        cfg = self.lidar.config
        t_hit, labels, normals = scene.cast(origins, directions)
        if cfg.min_range_m <= 0 and cfg.leaf_transmission <= 0:
            return t_hit, labels, normals
        ray_index = np.arange(t_hit.shape[0]) % self.lidar.rays_per_scan
        travelled = np.zeros_like(t_hit)
        key = zigzag(self.seed) * 1_000_003 + self.sequence
        for attempt in range(cfg.max_leaf_passes):
            soft = np.isin(labels, SOFT_LABELS)
            near = t_hit < cfg.min_range_m - travelled
            candidates = np.flatnonzero(soft & np.isfinite(t_hit))
            if cfg.leaf_transmission > 0 and candidates.size:
                u = hash_uniform(key, ray_scans[candidates], ray_index[candidates], 97 + attempt)
                through = near[candidates] | (u < cfg.leaf_transmission)
            else:
                through = near[candidates]
            again = candidates[through]
            if again.size == 0:
                break
            step = t_hit[again] + 1e-3
            travelled[again] += step
            t2, l2, n2 = scene.cast(
                origins[again] + step[:, None] * directions[again], directions[again]
            )
            t_hit[again], labels[again], normals[again] = t2, l2, n2
            self.stats.rays_cast += again.size
        return t_hit + travelled, labels, normals

    # -- assembling

    def _assemble(self, index: int, key: int, cache: dict[int, _Scan]) -> SimulatedSubmap:
        cfg = self.config.submap
        rate = self.lidar.rate_hz
        t_key = key / rate
        pose = self.trajectory.submap_frames(np.array([t_key]))[0]
        window = [cache[s] for s in range(key - self.before, key + self.after + 1)]
        relative = np.concatenate([w.points for w in window])
        origin = (pose[:3, 3] - self.anchor).astype(np.float32)
        local = _rotate_rows(relative - origin, pose[:3, :3].T)
        if cfg.drift_mps > 0 or cfg.drift_yaw_dps > 0:
            rng = make_rng(self.seed, STREAM_DRIFT, self.sequence, key)
            velocity_error = rng.normal(0.0, cfg.drift_mps, 3)
            velocity_error[2] *= 0.3
            yaw_rate_error = math.radians(rng.normal(0.0, cfg.drift_yaw_dps))
            dt = np.concatenate([w.times for w in window]) - t_key
            yaw = yaw_rate_error * dt
            c, s = np.cos(yaw), np.sin(yaw)
            x = c * local[:, 0] - s * local[:, 1]
            y = s * local[:, 0] + c * local[:, 1]
            local = np.stack([x, y, local[:, 2]], 1) + dt[:, None] * velocity_error
        intensity = np.concatenate([w.intensity for w in window])
        labels = np.concatenate([w.labels for w in window])
        inside = local[:, 0] ** 2 + local[:, 1] ** 2 <= cfg.crop_radius_m**2
        local, intensity, labels = local[inside], intensity[inside], labels[inside]
        if cfg.voxel_size_m > 0:
            local, intensity, labels = voxel_downsample(local, cfg.voxel_size_m, intensity, labels)
        stamp_ns = self.trajectory.start_ns + int(round(key * 1e9 / rate))
        return SimulatedSubmap(
            index, stamp_ns, local.astype(np.float32), pose, intensity, labels, int(key)
        )

    def keyframe_times(self) -> np.ndarray:
        """Key-scan times (n,) in seconds from the trajectory's start."""
        return self.keyframe_scans / self.lidar.rate_hz

    def keyframe_poses(self) -> np.ndarray:
        """Ground-truth submap poses (n, 4, 4) of all keyframes, without simulating them."""
        return self.trajectory.submap_frames(self.keyframe_times())

    def __iter__(self) -> Iterator[SimulatedSubmap]:
        return self.submaps()

    def submaps(self, only: list[int] | np.ndarray | None = None) -> Iterator[SimulatedSubmap]:
        """Simulate the keyframes in order (``only``: just these keyframe indices).

        A submap's content does not depend on which others are simulated with it: its scans
        are seeded by their index and every scene shares one coordinate origin.
        """
        cache: dict[int, _Scan] = {}
        chosen = np.arange(len(self)) if only is None else np.unique(np.asarray(only, int))
        if chosen.size and (chosen[0] < 0 or chosen[-1] >= len(self)):
            raise IndexError(f'keyframe indices must be in [0, {len(self)}), got {only!r}')
        keys = self.keyframe_scans[chosen]
        needed = sorted({s for k in keys for s in range(k - self.before, k + self.after + 1)})
        position = {s: n for n, s in enumerate(needed)}
        batch = self.config.scene.scans_per_cast
        for number, (index, key) in enumerate(zip(chosen.tolist(), keys.tolist())):
            window = range(key - self.before, key + self.after + 1)
            missing = [s for s in window if s not in cache]
            if missing:
                start = position[missing[0]]
                end = max(position[missing[-1]] + 1, start + batch)
                todo = [s for s in needed[start:end] if s not in cache]
                self._cast(todo, cache)
            tic = time.perf_counter()
            submap = self._assemble(index, key, cache)
            self.stats.assemble_s += time.perf_counter() - tic
            if number + 1 < len(keys):
                oldest = int(keys[number + 1]) - self.before
                for s in [s for s in cache if s < oldest]:
                    del cache[s]
            yield submap


__all__ = ['SimulatedSubmap', 'SimulationStats', 'SubmapSimulator', 'voxel_downsample']
