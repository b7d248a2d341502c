"""Where the platform goes: generated routes with revisits, or a given pose file.

A route is a shape (triangle, irregular loop, figure eight, winding trail) sized so that the
requested number of keyframes fits, traversed in laps forward and reverse (revisits in the
same and in the opposite direction), bent around stems, shrubs and rocks, and walked at
about ``speed_mps`` (slower in tight turns; at a reversal the platform turns on the spot).
Every trajectory is a time table of body ground positions and headings, interpolated in time;
:class:`Trajectory` turns it into sensor poses with the mount and the platform motion.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from forestlpr_ros.errors import BadConfig, BadDataset
from forestlpr_ros.sim.config import RouteConfig, SimConfig
from forestlpr_ros.sim.sensor import PlatformMotion, level_frames
from forestlpr_ros.sim.world import WorldState, make_rng

STREAM_ROUTE = 40
STREAM_MOTION = 41
PATH_STEP_M = 0.2
TURN_RATE_RAD_S = math.radians(60.0)
LATERAL_ACCEL_MPS2 = 0.6
# 2022-01-01T00:00:00Z; a sequence starts `months` (30.44-day months) plus `sequence` hours later
EPOCH_S = 1_640_995_200
SECONDS_PER_MONTH = 2_629_746

LAPS = {
    'triangle': (1, 1, -1),
    'loop': (1, 1, -1),
    'figure_eight': (1, -1),
    'out_and_back': (1, -1),
}
CLOSED = {'triangle': True, 'loop': True, 'figure_eight': True, 'out_and_back': False}


def sequence_start_ns(months: float, sequence: int) -> int:
    """Stamp (int ns) of a sequence's first scan: distinct per sequence, ordered by month."""
    return (EPOCH_S + int(round(months * SECONDS_PER_MONTH)) + 3600 * int(sequence)) * 10**9


# ---------------------------------------------------------------------------------------------
# shapes (unit extent) and path utilities


def _resample(points: np.ndarray, step: float, closed: bool) -> np.ndarray:
    """Resample a polyline (n, 2) at even arc-length ``step`` (closed: wraps around)."""
    if closed:
        points = np.vstack([points, points[:1]])
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    count = max(int(round(total / step)), 2)
    targets = np.linspace(0.0, total, count + (0 if closed else 1), endpoint=not closed)
    return np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], 1)


def _smooth(points: np.ndarray, window: int, closed: bool) -> np.ndarray:
    """Moving average over ``window`` samples (closed curves wrap, open ends are kept)."""
    if window < 2:
        return points
    kernel = np.ones(window) / window
    if closed:
        padded = np.concatenate([points[-window:], points, points[:window]])
        out = np.stack([np.convolve(padded[:, k], kernel, mode='same') for k in range(2)], 1)
        return out[window:-window]
    half = window // 2
    padded = np.concatenate(
        [np.repeat(points[:1], half, 0), points, np.repeat(points[-1:], half, 0)]
    )
    out = np.stack([np.convolve(padded[:, k], kernel, mode='same') for k in range(2)], 1)
    out = out[half : half + points.shape[0]]
    out[0], out[-1] = points[0], points[-1]
    return out


def _perimeter(points: np.ndarray, closed: bool) -> float:
    p = np.vstack([points, points[:1]]) if closed else points
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def unit_shape(shape: str, rng: np.random.Generator) -> np.ndarray:
    """The shape's polyline (n, 2) at extent ~1 (centred on the origin), in traversal order."""
    theta = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    if shape == 'triangle':
        corners = np.array([[np.cos(a), np.sin(a)] for a in np.radians([90.0, 210.0, 330.0])])
        corners = corners / np.sqrt(3.0)  # side 1
        sides = [
            np.linspace(corners[k], corners[(k + 1) % 3], 240, endpoint=False) for k in range(3)
        ]
        return np.concatenate(sides)
    if shape == 'loop':
        radius = np.ones_like(theta)
        for k in (2, 3, 4):
            radius += rng.uniform(0.0, 0.12) * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
        return 0.5 * radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
    if shape == 'figure_eight':
        wobble = 1.0 + rng.uniform(0.0, 0.08) * np.cos(3 * theta + rng.uniform(0, 2 * np.pi))
        return 0.5 * wobble[:, None] * np.stack([np.cos(theta), 0.6 * np.sin(2.0 * theta)], 1)
    if shape == 'out_and_back':
        u = np.linspace(-0.5, 0.5, 400)
        y = np.zeros_like(u)
        for k in (1, 2, 3):
            y += rng.uniform(0.03, 0.08) * np.sin(
                k * np.pi * (u + 0.5) + rng.uniform(0, 2 * np.pi)
            )
        return np.stack([u, y], 1)
    raise ValueError(f'unknown route shape {shape!r}')


def avoid_obstacles(
    path: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    hard: np.ndarray,
    clearance: float,
    closed: bool,
    iterations: int = 30,
) -> np.ndarray:
    """Bend a path (n, 2) to keep ``clearance`` from discs (centres (m, 2), radii (m,)).

    Alternates pushing samples out of the inflated discs with smoothing over ~1.8 m, then
    pushes out of the ``hard`` (m,) discs only (stems, rocks), so the path is smooth, never
    runs into a stem, and brushes past shrubs only where the forest leaves no room.
    """
    if centres.shape[0] == 0:
        return path
    from scipy.spatial import cKDTree

    path = path.copy()
    tangent = np.gradient(path, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    trees = {
        False: (cKDTree(centres), centres, radii),
        True: (cKDTree(centres[hard]), centres[hard], radii[hard]) if hard.any() else None,
    }
    final = 8
    for iteration in range(iterations):
        hard_only = iteration >= iterations - final
        entry = trees[hard_only]
        if entry is None:
            break
        tree, points, sizes = entry
        pairs = tree.query_ball_point(path, float(sizes.max()) + clearance)
        lengths = np.fromiter((len(p) for p in pairs), dtype=np.int64, count=len(pairs))
        if lengths.sum():
            rows = np.repeat(np.arange(path.shape[0]), lengths)
            cols = np.fromiter(
                (c for p in pairs for c in p), dtype=np.int64, count=int(lengths.sum())
            )
            delta = path[rows] - points[cols]
            distance = np.linalg.norm(delta, axis=1)
            depth = sizes[cols] + clearance - distance
            inside = depth > 0
            away = np.where(
                (distance > 1e-6)[:, None],
                delta / np.maximum(distance, 1e-6)[:, None],
                normal[rows],
            )
            push = np.zeros_like(path)
            np.add.at(push, rows[inside], away[inside] * depth[inside, None] * 0.8)
            path += push
        if not hard_only:
            path = 0.5 * path + 0.5 * _smooth(path, 9, closed)
    return path


def _headings(path: np.ndarray, closed: bool) -> np.ndarray:
    if closed:
        tangent = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    else:
        tangent = np.gradient(path, axis=0)
    return np.arctan2(tangent[:, 1], tangent[:, 0])


def _curvature(headings: np.ndarray, step: float) -> np.ndarray:
    d = np.diff(np.unwrap(headings), append=np.unwrap(headings)[-1])
    return np.abs(d) / step


# ---------------------------------------------------------------------------------------------
# trajectories


class Trajectory:
    """Body motion as a time table; sensor poses from the mount and the platform motion.

    ``times`` (n,) s from 0, ``xy`` (n, 2) ground positions, ``headings`` (n,) rad
    (unwrapped), ``travelled`` (n,) metres of path so far. The body stands on the terrain; its
    attitude follows the slope as the mount says, plus gait or sway.
    """

    def __init__(
        self,
        times: np.ndarray,
        xy: np.ndarray,
        headings: np.ndarray,
        travelled: np.ndarray,
        state: WorldState,
        motion: PlatformMotion | None,
        start_ns: int,
    ) -> None:
        self.times = np.asarray(times, dtype=np.float64)
        self.xy = np.asarray(xy, dtype=np.float64)
        self.headings = np.unwrap(np.asarray(headings, dtype=np.float64))
        self.travelled_table = np.asarray(travelled, dtype=np.float64)
        self.motion = motion
        self.start_ns = int(start_ns)
        self.duration = float(self.times[-1])
        terrain = state.terrain
        self.z = terrain.height(self.xy[:, 0], self.xy[:, 1])
        self.gradient = np.stack(terrain.gradient(self.xy[:, 0], self.xy[:, 1]), 1)

    def _interp(self, t: np.ndarray, values: np.ndarray) -> np.ndarray:
        return np.interp(t, self.times, values)

    def travelled(self, t: np.ndarray) -> np.ndarray:
        return self._interp(np.asarray(t, dtype=np.float64), self.travelled_table)

    def body_positions(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return np.stack(
            [
                self._interp(t, self.xy[:, 0]),
                self._interp(t, self.xy[:, 1]),
                self._interp(t, self.z),
            ],
            1,
        )

    def poses_and_frames(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sensor poses, level body frames), each (n, 4, 4), at times ``t`` (n,) seconds."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        positions = self.body_positions(t)
        headings = self._interp(t, self.headings)
        gradient = (self._interp(t, self.gradient[:, 0]), self._interp(t, self.gradient[:, 1]))
        return self.motion.sensor_poses(t, positions, headings, gradient)

    def sensor_poses(self, t: np.ndarray) -> np.ndarray:
        """Sensor poses (n, 4, 4) world_T_sensor at times ``t`` (n,) seconds."""
        return self.poses_and_frames(t)[0]

    def submap_frames(self, t: np.ndarray) -> np.ndarray:
        """Level frames (n, 4, 4) at the sensor origin, x along the body's heading."""
        return self.poses_and_frames(t)[1]

    def path_xy(self) -> np.ndarray:
        return self.xy


class PoseTableTrajectory:
    """Sensor poses given directly (a pose file used as is): interpolated in time.

    Positions are interpolated linearly, orientations by spherical linear interpolation.
    """

    def __init__(self, times: np.ndarray, poses: np.ndarray, start_ns: int) -> None:
        from scipy.spatial.transform import Rotation, Slerp

        self.times = np.asarray(times, dtype=np.float64)
        self.poses = np.asarray(poses, dtype=np.float64)
        self.start_ns = int(start_ns)
        self.duration = float(self.times[-1])
        self._slerp = Slerp(self.times, Rotation.from_matrix(self.poses[:, :3, :3]))
        steps = np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1)
        self.travelled_table = np.concatenate([[0.0], np.cumsum(steps)])

    def travelled(self, t: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(t, dtype=np.float64), self.times, self.travelled_table)

    def sensor_poses(self, t: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(t, dtype=np.float64).reshape(-1), self.times[0], self.times[-1])
        out = np.zeros((t.shape[0], 4, 4))
        out[:, :3, :3] = self._slerp(t).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(t, self.times, self.poses[:, k, 3])
        out[:, 3, 3] = 1.0
        return out

    def submap_frames(self, t: np.ndarray) -> np.ndarray:
        """Level frames (n, 4, 4) at the sensor origin, x along the sensor's heading."""
        return level_frames(self.sensor_poses(t))

    def poses_and_frames(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        poses = self.sensor_poses(t)
        return poses, level_frames(poses)

    def path_xy(self) -> np.ndarray:
        return self.poses[:, :2, 3]


def _lap_legs(base: np.ndarray, laps: tuple[int, ...], closed: bool) -> list[np.ndarray]:
    """The base path walked lap by lap (forward or reversed), as legs between reversals."""
    legs: list[np.ndarray] = []
    current: list[np.ndarray] = []
    previous = None
    for direction in laps:
        lap = base if direction > 0 else base[::-1]
        if closed:
            # a closed lap starts and ends at sample 0 (reversed laps too)
            lap = np.vstack([lap, lap[:1]]) if direction > 0 else np.vstack([base[:1], base[::-1]])
        if previous is not None and direction != previous:
            legs.append(np.concatenate(current))
            current = []
        current.append(lap if not current else lap[1:])
        previous = direction
    legs.append(np.concatenate(current))
    return legs


def generate_route(
    config: SimConfig,
    state: WorldState,
    seed: int,
    sequence: int,
    length_m: float,
    start_ns: int,
    area: tuple[float, float, float, float] | None = None,
) -> Trajectory:
    """A generated route of at least ``length_m`` metres for sequence ``sequence``.

    The base shape is drawn from ``seed`` alone, so 'base' and 'reverse' sequences share it;
    'alternative' sequences draw another one, rotated and shifted to overlap partly.
    ``area`` (x0, y0, x1, y1): the route is laid out around its centre and must stay inside
    it (:class:`~forestlpr_ros.errors.BadConfig` otherwise); without it, around the origin.
    """
    route: RouteConfig = config.route
    plan = route.plan[sequence % len(route.plan)]
    shape = route.shape
    closed = CLOSED[shape]
    laps = LAPS[shape]
    variant = 1 if plan == 'alternative' else 0
    rng = make_rng(seed, STREAM_ROUTE, variant)
    unit = unit_shape(shape, rng)
    unit_length = _perimeter(unit, closed) * len(laps)
    extent = float(np.clip(length_m / unit_length, route.min_extent_m, route.max_extent_m))
    angle = rng.uniform(0.0, 2.0 * np.pi) if variant else 0.0
    c, s = math.cos(angle), math.sin(angle)
    base = unit @ np.array([[c, s], [-s, c]]) * extent
    if variant:
        shift_angle = rng.uniform(0.0, 2.0 * np.pi)
        base = base + 0.25 * extent * np.array([math.cos(shift_angle), math.sin(shift_angle)])
    if area is not None:
        base = base + np.array([(area[0] + area[2]) / 2.0, (area[1] + area[3]) / 2.0])
    base = _resample(base, PATH_STEP_M, closed)
    window = max(int(round(2.0 * route.corner_radius_m / PATH_STEP_M)), 1)
    base = _smooth(base, window, closed)
    lo, hi = base.min(axis=0), base.max(axis=0)
    centres, radii, hard = state.obstacles(
        lo[0] - 3, lo[1] - 3, hi[0] + 3, hi[1] + 3, config.mount.height_m * 0.8
    )
    base = avoid_obstacles(base, centres, radii, hard, route.clearance_m, closed)
    base = _resample(base, PATH_STEP_M, closed)
    if area is not None:
        _check_route_fits(base, area, route, plan, sequence, extent)

    if plan == 'reverse':
        laps = tuple(-d for d in reversed(laps))
    lap_length = _perimeter(base, closed)
    repeats = max(1, math.ceil(length_m / (lap_length * len(laps))))
    legs = _lap_legs(base, laps * repeats, closed)
    return _timed_trajectory(legs, route, state, seed, sequence, config, start_ns, length_m)


def _check_route_fits(
    path: np.ndarray,
    area: tuple[float, float, float, float],
    route: RouteConfig,
    plan: str,
    sequence: int,
    extent: float,
) -> None:
    lo, hi = path.min(axis=0), path.max(axis=0)
    if lo[0] >= area[0] and lo[1] >= area[1] and hi[0] <= area[2] and hi[1] <= area[3]:
        return
    area_size = np.array([area[2] - area[0], area[3] - area[1]])
    route_size = hi - lo
    fitting = math.floor(0.9 * extent * float(np.min(area_size / np.maximum(route_size, 1e-9))))
    if fitting < 5:
        advice = 'the stem map is too small for any route: give a trajectory file instead'
    elif fitting < route.min_extent_m:
        advice = (
            f'a smaller route walked in more laps fits: --set route.min_extent_m={fitting} '
            f'--set route.max_extent_m={fitting}'
        )
    else:
        advice = f'a smaller route walked in more laps fits: --set route.max_extent_m={fitting}'
    raise BadConfig(
        f'the {route.shape} route of sequence {sequence + 1:02d} ({plan}) spans '
        f'{route_size[0]:.0f} x {route_size[1]:.0f} m, x [{lo[0]:.1f}, {hi[0]:.1f}] '
        f'y [{lo[1]:.1f}, {hi[1]:.1f}], but the stem map covers {area_size[0]:.0f} x '
        f'{area_size[1]:.0f} m, x [{area[0]:.1f}, {area[2]:.1f}] y [{area[1]:.1f}, '
        f'{area[3]:.1f}]: {advice}'
    )


def _timed_trajectory(
    legs, route, state, seed, sequence, config, start_ns, length_m
) -> Trajectory:
    """Walk the legs at the route's speed profile; turn on the spot between reversed legs."""
    rng = make_rng(seed, STREAM_ROUTE, 100 + sequence)
    speed_phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    speed_wavelength = rng.uniform(15.0, 60.0, 3)
    times, xy, headings, travelled = [np.zeros(1)], [legs[0][:1]], [], [np.zeros(1)]
    heading_0 = _headings(legs[0], False)[0]
    headings.append(np.array([heading_0]))
    t_now, s_now = 0.0, 0.0
    for leg in legs:
        leg_headings = np.unwrap(_headings(leg, False))
        # turn on the spot to the leg's initial heading
        turn = (leg_headings[0] - headings[-1][-1] + np.pi) % (2.0 * np.pi) - np.pi
        if abs(turn) > math.radians(20.0):
            steps = max(int(abs(turn) / TURN_RATE_RAD_S / 0.1), 2)
            times.append(t_now + np.arange(1, steps + 1) * 0.1)
            xy.append(np.repeat(leg[:1], steps, axis=0))
            headings.append(headings[-1][-1] + turn * np.arange(1, steps + 1) / steps)
            travelled.append(np.full(steps, s_now))
            t_now = float(times[-1][-1])
        leg_headings = leg_headings - leg_headings[0] + headings[-1][-1]
        seg = np.linalg.norm(np.diff(leg, axis=0), axis=1)
        s = s_now + np.concatenate([[0.0], np.cumsum(seg)])
        variation = np.sin(2.0 * np.pi * s[:, None] / speed_wavelength + speed_phase).mean(axis=1)
        speed = route.speed_mps * (1.0 + route.speed_variation * variation)
        curvature = _curvature(leg_headings, PATH_STEP_M)
        width = min(9, curvature.shape[0])
        curvature = np.convolve(curvature, np.ones(width) / width, mode='same')
        speed = np.minimum(speed, np.sqrt(LATERAL_ACCEL_MPS2 / np.maximum(curvature, 1e-6)))
        speed = np.maximum(speed, 0.3 * route.speed_mps)
        dt = seg / (0.5 * (speed[1:] + speed[:-1]))
        t = t_now + np.concatenate([[0.0], np.cumsum(dt)])
        times.append(t[1:])
        xy.append(leg[1:])
        headings.append(leg_headings[1:])
        travelled.append(s[1:])
        t_now, s_now = float(t[-1]), float(s[-1])
        if s_now >= length_m:
            break
    times = np.concatenate(times)
    keep = np.concatenate(travelled) <= length_m + 1.0
    keep[: max(int(keep.sum()), 2)] = True
    motion = PlatformMotion(config.mount, make_rng(seed, STREAM_MOTION, sequence))
    return Trajectory(
        times[keep],
        np.concatenate(xy)[keep],
        np.concatenate(headings)[keep],
        np.concatenate(travelled)[keep],
        state,
        motion,
        start_ns,
    )


def read_trajectory_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A pose file -> (stamps_ns (n,) int64, poses (n, 4, 4) float64 world_T_frame).

    Accepts whitespace-separated lines ``stamp x y z qx qy qz qw`` (TUM style; stamp in
    seconds or int ns; ``#`` comments) and Wild-Places pose CSVs. Stamps must increase.
    """
    from forestlpr_ros.io.poses import read_poses_csv

    path = Path(path)
    try:
        lines = [ln for ln in path.read_text(encoding='utf-8').splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as err:
        raise BadDataset(f'cannot read trajectory file {str(path)!r}: {err}') from err
    poses_lines = [ln for ln in lines if not ln.lstrip().startswith('#')]
    if not poses_lines:
        raise BadDataset(f'trajectory file {str(path)!r} has no poses')
    if len(poses_lines) == len(lines):
        stamps, poses = read_poses_csv(path)
    else:
        import tempfile

        # '#' comment lines (TUM style) are dropped; the pose reader does the rest
        with tempfile.TemporaryDirectory() as tmp:
            plain = Path(tmp) / path.name
            plain.write_text('\n'.join(poses_lines) + '\n', encoding='utf-8')
            stamps, poses = read_poses_csv(plain)
    if stamps.shape[0] < 2:
        raise BadDataset(
            f'trajectory file {str(path)!r} needs at least 2 poses, got {stamps.shape[0]}'
        )
    if np.any(np.diff(stamps) <= 0):
        bad = int(np.flatnonzero(np.diff(stamps) <= 0)[0]) + 1
        raise BadDataset(
            f'trajectory file {str(path)!r}: stamps must increase, row {bad + 1} has '
            f'{int(stamps[bad])!r} after {int(stamps[bad - 1])!r}'
        )
    return stamps, poses


def trajectory_from_poses(
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    config: SimConfig,
    state: WorldState,
    seed: int,
    sequence: int,
    poses_are: str = 'body',
) -> Trajectory | PoseTableTrajectory:
    """A trajectory that follows given poses.

    ``poses_are='body'``: positions and headings are the platform's; the body stands on the
    terrain (the file's z is ignored) and the preset's mount and motion apply.
    ``'sensor'``: the poses are the sensor's, used exactly as given.
    """
    times = (stamps_ns - stamps_ns[0]) / 1e9
    start_ns = int(stamps_ns[0])
    if poses_are == 'sensor':
        return PoseTableTrajectory(times, poses, start_ns)
    if poses_are != 'body':
        raise BadDataset(f"poses_are must be 'body' or 'sensor', got {poses_are!r}")
    level = level_frames(poses)
    headings = np.arctan2(level[:, 1, 0], level[:, 0, 0])
    xy = poses[:, :2, 3]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    motion = PlatformMotion(config.mount, make_rng(seed, STREAM_MOTION, sequence))
    return Trajectory(times, xy, headings, travelled, state, motion, start_ns)


__all__ = [
    'PoseTableTrajectory',
    'Trajectory',
    'avoid_obstacles',
    'generate_route',
    'read_trajectory_file',
    'sequence_start_ns',
    'trajectory_from_poses',
    'unit_shape',
]
