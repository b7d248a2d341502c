"""Geometric verification: BEV rotational search, ICP, quality gates, covariance."""

from __future__ import annotations

import numpy as np
import pytest

from forestlpr_ros.bench.clouds import GROUND, forest_scene
from forestlpr_ros.config import VerificationConfig
from forestlpr_ros.loop_closure.verification import (
    GeometricVerifier,
    SubmapGeometry,
    _best_correlations,
    _correlate,
    _correlation_length,
    _highpass,
    band_cells,
    rotated_band_images,
    voxel_downsample,
)


def yaw_transform(yaw: float, translation: tuple[float, float, float]) -> np.ndarray:
    transform = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    transform[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    transform[:3, 3] = translation
    return transform


class World:
    """One forest (world frame) from which submaps are cut at chosen sensor poses."""

    def __init__(self, seed: int):
        self.scene = forest_scene(500_000, seed, half_size=45.0)
        points = self.scene.points
        self.heights = points[:, 2] - self.scene.terrain.height(points[:, 0], points[:, 1])

    def submap(self, xy: tuple[float, float], yaw: float, seed: int):
        """(band points, band h, ground points, world_T_submap): the world seen from a sensor
        1.5 m above the terrain at ``xy`` facing ``yaw``; a fresh 60% of the points each time
        with 2 cm noise, cropped to the 60 m square around the sensor."""
        rng = np.random.default_rng(seed)
        z = float(self.scene.terrain.height(xy[0], xy[1])) + 1.5
        pose = yaw_transform(yaw, (xy[0], xy[1], z))
        local = (self.scene.points - pose[:3, 3]) @ pose[:3, :3]
        keep = np.all(np.abs(local[:, :2]) <= 30.0, axis=1) & (rng.random(len(local)) < 0.6)
        local = local[keep] + rng.normal(0.0, 0.02, (int(keep.sum()), 3))
        heights = self.heights[keep]
        band = (heights > 1.0) & (heights < 6.0)
        ground = self.scene.labels[keep] == GROUND
        return local[band], heights[band], local[ground], pose


@pytest.fixture(scope='module')
def world() -> World:
    return World(seed=3)


@pytest.fixture(scope='module')
def verifier() -> GeometricVerifier:
    # Registration is tested on offsets up to 5 m; the default 3 m revisit gate has its own test.
    return GeometricVerifier(VerificationConfig(max_offset=10.0))


def relative_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of estimate against truth."""
    error = np.linalg.inv(truth) @ estimate
    angle = np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1.0, 1.0))
    return float(np.linalg.norm(error[:3, 3])), float(np.degrees(angle))


@pytest.mark.parametrize(
    ('xy', 'yaw'), [((2.5, -1.5), 0.7), ((-4.0, 3.0), -2.5), ((1.0, 1.0), np.pi - 0.05)]
)
def test_recovers_a_known_transform_between_two_submaps(world, verifier, xy, yaw):
    match_band, match_h, match_ground, match_pose = world.submap((0.0, 0.0), 0.0, seed=1)
    query_band, query_h, query_ground, query_pose = world.submap(xy, yaw, seed=2)
    match = verifier.prepare(match_band, match_h, match_ground)
    query = verifier.prepare(query_band, query_h, query_ground)
    result = verifier.verify(query, match)
    truth = np.linalg.inv(match_pose) @ query_pose  # T_match_query
    translation_error, rotation_error = relative_error(result.transform, truth)
    assert result.accepted and result.reason == 'ok'
    assert translation_error < 0.05 and rotation_error < 0.3
    assert abs(truth[2, 3]) > 0.05  # the terrain slope gives a real z offset, recovered
    assert result.yaw_rad == pytest.approx(np.arctan2(truth[1, 0], truth[0, 0]), abs=0.01)
    assert result.fitness > 0.7 and result.rmse < 0.3 and result.correlation > 0.5
    covariance = result.covariance
    assert covariance.shape == (6, 6)
    np.testing.assert_allclose(covariance, covariance.T)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    assert np.all(np.sqrt(np.diag(covariance))[:3] < 0.05)  # metres
    assert set(result.timings_ms) >= {'bev_ms', 'icp_ms', 'quality_ms', 'total_ms'}


def test_cached_rerank_targets_score_exactly_as_the_images_they_come_from(world):
    """A candidate's re-ranking target (its spectrum, transformed once and kept) gives the
    very scores and yaws of transforming its image with every query."""
    verifier = GeometricVerifier(VerificationConfig())
    geometries = [
        verifier.prepare(*world.submap((x, 0.0), yaw, seed=seed)[:3])
        for seed, x, yaw in ((1, 0.0, 0.0), (2, 1.5, 0.4), (3, -2.0, 2.0), (4, 9.0, -1.0))
    ]
    query, candidates = geometries[0], geometries[1:]
    config = verifier.config
    angles, max_shift, spectra = verifier._rerank_spectra(query)
    images = np.stack([verifier._image(g, config.rerank_cell) for g in candidates])
    expected, angle_index, _ = _best_correlations(
        spectra, images, max_shift, config.highpass_m / config.rerank_cell, verifier.workers
    )
    scores, yaws = verifier.rerank(query, [verifier.rerank_target(g) for g in candidates])
    np.testing.assert_array_equal(scores, expected)
    np.testing.assert_array_equal(yaws, angles[angle_index])
    assert verifier.rerank(query, [])[0].shape == (0,)


def test_the_reranking_yaw_leads_the_verification_to_the_same_pose(world):
    """With the re-ranking's yaw only the fine search runs: the same pose as the whole
    search within a centimetre, and a wrong hint cannot make a place of another."""
    verifier = GeometricVerifier(VerificationConfig())
    match_band, match_h, match_ground, match_pose = world.submap((0.0, 0.0), 0.0, seed=1)
    query_band, query_h, query_ground, query_pose = world.submap((2.0, -1.0), 2.2, seed=2)
    match = verifier.prepare(match_band, match_h, match_ground)
    query = verifier.prepare(query_band, query_h, query_ground)
    (score,), (yaw,) = verifier.rerank(query, [verifier.rerank_target(match)])
    full = verifier.verify(query, match)
    hinted = verifier.verify(query, match, yaw_hint=yaw)
    truth = np.linalg.inv(match_pose) @ query_pose
    assert score > 0.15 and abs(np.angle(np.exp(1j * (yaw - 2.2)))) < np.radians(10)
    assert full.accepted and hinted.accepted
    assert relative_error(hinted.transform, truth)[0] < 0.05
    assert np.abs(hinted.transform - full.transform).max() < 0.01
    assert hinted.timings_ms['bev_ms'] < full.timings_ms['bev_ms']
    assert not verifier.verify(query, match, yaw_hint=yaw + np.pi / 2).accepted


def test_band_given_as_heights_still_gives_the_full_pose(world, verifier):
    # what PreprocessResult provides: band (x, y, h) and raw ground; raw z is rebuilt
    def heights_only(band, heights, ground, pose):
        return np.column_stack([band[:, :2], heights]), ground, pose

    match_band, match_ground, match_pose = heights_only(*world.submap((0.0, 0.0), 0.0, 1))
    query_band, query_ground, query_pose = heights_only(*world.submap((3.0, 2.0), 1.2, 2))
    result = verifier.verify(
        verifier.prepare(query_band, ground_points=query_ground),
        verifier.prepare(match_band, ground_points=match_ground),
    )
    truth = np.linalg.inv(match_pose) @ query_pose
    translation_error, rotation_error = relative_error(result.transform, truth)
    assert result.accepted
    assert translation_error < 0.1 and rotation_error < 0.5
    assert abs(result.transform[2, 3] - truth[2, 3]) < 0.05


def test_rejects_two_different_places(world, verifier):
    other = World(seed=4)
    match = verifier.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    for seed, yaw in ((5, 0.3), (6, -1.9)):
        query = verifier.prepare(*other.submap((0.0, 0.0), yaw, seed=seed)[:3])
        result = verifier.verify(query, match)
        assert not result.accepted
        assert result.reason in ('low_correlation', 'low_fitness', 'high_rmse')
        assert result.fitness < 0.3


def test_low_bev_correlation_is_rejected_before_registration(world):
    strict = GeometricVerifier(VerificationConfig(min_correlation=0.99))
    match = strict.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    query = strict.prepare(*world.submap((2.0, 1.0), 0.5, seed=2)[:3])
    result = strict.verify(query, match)
    assert not result.accepted and result.reason == 'low_correlation'
    assert 'icp_ms' not in result.timings_ms and 0.5 < result.correlation < 0.99
    assert result.yaw_rad == pytest.approx(0.5, abs=0.05)  # the BEV guess is still reported


def test_a_registered_pair_farther_apart_than_max_offset_is_not_a_revisit(world):
    default = GeometricVerifier(VerificationConfig())
    match = default.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    far = default.verify(default.prepare(*world.submap((-4.0, 3.0), -2.5, seed=2)[:3]), match)
    assert not far.accepted and far.reason == 'too_far'
    assert np.hypot(*far.transform[:2, 3]) == pytest.approx(5.0, abs=0.1)  # still registered
    near = default.verify(default.prepare(*world.submap((2.5, -1.5), 0.7, seed=2)[:3]), match)
    assert near.accepted and near.reason == 'ok'


def test_far_apart_submaps_of_one_world_are_rejected(world, verifier):
    match = verifier.prepare(*world.submap((-14.0, -14.0), 0.0, seed=1)[:3])
    query = verifier.prepare(*world.submap((14.0, 14.0), 1.0, seed=2)[:3])  # 40 m apart
    assert not verifier.verify(query, match).accepted


def test_too_few_points_are_rejected_without_registration(verifier):
    few = verifier.prepare(np.zeros((10, 3)) + [5.0, 0.0, 2.0], np.full(10, 2.0))
    result = verifier.verify(few, few)
    assert not result.accepted and result.reason == 'too_few_points'


def test_rotated_images_follow_the_documented_orientation():
    # one point at x = +10 m, y = 0: row grows with x, column with y, sensor at the centre
    images = rotated_band_images(
        np.array([[10.25, 0.25]], np.float32), np.ones(1, np.float32), [0.0, np.pi / 2], 60, 0.5
    )
    assert images.shape == (2, 120, 120)
    assert np.argwhere(images[0] > 0).tolist() == [[80, 60]]
    # rotated by +90 degrees about z, (10, 0) moves to (0, 10): row 60, column 80
    assert np.argwhere(images[1] > 0).tolist() == [[59, 80]]


def test_correlation_finds_a_known_shift_with_sub_cell_accuracy():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-20.0, 20.0, (400, 2)).astype(np.float32)
    weights = np.ones(len(xy), np.float32)
    target = rotated_band_images(xy + [3.0, -2.0], weights, [0.0], 60, 0.5)[0]
    query = rotated_band_images(xy, weights, [0.0], 60, 0.5)
    scores, shifts = _correlate(query, target, 20)
    np.testing.assert_allclose(shifts[0] * 0.5, [3.0, -2.0], atol=0.26)
    assert scores[0] > 0.9


def test_best_correlations_equal_the_whole_inverse_fft_at_the_searched_shifts():
    """The re-ranking transforms back only the shifts it searches; the scores must be those
    of the plain double-precision FFT correlation, max over every angle and shift."""
    rng = np.random.default_rng(3)
    angles, targets, n, max_shift, sigma = 12, 5, 40, 4, 2.0
    sparse = (rng.random((angles + targets, n, n)) < 0.06) * rng.random((angles + targets, n, n))
    rotated, target = sparse[:angles], sparse[angles:]
    length = _correlation_length(n, max_shift)
    highpass = _highpass(length, sigma).astype(np.float64)
    query_spectra = np.conj(np.fft.rfft2(rotated, s=(length, length)) * highpass)
    target_spectra = np.fft.rfft2(target, s=(length, length)) * highpass
    shifts = np.arange(-max_shift, max_shift + 1) % length
    expected, where = [], []
    for spectrum in target_spectra:
        corr = np.fft.irfft2(spectrum[None] * query_spectra, s=(length, length))
        window = corr[:, shifts][:, :, shifts].reshape(angles, -1)
        q_norm = np.sqrt(
            np.fft.irfft2(query_spectra * np.conj(query_spectra), s=(length, length))[:, 0, 0]
        )
        t_norm = np.sqrt(np.fft.irfft2(spectrum * np.conj(spectrum), s=(length, length))[0, 0])
        normalised = window / (q_norm * t_norm)[:, None]
        expected.append(normalised.max())
        a, flat = np.unravel_index(int(np.argmax(normalised)), normalised.shape)
        where.append((a, *np.divmod(flat, 2 * max_shift + 1)))
    scores, angle_index, shift = _best_correlations(
        rotated.astype(np.float32), target.astype(np.float32), 4, sigma
    )
    np.testing.assert_allclose(scores, expected, atol=1e-5)
    found = [(a, i + max_shift, j + max_shift) for a, (i, j) in zip(angle_index, shift)]
    assert found == where
    assert np.ptp(scores) > 1e-3  # distinct targets, distinct scores: the test can fail


def test_voxel_downsample_and_band_cells_average_their_points():
    points = np.array([[0.1, 0.1, 0.1, 2.0], [0.2, 0.2, 0.2, 4.0], [5.0, 5.0, 5.0, 1.5]])
    down = voxel_downsample(points, 1.0)
    order = np.argsort(down[:, 0])
    np.testing.assert_allclose(down[order], [[0.15, 0.15, 0.15, 3.0], [5, 5, 5, 1.5]], atol=1e-6)
    centroids, counts = band_cells(points[:, [0, 1, 3]], 0.5)
    order = np.argsort(centroids[:, 0])
    np.testing.assert_allclose(centroids[order], [[0.15, 0.15], [5.0, 5.0]], atol=1e-6)
    np.testing.assert_array_equal(counts[order], [2, 1])


def _voxel_means_by_sorting(points, voxel):
    """voxel_downsample's formulation with np.unique (the reference for the compiled one)."""
    points = np.asarray(points, dtype=np.float64)
    keys = np.floor(points[:, :3] / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), points.shape[1]))
    for column in range(points.shape[1]):
        sums[:, column] = np.bincount(inverse, weights=points[:, column], minlength=len(counts))
    return (sums / counts[:, None]).astype(np.float32)


@pytest.mark.parametrize('extent', [60.0, 5000.0], ids=['submap', 'wide'])
def test_voxel_downsample_equals_the_sorted_formulation(extent):
    from forestlpr_ros.bench.clouds import forest_scene

    scene = forest_scene(60_000, seed=9).points.astype(np.float64)
    scene[:, :2] *= extent / 60.0
    heights = np.random.default_rng(9).uniform(1, 6, len(scene))
    band = np.column_stack([scene, heights])
    for voxel in (0.3, 1.0):
        np.testing.assert_array_equal(
            voxel_downsample(band, voxel), _voxel_means_by_sorting(band, voxel)
        )


def test_geometry_round_trips_through_its_array(world, verifier):
    geometry = verifier.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    assert geometry.points.dtype == np.float32 and geometry.points.shape[1] == 4
    assert len(geometry) <= verifier.config.max_points
    rebuilt = SubmapGeometry.from_array(geometry.points)
    np.testing.assert_array_equal(rebuilt.band, geometry.band)
    with pytest.raises(ValueError, match='shape'):
        SubmapGeometry.from_array(np.zeros((4, 3)))


def thicket_submap(seed: int, bushes: int = 900) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(band points, band h, ground points) of a place inside a thicket: bushes at random
    places, denser near the sensor (as a handheld scanner in a dense understorey sees
    them), no trunk standing out; a flat ground."""
    rng = np.random.default_rng(seed)
    radius = 14.0 * np.sqrt(rng.random(bushes)) ** 1.5
    angle = rng.uniform(-np.pi, np.pi, bushes)
    centres = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    per_bush = 60
    offsets = rng.normal(0.0, 0.45, (bushes, per_bush, 2))
    xy = (centres[:, None, :] + offsets).reshape(-1, 2)
    h = rng.uniform(1.0, 4.0, len(xy))
    ground_xy = rng.uniform(-25.0, 25.0, (20_000, 2))
    ground = np.column_stack([ground_xy, np.full(len(ground_xy), -1.5)])
    band = np.column_stack([xy, h - 1.5])
    return band, h, ground


def test_two_places_in_a_thicket_are_rejected_though_their_points_pair_up():
    """Clutter dense enough that any nearby pose pairs points (the karawatha failure): the
    band images, high-passed, no longer line up on the shared blob around the sensor, and
    the fitness has no peak at the registered pose."""
    default = GeometricVerifier(VerificationConfig())
    match = default.prepare(*thicket_submap(1))
    plain = GeometricVerifier(
        VerificationConfig(highpass_m=0.0, min_contrast=-1.0, min_correlation=0.25)
    )
    for seed in (2, 3, 4):
        query_points = thicket_submap(seed)
        fooled = plain.verify(plain.prepare(*query_points), plain.prepare(*thicket_submap(1)))
        assert fooled.accepted and fooled.fitness > 0.5  # the gates before the contrast
        result = default.verify(default.prepare(*query_points), match)
        assert not result.accepted
        assert result.reason in ('low_correlation', 'low_contrast')


def test_a_revisit_has_a_fitness_peak_at_its_pose(world):
    default = GeometricVerifier(VerificationConfig())
    match = default.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    result = default.verify(default.prepare(*world.submap((2.5, -1.5), 0.7, seed=2)[:3]), match)
    assert result.accepted and result.contrast > 2 * default.config.min_contrast


def test_yaw_only_fit_recovers_a_level_motion_and_keeps_roll_and_pitch_zero():
    from forestlpr_ros.loop_closure.verification import _rigid_fit

    rng = np.random.default_rng(5)
    source = rng.uniform(-10.0, 10.0, (500, 3))
    truth = yaw_transform(0.4, (1.5, -2.0, 0.3))
    target = source @ truth[:3, :3].T + truth[:3, 3]
    np.testing.assert_allclose(_rigid_fit(source, target, yaw_only=True), truth, atol=1e-9)
    tilted = target.copy()
    tilted[:, 2] += 0.05 * source[:, 0]  # a small tilt the level fit must not follow
    fit = _rigid_fit(source, tilted, yaw_only=True)
    np.testing.assert_allclose(fit[2, :3], [0.0, 0.0, 1.0], atol=1e-12)
    assert not np.allclose(_rigid_fit(source, tilted)[2, :3], [0.0, 0.0, 1.0], atol=1e-3)


def test_a_candidate_prepared_after_its_result_verifies_as_one_built_on_first_use(world):
    """prepare_candidate builds ahead what a match needs (normals, samples, ground index)
    and drops the query-only data: the same result, to the bit, as building it on use."""
    verifier = GeometricVerifier(VerificationConfig())
    query = verifier.prepare(*world.submap((1.5, -0.5), 0.6, seed=2)[:3])
    ahead = verifier.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    on_use = verifier.prepare(*world.submap((0.0, 0.0), 0.0, seed=1)[:3])
    verifier.prepare_query(ahead)
    verifier.prepare_candidate(ahead)
    assert 'tree' not in ahead._cache and 'source_normals' in ahead._cache
    first, second = verifier.verify(query, ahead), verifier.verify(query, on_use)
    assert first.accepted and second.accepted
    assert 'tree' not in on_use._cache  # a match built on use keeps no neighbour grid
    np.testing.assert_array_equal(first.transform, second.transform)
    np.testing.assert_array_equal(first.covariance, second.covariance)
    assert (first.fitness, first.rmse, first.contrast) == (
        second.fitness,
        second.rmse,
        second.contrast,
    )
