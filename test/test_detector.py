"""The loop-closure detector end to end: preprocessing -> model -> database -> verification."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forestlpr_ros.bench.clouds import forest_like_cloud
from forestlpr_ros.config import ForestLPRConfig, ModelConfig, with_overrides
from forestlpr_ros.errors import BadConfig, BadDatabase, BadPointCloud
from forestlpr_ros.loop_closure import LoopClosure, LoopClosureDetector
from forestlpr_ros.loop_closure.verification import YAW_HINT_MIN_CORRELATION
from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
from forestlpr_ros.model.inference import DescriptorExtractor
from forestlpr_ros.model.network import ForestLPR

SECOND = 1_000_000_000
SMALL_MODEL = ModelConfig(
    image_size=120, patch_size=20, embed_dim=48, depth=2, num_heads=2, levels=(1, 2), output_dim=64
)


def make_config(**overrides) -> ForestLPRConfig:
    config = ForestLPRConfig(model=SMALL_MODEL)
    defaults = {
        'database.exclude_recent_s': 0.0,
        'database.exclude_recent_n': 1,
        'policy.distance_threshold': 2.0,  # let every top-1 reach verification
    }
    return with_overrides(config, {**defaults, **overrides})


def make_extractor(config: ForestLPRConfig, seed: int = 0) -> DescriptorExtractor:
    torch.manual_seed(seed)  # a random-weight model: retrieval is weak, verification is not
    model = ForestLPR(config.model, config.bev.num_slices).eval()
    return DescriptorExtractor(model, config, precision='fp32')


def transformed(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """The cloud as seen from a sensor at ``transform`` (T_old_new) in the old frame."""
    return ((points - transform[:3, 3]) @ transform[:3, :3]).astype(np.float32)


def yaw_transform(yaw: float, translation: tuple[float, float, float]) -> np.ndarray:
    transform = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    transform[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    transform[:3, 3] = translation
    return transform


@pytest.fixture(scope='module')
def clouds() -> dict[str, np.ndarray]:
    place = forest_like_cloud(120_000, seed=11)
    return {
        'place': place,
        'other': forest_like_cloud(120_000, seed=12),
        'revisit': transformed(place, yaw_transform(0.25, (1.2, -0.8, 0.0))),
    }


@pytest.fixture(scope='module')
def config() -> ForestLPRConfig:
    return make_config()


@pytest.fixture(scope='module')
def extractor(config) -> DescriptorExtractor:
    return make_extractor(config)


def test_a_rigidly_moved_copy_is_found_and_verified(clouds, config, extractor, tmp_path):
    detector = LoopClosureDetector(config, extractor=extractor)
    assert detector.process(clouds['place'], 0) == []  # empty database: nothing to match
    assert detector.last_decision.reason == 'no_candidates'
    closures = detector.process(clouds['revisit'], 10 * SECOND, pose=np.eye(4))
    assert len(closures) == 1
    closure = closures[0]
    assert isinstance(closure, LoopClosure)
    assert (closure.query_id, closure.match_id) == (1, 0)
    assert (closure.query_stamp_ns, closure.match_stamp_ns) == (10 * SECOND, 0)
    assert closure.verified and closure.fitness > 0.8 and closure.rmse < 0.3
    truth = yaw_transform(0.25, (1.2, -0.8, 0.0))  # T_match_query
    error = np.linalg.inv(truth) @ closure.transform
    assert np.linalg.norm(error[:3, 3]) < 0.1
    assert closure.yaw_rad == pytest.approx(0.25, abs=0.01)
    assert closure.covariance.shape == (6, 6) and closure.transform.dtype == np.float64
    assert 0.0 <= closure.distance <= 2.0
    timings = detector.last_timings_ms
    assert set(timings) >= {'preprocess', 'bev', 'model', 'search', 'verify', 'total'}
    assert timings['total'] >= timings['preprocess'] + timings['model'] > 0
    assert len(detector.database) == 2 and detector.database.pose(1) is not None
    detector.save_database(tmp_path / 'db')

    # a different place: retrieval proposes one of the two entries, verification says no
    assert detector.process(clouds['other'], 20 * SECOND) == []
    assert detector.last_decision.accepted and detector.last_decision.match.id in (0, 1)
    # re-ranking drops it (its band image lines up with neither) or verification rejects it
    rejected = detector.last_verification
    assert rejected is None or rejected.reason in (
        'low_correlation',
        'low_fitness',
        'high_rmse',
        'low_contrast',
    )

    # multi-session: a new detector loads the first run's database and re-localises in it,
    # even at a stamp earlier than every stored one (no time exclusion across runs)
    later = LoopClosureDetector(config, extractor=extractor)
    later.load_database(tmp_path / 'db')
    assert later.run_id == 1
    relocalised = later.process(clouds['place'], 0)
    assert len(relocalised) == 1 and relocalised[0].match_id in (0, 1)
    assert relocalised[0].verified
    assert later.database.run_ids == [0, 1] and later.database.run_id(2) == 1


def test_verification_can_be_disabled_and_spacing_applies(clouds, extractor):
    config = make_config(**{'verification.enabled': False, 'policy.min_spacing_s': 15.0})
    detector = LoopClosureDetector(config, extractor=extractor)
    detector.process(clouds['place'], 0)
    unverified = detector.process(clouds['other'], 10 * SECOND)
    assert len(unverified) == 1 and not unverified[0].verified
    assert np.array_equal(unverified[0].transform, np.eye(4))
    assert detector.process(clouds['revisit'], 20 * SECOND) == []  # 10 s after the last
    assert detector.last_decision.reason == 'spacing'
    detector.reset()
    assert len(detector.database) == 0 and detector.run_id == 0


def test_bad_input_is_rejected_and_leaves_the_database_alone(clouds, config, extractor):
    detector = LoopClosureDetector(config, extractor=extractor)
    detector.process(clouds['place'], 5 * SECOND)
    with pytest.raises(BadPointCloud):
        detector.process(np.zeros((0, 3), np.float32), 6 * SECOND)
    with pytest.raises(BadPointCloud, match='older than the previous submap'):
        detector.process(clouds['place'], 4 * SECOND)
    assert len(detector.database) == 1


def test_a_database_of_another_model_is_refused(clouds, config, extractor, tmp_path):
    detector = LoopClosureDetector(config, extractor=extractor)
    detector.process(clouds['place'], 0)
    detector.save_database(tmp_path / 'db')
    other = LoopClosureDetector(config, extractor=make_extractor(config, seed=1))
    assert other.identity != detector.identity
    with pytest.raises(BadDatabase, match='identity'):
        other.load_database(tmp_path / 'db')


def test_from_checkpoint_uses_its_configuration(config, extractor, tmp_path):
    path = tmp_path / 'model.pt'
    save_checkpoint(path, extractor.model, config, {'note': 'random weights'})
    detector = LoopClosureDetector.from_checkpoint(path, {'policy.distance_threshold': 0.3})
    assert detector.config.policy.distance_threshold == 0.3
    assert detector.config.model == SMALL_MODEL
    assert detector.identity == load_checkpoint(path).identity
    with pytest.raises(BadConfig, match='fixed by the checkpoint'):
        LoopClosureDetector.from_checkpoint(path, {'model.depth': 4})


def test_a_rejected_top1_gives_way_to_the_next_candidates(clouds, extractor):
    from forestlpr_ros.database.place_db import Match

    # the revisit's true place is in the database beside another place: with two candidates
    # verified, the closure is found whichever of the two the random-weight model ranks first
    config = make_config(**{'verification.candidates': 2})
    detector = LoopClosureDetector(config, extractor=extractor)
    detector.process(clouds['other'], 0)
    detector.process(clouds['place'], 1 * SECOND)
    closures = detector.process(clouds['revisit'], 10 * SECOND)
    assert [c.match_id for c in closures] == [1]

    # candidates: the accepted top-1 first, then the nearest ones under the threshold
    detector = LoopClosureDetector(
        make_config(**{'verification.candidates': 3, 'policy.distance_threshold': 0.3}),
        extractor=extractor,
    )
    matches = [Match(4, 0.1, 0), Match(2, 0.2, 0), Match(7, 0.35, 0), Match(1, 0.25, 0)]
    chosen = detector._verification_candidates(matches[0], matches)
    assert [(m.id, yaw) for m, yaw in chosen] == [(4, None), (2, None), (1, None)]
    with pytest.raises(BadConfig, match='verification.candidates'):
        make_config(**{'verification.candidates': 0})


def test_a_new_run_takes_stamps_that_start_over_and_closures_name_both_runs(clouds, extractor):
    detector = LoopClosureDetector(
        make_config(**{'verification.enabled': False}), extractor=extractor
    )
    assert detector.process(clouds['place'], 100 * SECOND) == []
    (same,) = detector.process(clouds['place'], 200 * SECOND)
    assert (same.query_run_id, same.match_run_id) == (0, 0) and same.same_run
    with pytest.raises(BadPointCloud, match='older than the previous submap'):
        detector.process(clouds['place'], 100 * SECOND)  # the same stamps again: rejected
    assert detector.start_run() == 1
    (across,) = detector.process(clouds['place'], 100 * SECOND)  # ... unless a new run
    assert (across.query_run_id, across.match_run_id) == (1, 0) and not across.same_run
    assert across.as_dict()['match_run_id'] == 0
    assert detector.database.run_ids == [0, 1] and len(detector.database) == 3
    assert detector.start_run() == 2  # an empty run still counts up, never reuses an id


def test_live_reranking_settings_rebuild_the_kept_targets(clouds, extractor):
    """The kept re-ranking targets follow a live change of the re-ranking's settings (their
    spectra's size does): the next revisit is re-ranked and verified as before."""
    config = make_config(**{'verification.rerank_top_k': 10})
    detector = LoopClosureDetector(config, extractor=extractor)
    detector.process(clouds['other'], 0)
    detector.process(clouds['place'], 1 * SECOND)
    assert detector.process(clouds['revisit'], 2 * SECOND)
    before = detector._rerank_target(1)[0].shape
    detector.update_config(with_overrides(config, {'verification.rerank_max_shift': 20.0}))
    (closure,) = detector.process(clouds['revisit'], 3 * SECOND)
    assert closure.match_id in (1, 2) and detector._rerank_target(1)[0].shape != before


def test_stored_submaps_are_ready_candidates_and_follow_live_settings(clouds, extractor):
    """After its result a stored submap gets what it needs as a candidate (normals at its
    ICP sample) and loses its query-only neighbour grid; a live change of the ICP sample's
    size rebuilds those samples and normals instead of keeping stale ones."""
    config = make_config()
    detector = LoopClosureDetector(config, extractor=extractor)
    detector.process(clouds['place'], 0)
    detector._wait_for_candidate()
    stored = detector._geometry(0)
    assert 'tree' not in stored._cache and len(stored._cache['source_normals']) == len(
        stored._cache['source']
    )
    smaller = len(stored._cache['source']) // 2
    detector.update_config(with_overrides(config, {'verification.icp_source_points': smaller}))
    (closure,) = detector.process(clouds['revisit'], 1 * SECOND)
    assert closure.match_id == 0 and len(detector._geometry(0)._cache['source']) == smaller


def test_reranking_puts_the_place_that_lines_up_first(clouds, extractor):
    from forestlpr_ros.database.place_db import Match

    overrides = {'verification.rerank_top_k': 10, 'verification.candidates': 1}
    detector = LoopClosureDetector(make_config(**overrides), extractor=extractor)
    detector.process(clouds['other'], 0)
    detector.process(clouds['place'], 1 * SECOND)
    query = detector.prepare(clouds['revisit'])
    # the descriptor ranks the other place first: re-ranking by band correlation swaps them
    matches = [Match(0, 0.01, 0), Match(1, 0.02, SECOND)]
    chosen = detector._verification_candidates(matches[0], matches, query.geometry)
    assert [m.id for m, _ in chosen] == [1]
    scores, yaws = detector.verifier.rerank(
        query.geometry, [detector._rerank_target(0), detector._rerank_target(1)]
    )
    assert scores[1] > scores[0] + 0.1
    assert abs(np.angle(np.exp(1j * (yaws[1] - 0.25)))) < np.radians(10)  # the revisit's turn
    # the verification refines that yaw only where the peak stands above the noise
    expected_hint = yaws[1] if scores[1] >= YAW_HINT_MIN_CORRELATION else None
    assert chosen[0][1] == expected_hint
    # without re-ranking the descriptor's order stands; a floor drops what does not line up
    plain = LoopClosureDetector(
        make_config(**{'verification.candidates': 1, 'verification.rerank_top_k': 0}),
        extractor=extractor,
    )._verification_candidates(matches[0], matches, query.geometry)
    assert [m.id for m, _ in plain] == [0]
    strict = with_overrides(detector.config, {'verification.rerank_min_correlation': 0.99})
    detector.config = strict
    assert detector._verification_candidates(matches[0], matches, query.geometry) == []
    # through process_prepared, the node's path from the search on: nothing lines up well
    # enough to be verified, yet the submap is stored; with the floor at 0 the same revisit
    # closes with its identical copy (entry 2), the candidate that lines up best
    closures = detector.process_prepared(query, 10 * SECOND)
    assert closures == [] and len(detector.database) == 3
    detector.config = with_overrides(strict, {'verification.rerank_min_correlation': 0.0})
    (closure,) = detector.process_prepared(detector.prepare(clouds['revisit']), 11 * SECOND)
    assert closure.match_id == 2 and closure.verified
    with pytest.raises(BadConfig, match='rerank_min_correlation'):
        make_config(**{'verification.rerank_min_correlation': 1.5})


def test_update_config_takes_run_time_settings_and_refuses_the_rest(clouds, extractor):
    detector = LoopClosureDetector(make_config(), extractor=extractor)
    detector.process(clouds['place'], 0)
    stricter = with_overrides(
        detector.config, {'policy.distance_threshold': 0.0, 'database.top_k': 3}
    )
    detector.update_config(stricter)
    assert detector.policy.config.distance_threshold == 0.0
    assert detector.database.config.top_k == 3
    assert detector.process(clouds['revisit'], 10 * SECOND) == []  # no top-1 is below 0
    assert detector.last_decision.reason != 'no_candidates'
    for fixed in ({'preprocess.crop_radius': 20.0}, {'database.index': 'hnsw'}):
        with pytest.raises(BadConfig, match='fixed once the detector is built'):
            detector.update_config(with_overrides(detector.config, fixed))
    assert detector.config == stricter  # a refused change leaves everything as it was
