"""Geometric verification on simulated submaps: precision, pose error and time.

Submaps come from a Wild-Places-layout folder (``--data``, e.g. written by
``forestlpr simulate``) or are simulated in memory (``--preset``, ``--worlds``,
``--sequences``, ``--submaps``, ``--seed``; two worlds by default, so that the other world
gives every query a negative). Each is preprocessed once and turned into verification
geometry. Pairs, query newer than match (submaps of the other sequences count as older):

- revisits: for every ``--every``-th query, the nearest submap by ground truth that is
  >= ``--min-gap-s`` older and within ``--revisit-m`` (3 m);
- other places: a random older submap more than ``--far-m`` (25 m) away;
- in between: a random older submap 3-15 m away (``--mid``), where a correct alignment is a
  correct closure too;
- other worlds: with several worlds (simulated, ``--data`` repeated, or a folder of several
  environments), a random submap of another world: never a closure.

A verified pair is correct when its relative pose is within 1 m and 5 deg of the ground
truth T_match_query = inv(world_T_match) world_T_query; precision = correct / verified over
all pairs. Pose errors (median, p90) are over the verified revisits; times are those of
``GeometricVerifier.verify`` from cold geometry (normals and KD-trees rebuilt per pair, as
for a match just read from the database).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

#: ``forestlpr bench verify`` takes --config / --set (``args.forestlpr_config``), e.g.
#: ``--set verification.min_fitness=0.4``.
CONFIGURABLE = True
KINDS = ('revisit', 'mid', 'far', 'other_world')
CORRECT_M = 1.0
CORRECT_DEG = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        '--data',
        metavar='DIR',
        action='append',
        default=[],
        help='Wild-Places-layout folder to read (repeatable; each environment is a world)',
    )
    parser.add_argument('--preset', default='anymal', help='simulator preset (anymal)')
    parser.add_argument('--sequences', type=int, default=2, help='simulated sequences (2)')
    parser.add_argument('--submaps', type=int, default=80, help='submaps per sequence (80)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument(
        '--worlds',
        type=int,
        default=2,
        help='simulated worlds (seeds seed, seed + 1, ...); other worlds give the negatives (2)',
    )
    parser.add_argument('--every', type=int, default=2, help='use every n-th query (2)')
    parser.add_argument('--min-gap-s', type=float, default=60.0, help='revisit time gap (60)')
    parser.add_argument('--revisit-m', type=float, default=3.0, help='revisit distance (3)')
    parser.add_argument('--far-m', type=float, default=25.0, help='other-place distance (25)')
    parser.add_argument('--mid', action='store_true', help='also test 3-15 m pairs')


def _submaps(args: argparse.Namespace):
    """(stamps (N,) int64, poses (N,4,4), sequence (N,), world (N,), list of (M,3) clouds)."""
    stamps, poses, sequences, worlds, clouds = [], [], [], [], []
    if args.data:
        from forestlpr_ros.io.dataset import find_sequences, load_sequence

        world_ids: dict[tuple[int, str], int] = {}
        infos = [(d, info) for d, root in enumerate(args.data) for info in find_sequences(root)]
        for number, (root, info) in enumerate(infos):
            world = world_ids.setdefault((root, info.env), len(world_ids))
            sequence = load_sequence(info)
            for index in range(len(sequence)):
                stamps.append(int(sequence.stamps_ns[index]))
                poses.append(sequence.poses[index])
                sequences.append(number)
                worlds.append(world)
                clouds.append(sequence.load_points(index))
    else:
        from forestlpr_ros.sim.dataset import simulate_sequence

        for world in range(max(1, args.worlds)):
            for number in range(args.sequences):
                for submap in simulate_sequence(
                    args.preset, seed=args.seed + world, sequence=number, submaps=args.submaps
                ):
                    stamps.append(int(submap.stamp_ns))
                    poses.append(submap.pose)
                    sequences.append(world * args.sequences + number)
                    worlds.append(world)
                    clouds.append(submap.points)
    return (
        np.asarray(stamps, np.int64),
        np.asarray(poses, np.float64).reshape(-1, 4, 4),
        np.asarray(sequences),
        np.asarray(worlds),
        clouds,
    )


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    error = np.linalg.inv(truth) @ estimate
    angle = np.arccos(np.clip((np.trace(error[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return float(np.linalg.norm(error[:3, 3])), float(np.degrees(angle))


def _pairs(stamps, poses, sequences, worlds, args, rng) -> list[tuple[str, int, int]]:
    """(kind, query, match) with the match older (earlier sequence or earlier stamp)."""
    positions = poses[:, :3, 3]
    order = np.lexsort((stamps, sequences))  # time order within each sequence
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    pairs = []
    gap_ns = int(args.min_gap_s * 1e9)
    for query in order[:: max(1, args.every)]:
        elsewhere = np.flatnonzero(worlds != worlds[query])
        if len(elsewhere):
            pairs.append(('other_world', int(query), int(rng.choice(elsewhere))))
        older = (sequences < sequences[query]) | (
            (sequences == sequences[query]) & (stamps <= stamps[query] - gap_ns)
        )
        older &= (rank < rank[query]) & (worlds == worlds[query])
        candidates = np.flatnonzero(older)
        if len(candidates) == 0:
            continue
        distance = np.linalg.norm(positions[candidates] - positions[query], axis=1)
        nearest = int(np.argmin(distance))
        if distance[nearest] <= args.revisit_m:
            pairs.append(('revisit', int(query), int(candidates[nearest])))
        far = candidates[distance > args.far_m]
        if len(far):
            pairs.append(('far', int(query), int(rng.choice(far))))
        mid = candidates[(distance > args.revisit_m) & (distance <= 15.0)]
        if args.mid and len(mid):
            pairs.append(('mid', int(query), int(rng.choice(mid))))
    return pairs


def run(args: argparse.Namespace) -> dict:
    from forestlpr_ros.errors import BadPointCloud
    from forestlpr_ros.loop_closure.verification import GeometricVerifier, SubmapGeometry
    from forestlpr_ros.preprocessing import Preprocessor

    config = args.forestlpr_config
    stamps, poses, sequences, worlds, clouds = _submaps(args)
    preprocessor = Preprocessor(config.preprocess)
    verifier = GeometricVerifier(config.verification, config.bev)
    geometries: dict[int, np.ndarray] = {}
    bad = 0
    rng = np.random.default_rng(args.seed)
    pairs = _pairs(stamps, poses, sequences, worlds, args, rng)
    needed = sorted({i for _, q, m in pairs for i in (q, m)})
    for index in needed:
        try:
            result = preprocessor.run(clouds[index])
        except BadPointCloud:
            bad += 1
            continue
        geometries[index] = verifier.prepare(result.points, ground_points=result.ground).points

    records = []
    for kind, query, match in pairs:
        if query not in geometries or match not in geometries:
            continue
        truth = np.linalg.inv(poses[match]) @ poses[query]  # meaningless across worlds
        start = time.perf_counter()
        outcome = verifier.verify(
            SubmapGeometry.from_array(geometries[query]),
            SubmapGeometry.from_array(geometries[match]),
        )
        elapsed_ms = (time.perf_counter() - start) * 1e3
        error_m, error_deg = _pose_error(outcome.transform, truth)
        records.append((kind, outcome.accepted, error_m, error_deg, elapsed_ms, outcome.fitness))

    def select(kind: str | None = None, accepted: bool | None = None) -> list[tuple]:
        return [
            r
            for r in records
            if (kind is None or r[0] == kind) and (accepted is None or r[1] == accepted)
        ]

    verified = select(accepted=True)
    correct = [
        r for r in verified if r[0] != 'other_world' and r[2] <= CORRECT_M and r[3] <= CORRECT_DEG
    ]
    revisits = select('revisit')
    verified_revisits = select('revisit', True)
    times = [r[4] for r in records]
    translation = [r[2] for r in verified_revisits]
    rotation = [r[3] for r in verified_revisits]

    def median(values: list[float]) -> float | None:
        return round(float(np.median(values)), 4) if values else None

    def p90(values: list[float]) -> float | None:
        return round(float(np.percentile(values, 90)), 4) if values else None

    counts = {k: len(select(k)) for k in KINDS}
    accepted = {k: len(select(k, True)) for k in KINDS}
    return {
        'source': ','.join(args.data)
        or f'sim:{args.preset}:seeds{args.seed}-{args.seed + max(1, args.worlds) - 1}',
        'submaps': len(clouds),
        'unusable_submaps': bad,
        'pairs': counts,
        'verified': accepted,
        'precision': round(len(correct) / len(verified), 4) if verified else None,
        'recall_revisits': round(len(verified_revisits) / len(revisits), 4) if revisits else None,
        'median_translation_error_m': median(translation),
        'p90_translation_error_m': p90(translation),
        'median_rotation_error_deg': median(rotation),
        'p90_rotation_error_deg': p90(rotation),
        'median_verify_ms': median(times),
        'p90_verify_ms': p90(times),
        'median_verify_ms_by_kind': {
            k: median([r[4] for r in select(k)]) for k in KINDS if counts[k]
        },
        'median_fitness': {k: median([r[5] for r in select(k)]) for k in KINDS if counts[k]},
        'correct_within': {'m': CORRECT_M, 'deg': CORRECT_DEG},
    }


def format_result(result: dict) -> str:
    return '\n'.join(
        [
            f'source {result["source"]}: {result["submaps"]} submaps, pairs {result["pairs"]}, '
            f'verified {result["verified"]}',
            f'precision {result["precision"]}  recall of revisits {result["recall_revisits"]}',
            f'pose error median {result["median_translation_error_m"]} m '
            f'{result["median_rotation_error_deg"]} deg (p90 {result["p90_translation_error_m"]}'
            f' m {result["p90_rotation_error_deg"]} deg)',
            f'verify time median {result["median_verify_ms"]} ms, p90 {result["p90_verify_ms"]}'
            ' ms',
        ]
    )
