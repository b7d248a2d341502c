"""The LiDAR model, ray casting with Embree, mounts and platform motion."""

from __future__ import annotations

import math

import numpy as np

from forestlpr_ros.config import with_overrides
from forestlpr_ros.sim.config import preset
from forestlpr_ros.sim.layout import World
from forestlpr_ros.sim.scene import CastScene
from forestlpr_ros.sim.sensor import Lidar, PlatformMotion, level_frames, rot_y, rot_z

EMPTY = {
    'trees.density_per_ha': 0.0,
    'understory.shrub_density_per_ha': 0.0,
    'understory.sapling_density_per_ha': 0.0,
    'understory.grass_density_per_ha': 0.0,
    'understory.log_density_per_ha': 0.0,
    'understory.rock_density_per_ha': 0.0,
    'change.sapling_births_per_ha_year': 0.0,
    'terrain.max_slope_deg': 0.0,
    'terrain.roughness_m': 0.0,
    'terrain.micro_roughness_m': 0.0,
}


def test_vlp16_geometry():
    lidar = Lidar(preset('venman').lidar)
    assert lidar.rays_per_scan == 16 * 1800
    assert np.allclose(np.degrees(lidar.elevations[[0, -1]]), [-15.0, 15.0])
    assert np.allclose(np.diff(np.degrees(lidar.elevations)), 2.0)
    assert math.isclose(lidar.column_times[-1], 0.1 * 1799 / 1800)
    # the quadruped's body hides 120 degrees behind the sensor
    blind = Lidar(preset('anymal').lidar)
    assert blind.rays_per_scan == 16 * 1200
    forward = blind.directions[:, 8, :2]
    azimuth = np.degrees(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.all(np.abs(azimuth) <= 120.0 + 1e-6)


def test_ranges_on_flat_ground_have_the_sensor_noise():
    config = with_overrides(preset('botanic'), EMPTY)
    state = World(config, 0).at(0)
    lidar = Lidar(config.lidar)
    height = 1.16
    origin = np.zeros(3)
    scene = CastScene(state, origin[:2], 40.0, origin)
    pose = np.eye(4)
    pose[2, 3] = height
    poses = np.broadcast_to(pose, (1, lidar.directions.shape[0], 4, 4))
    origins, directions = lidar.scan_rays(poses, origin)
    t_hit, labels, normals = scene.cast(origins, directions)
    down = directions[:, 2] < -0.05
    expected = height / -directions[down, 2]
    assert np.all(np.isinf(t_hit[~down]) | (t_hit[~down] > 50))  # upward beams see sky
    assert np.allclose(t_hit[down], expected, atol=2e-4)
    assert np.all(labels[down] == 0)  # ground
    rng = np.random.default_rng(1)
    cosine = np.abs(np.einsum('ij,ij->i', directions, normals))
    keep, ranges, intensity = lidar.returns(t_hit, cosine, labels, rng)
    error = ranges[keep & down] - t_hit[keep & down]
    assert abs(error.std() - 0.03) < 0.003 and abs(error.mean()) < 0.002
    kept = keep[down].mean()
    assert 0.6 < kept < 0.98  # random and grazing-angle dropouts
    assert intensity[keep].min() >= 0 and intensity[keep].max() <= 255


def test_handheld_mount_is_tilted_and_spins():
    mount = preset('karawatha').mount
    motion = PlatformMotion(mount, np.random.default_rng(0))
    t = np.linspace(0.0, 4.0, 401)
    positions = np.zeros((t.size, 3))
    poses, frames = motion.sensor_poses(t, positions, np.zeros(t.size), (t * 0, t * 0))
    axis = poses[:, :3, 2]  # spin axis in the world
    tilt = np.degrees(np.arccos(axis[:, 2]))
    assert np.all(np.abs(tilt - 45.0) < 10.0)
    assert np.allclose(poses[:, 2, 3], 1.5, atol=0.05)
    # the motor turns the axis all the way round every 2 s
    azimuth = np.unwrap(np.arctan2(axis[:, 1], axis[:, 0]))
    assert abs(abs(azimuth[-1] - azimuth[0]) - 2 * np.pi * 0.5 * 4.0) < 0.5
    # the submap frame is level and follows the body, not the motor
    assert np.allclose(frames[:, 2, :3], [0, 0, 1])
    yaw = np.degrees(np.arctan2(frames[:, 1, 0], frames[:, 0, 0]))
    assert np.abs(yaw).max() < 12.0


def test_quadruped_follows_the_slope_and_the_gait():
    mount = preset('anymal').mount
    motion = PlatformMotion(mount, np.random.default_rng(0))
    t = np.linspace(0.0, 5.0, 501)
    slope = np.full(t.size, math.tan(math.radians(20.0)))
    poses, _ = motion.sensor_poses(t, np.zeros((t.size, 3)), np.zeros(t.size), (slope, t * 0))
    forward = poses[:, :3, 0]
    pitch_up = np.degrees(np.arcsin(forward[:, 2]))
    assert 12.0 < np.mean(pitch_up) < 20.0  # follows 80% of the 20 degree slope
    assert np.std(pitch_up) > 0.5  # and the gait rocks it


def test_level_frames_keep_heading_and_origin():
    yaw = np.radians([10.0, -120.0])
    poses = np.zeros((2, 4, 4))
    poses[:, :3, :3] = rot_z(yaw) @ rot_y(np.radians([45.0, 30.0]))
    poses[:, :3, 3] = [[1, 2, 3], [4, 5, 6]]
    poses[:, 3, 3] = 1
    frames = level_frames(poses)
    assert np.allclose(frames[:, :3, :3], rot_z(yaw))
    assert np.allclose(frames[:, :3, 3], poses[:, :3, 3])
