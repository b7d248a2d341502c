"""The one loop-closure code path: points -> preprocessing -> BEV -> model -> database ->
policy -> re-ranking -> geometric verification -> :class:`LoopClosure` records.

The ROS node and ``forestlpr replay`` call :meth:`LoopClosureDetector.process`; the evaluation
caches :meth:`LoopClosureDetector.prepare` (everything before the database) and calls
:meth:`LoopClosureDetector.process_prepared`, the same code from the search on, so what is
measured offline is what runs on the robot. Re-ranking (``verification.rerank_top_k``): the
descriptor's nearest K are ordered by how well their band images line up with the query's
under a yaw and shift search (a fraction of a registration's cost), and verified in that
order: the descriptor finds the neighbourhood, the trunks' layout picks the place.
Each submap is searched against the database *before* it is added (so it never matches
itself), then stored with its descriptor, stamp, run id, optional pose and the
voxel-downsampled geometry that later verifications of it need.

Multi-session: :meth:`LoopClosureDetector.load_database` loads the database of an earlier
mapping run (same descriptor identity) and starts a new run id; live submaps are then
matched against the old run (no time exclusion across runs) and the new one (with the
exclusion window) while they are added. :meth:`LoopClosureDetector.start_run` begins a new
run without forgetting anything (a bag played again, a clock reset). Each closure carries
the run ids of both submaps.
"""

from __future__ import annotations

import logging
import os
import time
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.config import (
    ForestLPRConfig,
    check_checkpoint_sections,
    flatten,
    is_checkpoint_field,
    with_overrides,
)
from forestlpr_ros.database.place_db import Match, PlaceDatabase
from forestlpr_ros.errors import BadConfig, BadDatabase, BadPointCloud
from forestlpr_ros.loop_closure.policy import CandidatePolicy, PolicyDecision
from forestlpr_ros.loop_closure.types import VERIFY_PARTS, LoopClosure
from forestlpr_ros.loop_closure.verification import (
    YAW_HINT_MIN_CORRELATION,
    GeometricVerifier,
    SubmapGeometry,
    VerificationResult,
)

logger = logging.getLogger(__name__)

_GEOMETRY_CACHE = 64
#: Re-ranking targets kept (~21 kB each): the newest entries are the likely candidates.
_RERANK_CACHE = 4096


@dataclass(frozen=True)
class PreparedSubmap:
    """A submap through the stages that need no database (:meth:`LoopClosureDetector.prepare`):
    its (D,) descriptor, verification geometry and the stage times (ms) they took."""

    descriptor: np.ndarray
    geometry: SubmapGeometry
    timings_ms: dict[str, float]


class LoopClosureDetector:
    """Loop closures for a stream of submaps; see the module docstring.

    ``config``: the whole pipeline configuration. ``extractor``: anything with
    ``describe(slices (S,G,G)) -> (D,)`` and ``dim`` (e.g.
    :class:`forestlpr_ros.model.inference.DescriptorExtractor`); ``checkpoint``: a path or a
    ``LoadedCheckpoint`` to build one from (default: the shipped weights) when no extractor
    is given. ``identity``: the descriptor identity stored in and checked against databases
    (derived from the checkpoint or the extractor's model when omitted). ``precision``: the
    inference path of the extractor built here (``auto``: the fastest accurate one).
    """

    def __init__(
        self,
        config: ForestLPRConfig | None = None,
        extractor: Any = None,
        checkpoint: Any = None,
        *,
        identity: str | None = None,
        precision: str = 'auto',
    ):
        from forestlpr_ros.model.checkpoint import (
            LoadedCheckpoint,
            default_checkpoint_path,
            descriptor_identity,
            load_checkpoint,
        )

        config = config if config is not None else ForestLPRConfig()
        from forestlpr_ros.threads import available_cores

        if extractor is None:
            from forestlpr_ros.model.inference import DescriptorExtractor

            loaded = checkpoint
            if not isinstance(loaded, LoadedCheckpoint):
                loaded = load_checkpoint(checkpoint or default_checkpoint_path())
            check_checkpoint_sections(loaded.config, config)
            # one core is kept for the geometry, which runs beside the model (prepare())
            threads = max(1, available_cores() - 1)
            extractor = DescriptorExtractor(
                loaded.model, config, threads=threads, precision=precision
            )
            identity = identity or descriptor_identity(config, loaded.weights_digest)
        elif identity is None:
            identity = getattr(extractor, 'identity', None)
            if identity is None:
                model = getattr(extractor, 'model', None)
                identity = descriptor_identity(config, model) if model is not None else None
            if identity is None:
                identity = descriptor_identity(config)
        from forestlpr_ros.frontend import Frontend

        self.config = config
        self.extractor = extractor
        self.identity: str = identity
        self.dim = int(extractor.dim)
        self.frontend = Frontend(config)
        self.policy = CandidatePolicy(config.policy)
        self.verifier = GeometricVerifier(config.verification, config.bev)
        self._database = PlaceDatabase(self.dim, self.identity, config.database)
        self.run_id = 0
        self._geometries: OrderedDict[int, SubmapGeometry] = OrderedDict()
        self._rerank_targets: OrderedDict[int, tuple[np.ndarray, float]] = OrderedDict()
        self.last_timings_ms: dict[str, float] = {}
        self.last_decision: PolicyDecision | None = None
        self.last_verification: VerificationResult | None = None
        # the geometry's own thread (see prepare()); none on a single core
        self._beside_model = (
            ThreadPoolExecutor(1, thread_name_prefix='forestlpr-geometry')
            if available_cores() > 1
            else None
        )
        # the last stored submap's candidate data, built on that thread after its result
        self._candidate_job: Future | None = None

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike | None = None,
        overrides: dict[str, Any] | None = None,
        precision: str = 'auto',
    ) -> LoopClosureDetector:
        """A detector on a checkpoint (default: the shipped weights) with its configuration.

        ``overrides``: dotted keys (``{'policy.distance_threshold': 0.3}``); the ``model.``
        and ``bev.`` sections come from the checkpoint and cannot be overridden.
        """
        from forestlpr_ros.model.checkpoint import default_checkpoint_path, load_checkpoint

        loaded = load_checkpoint(path or default_checkpoint_path())
        overrides = dict(overrides or {})
        baked = sorted(k for k in overrides if is_checkpoint_field(k))
        if baked:
            raise BadConfig(
                f'{baked[0]!r} is fixed by the checkpoint {str(loaded.path or path)!r} '
                'and cannot be overridden'
            )
        config = with_overrides(loaded.config, overrides) if overrides else loaded.config
        return cls(config, checkpoint=loaded, precision=precision)

    def update_config(self, config: ForestLPRConfig) -> None:
        """Take ``config``'s run-time settings (policy, verification, database search):
        every stage reads its section on each call. A field that is not ``live`` (it shapes
        the descriptors or the index already built) must stay as it is: BadConfig."""
        from forestlpr_ros.schema import leaf_fields

        specs = leaf_fields(ForestLPRConfig)
        before, after = flatten(self.config), flatten(config)
        fixed = sorted(
            name
            for name, value in after.items()
            if before[name] != value and not name.startswith('node.') and not specs[name].live
        )
        if fixed:
            raise BadConfig(f'{fixed[0]!r} is fixed once the detector is built')
        if config.verification != self.config.verification:
            # what the entries keep for verification follows its settings: rebuilt on use
            self._wait_for_candidate()
            self._rerank_targets.clear()
            self._geometries.clear()
        self.config = config
        self.policy.config = config.policy
        self.verifier.config = config.verification
        self._database.config = config.database

    # -- state ----------------------------------------------------------------------------

    @property
    def database(self) -> PlaceDatabase:
        return self._database

    def reset(self) -> None:
        """Forget every submap: an empty database, run 0, a fresh policy."""
        self._database = PlaceDatabase(self.dim, self.identity, self.config.database)
        self.run_id = 0
        self.policy.reset()
        self._geometries.clear()
        self._rerank_targets.clear()
        self.last_timings_ms = {}
        self.last_decision = None
        self.last_verification = None

    def start_run(self) -> int:
        """Later submaps form a new run (mapping session), matched against every earlier one
        without time exclusion; returns its id. Stamps may start over in it."""
        self.run_id = max([*self._database.run_ids, self.run_id]) + 1
        self.policy.reset()
        return self.run_id

    def save_database(self, directory: str | os.PathLike) -> Path:
        """Save the database atomically (see :meth:`PlaceDatabase.save`)."""
        return self._database.save(directory)

    def load_database(self, directory: str | os.PathLike) -> PlaceDatabase:
        """Load an earlier run's database (same descriptor identity); new submaps get a new
        run id, so they are matched against it without time exclusion."""
        database = PlaceDatabase.load(directory, self.identity, self.config.database)
        if database.dim != self.dim:
            raise BadDatabase(
                f'database {str(directory)!r} holds {database.dim}-d descriptors, '
                f'the model makes {self.dim}-d'
            )
        self._database = database
        self.run_id = max(database.run_ids, default=-1) + 1
        self.policy.reset()
        self._geometries.clear()
        self._rerank_targets.clear()
        return database

    # -- processing -----------------------------------------------------------------------

    def describe(self, points: np.ndarray) -> np.ndarray:
        """(N,3) float32 submap points -> (D,) float32 unit descriptor (no database)."""
        return self.extractor.describe(self.frontend.slices(points))

    def prepare(self, points: np.ndarray) -> PreparedSubmap:
        """The per-submap work that needs no database: preprocessing, BEV, descriptor and
        verification geometry. Bad input raises BadPointCloud.

        The geometry (and what verifying the submap as a query needs) is built on a thread
        of its own while the rasterisation and the model run on the other cores (the
        extractor the detector builds takes all cores but one). ``timings_ms['geometry']``
        is what it added after the model had finished."""
        pending: list[Future] = []

        def start_geometry(result: Any) -> None:
            if self._beside_model is not None:
                pending.append(self._beside_model.submit(self._query_geometry, result))

        seen = self.frontend.run(points, on_preprocessed=start_geometry)
        times = [time.perf_counter()]
        descriptor = self.extractor.describe(seen.slices)
        times.append(time.perf_counter())
        geometry = pending[0].result() if pending else self._query_geometry(seen.result)
        times.append(time.perf_counter())
        timings = {
            'preprocess': seen.preprocess_ms,
            'bev': seen.bev_ms,
            'model': (times[1] - times[0]) * 1e3,
            'geometry': (times[2] - times[1]) * 1e3,
        }
        return PreparedSubmap(np.asarray(descriptor, np.float32), geometry, timings)

    def process(
        self, points: np.ndarray, stamp_ns: int, pose: np.ndarray | None = None
    ) -> list[LoopClosure]:
        """Loop closures of the submap ``points`` (N,3) float32 (submap frame) at ``stamp_ns``.

        ``pose``: optional (4,4) world_T_submap (odometry), stored for the ratio test and
        for users. Returns at most one closure: the first of the candidates (the accepted
        top-1 and the next matches under the threshold, re-ranked by
        ``verification.rerank_top_k``, at most ``verification.candidates``) that verification
        accepts; unverified when verification is disabled. Bad input raises BadPointCloud;
        stamps must not go backwards within a run. ``last_timings_ms`` holds the stage times
        (ms) afterwards.
        """
        self._check_stamp(int(stamp_ns))
        return self._match_and_store(self.prepare(points), int(stamp_ns), pose)

    def process_prepared(
        self, prepared: PreparedSubmap, stamp_ns: int, pose: np.ndarray | None = None
    ) -> list[LoopClosure]:
        """:meth:`process` of a submap already through :meth:`prepare` (the evaluation
        caches those); everything from the database search on is the same code."""
        self._check_stamp(int(stamp_ns))
        return self._match_and_store(prepared, int(stamp_ns), pose)

    def _match_and_store(
        self, prepared: PreparedSubmap, stamp_ns: int, pose: np.ndarray | None
    ) -> list[LoopClosure]:
        self._wait_for_candidate()
        timings = dict.fromkeys(('preprocess', 'bev', 'model', 'search', 'rerank', 'verify'), 0.0)
        timings.update(dict.fromkeys(VERIFY_PARTS, 0.0))
        timings.update(prepared.timings_ms)
        start = tick = time.perf_counter()

        def lap(name: str, since: float) -> float:
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + (now - since) * 1e3
            return now

        geometry = prepared.geometry
        search_k = max(self.config.database.top_k, self.config.verification.rerank_top_k)
        matches = self._database.search(
            prepared.descriptor, stamp_ns, search_k, run_id=self.run_id
        )
        tick = lap('search', tick)
        decision = self.policy.decide(stamp_ns, matches, pose_of=self._database.pose)
        query_id = len(self._database)
        closures: list[LoopClosure] = []
        verification = None
        if decision.accepted and decision.match is not None:
            best = decision.match
            if self.config.verification.enabled:
                candidates = self._verification_candidates(best, matches, geometry)
                tick = lap('rerank', tick)
                for candidate, yaw_hint in candidates:
                    stored = self._geometry(candidate.id)
                    if stored is None:
                        logger.warning(
                            'entry %d has no stored geometry: cannot verify', candidate.id
                        )
                        continue
                    verification = self.verifier.verify(geometry, stored, yaw_hint=yaw_hint)
                    _add_verify_parts(timings, verification.timings_ms)
                    if verification.accepted:
                        closures.append(
                            _closure(query_id, stamp_ns, self.run_id, candidate, verification)
                        )
                        break
                tick = lap('verify', tick)
            else:
                closures.append(_closure(query_id, stamp_ns, self.run_id, best, None))
            if closures:
                self.policy.record_published(stamp_ns)
        added = self._database.add(
            prepared.descriptor, stamp_ns, self.run_id, pose, points=geometry.points
        )
        assert added == query_id
        self._remember(query_id, geometry)
        self._prepare_candidate(geometry)
        lap('add', tick)
        timings['total'] = sum(prepared.timings_ms.values()) + (time.perf_counter() - start) * 1e3
        self.last_timings_ms = timings
        self.last_decision = decision
        self.last_verification = verification
        return closures

    def _verification_candidates(
        self, best: Match, matches: Sequence[Match], geometry: SubmapGeometry | None = None
    ) -> list[tuple[Match, float | None]]:
        """The accepted top-1 and the next nearest matches under the distance threshold; the
        first ``verification.rerank_top_k`` of them re-ranked by band-image correlation
        with ``geometry`` (the query's; None: no re-ranking), those below
        ``rerank_min_correlation`` left out; at most ``verification.candidates`` in all,
        each with the re-ranking's yaw for the verification to refine (None: not re-ranked
        or too weak a peak to lead, the verification searches every yaw)."""
        config = self.config.verification
        threshold = self.config.policy.distance_threshold
        ordered = [best, *[m for m in matches if m.id != best.id and m.distance < threshold]]
        if geometry is not None and config.rerank_top_k > 1 and len(ordered) > 1:
            pool = ordered[: config.rerank_top_k]
            targets = [self._rerank_target(m.id) for m in pool]
            usable = [i for i, target in enumerate(targets) if target is not None]
            scores = np.full(len(pool), -1.0)
            yaws = np.zeros(len(pool))
            scores[usable], yaws[usable] = self.verifier.rerank(
                geometry, [targets[i] for i in usable]
            )
            order = np.argsort(-scores, kind='stable')
            order = order[scores[order] >= config.rerank_min_correlation]
            return [
                (pool[i], float(yaws[i]) if scores[i] >= YAW_HINT_MIN_CORRELATION else None)
                for i in order[: config.candidates]
            ]
        return [(match, None) for match in ordered[: config.candidates]]

    def _rerank_target(self, entry_id: int) -> tuple[np.ndarray, float] | None:
        """The entry's re-ranking target (cached; rebuilt from the stored geometry)."""
        cached = self._rerank_targets.get(entry_id)
        if cached is not None:
            self._rerank_targets.move_to_end(entry_id)
            return cached
        geometry = self._geometries.get(entry_id)
        if geometry is None:
            points = self._database.points(entry_id)
            if points is None or points.shape[1] != 4:
                return None
            geometry = SubmapGeometry.from_array(points)
        target = self.verifier.rerank_target(geometry)
        self._rerank_targets[entry_id] = target
        while len(self._rerank_targets) > _RERANK_CACHE:
            self._rerank_targets.popitem(last=False)
        return target

    def _prepare_candidate(self, geometry: SubmapGeometry) -> None:
        """What the stored submap needs as a later candidate (its normals, samples,
        re-ranking target: ~5 ms), built on the geometry's thread while the caller publishes
        the result; the next search waits for it (:meth:`_wait_for_candidate`)."""
        if self._beside_model is None or not self.config.verification.enabled:
            self.verifier.release_query(geometry)
            return
        self._candidate_job = self._beside_model.submit(self.verifier.prepare_candidate, geometry)

    def _wait_for_candidate(self) -> None:
        job, self._candidate_job = self._candidate_job, None
        if job is None:
            return
        try:
            job.result()
        except Exception as err:  # that entry builds what it lacks when it is a candidate
            logger.warning('could not prepare the last entry for verification: %s', err)

    def _check_stamp(self, stamp_ns: int) -> None:
        last = self._database.last_stamp_ns(self.run_id)
        if last is not None and stamp_ns < last:
            raise BadPointCloud(
                f'submap stamp {stamp_ns!r} ns is older than the previous submap '
                f'({last!r} ns); submaps must arrive in time order (reset() to restart)'
            )

    def _query_geometry(self, result: Any) -> SubmapGeometry:
        """:meth:`_prepare_geometry` and, with verification on, its query-side data."""
        geometry = self._prepare_geometry(result)
        if self.config.verification.enabled:
            self.verifier.prepare_query(geometry)
        return geometry

    def _prepare_geometry(self, result: Any) -> SubmapGeometry:
        """The verification geometry of a preprocessed submap: band (x, y, h) and the raw
        ground; the band's raw z is used when the result carries it (``band_z``), else
        rebuilt from the ground (see :meth:`GeometricVerifier.prepare`)."""
        band = np.asarray(result.points)
        ground = getattr(result, 'ground', None)
        raw_z = getattr(result, 'band_z', None)
        if raw_z is not None:
            raw = np.column_stack([band[:, :2], np.asarray(raw_z)])
            return self.verifier.prepare(raw, band[:, 2], ground)
        return self.verifier.prepare(band, ground_points=ground)

    def _geometry(self, entry_id: int) -> SubmapGeometry | None:
        cached = self._geometries.get(entry_id)
        if cached is not None:
            self._geometries.move_to_end(entry_id)
            return cached
        points = self._database.points(entry_id)
        if points is None or points.shape[1] != 4:
            return None
        geometry = SubmapGeometry.from_array(points)
        self._remember(entry_id, geometry)
        return geometry

    def _remember(self, entry_id: int, geometry: SubmapGeometry) -> None:
        self._geometries[entry_id] = geometry
        self._geometries.move_to_end(entry_id)
        while len(self._geometries) > _GEOMETRY_CACHE:
            self._geometries.popitem(last=False)


def _add_verify_parts(timings: dict[str, float], parts: dict[str, float]) -> None:
    bev, icp = parts.get('bev_ms', 0.0), parts.get('icp_ms', 0.0)
    timings['verify_bev'] += bev
    timings['verify_icp'] += icp
    timings['verify_checks'] += max(0.0, parts.get('total_ms', bev + icp) - bev - icp)


def _closure(
    query_id: int,
    stamp_ns: int,
    run_id: int,
    match: Match,
    verification: VerificationResult | None,
) -> LoopClosure:
    """The record of a published match; unverified (the record's defaults) without a
    verification."""
    registration: dict[str, Any] = {}
    if verification is not None:
        registration = {
            name: getattr(verification, name)
            for name in ('fitness', 'rmse', 'transform', 'covariance', 'yaw_rad')
        }
    return LoopClosure(
        query_id=query_id,
        match_id=match.id,
        query_stamp_ns=stamp_ns,
        match_stamp_ns=match.stamp_ns,
        distance=match.distance,
        verified=verification is not None,
        query_run_id=int(run_id),
        match_run_id=int(match.run_id),
        **registration,
    )
