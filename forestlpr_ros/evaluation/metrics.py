"""The Wild-Places place-recognition metrics, computed exactly as its evaluation scripts do.

Pure numpy. Two protocols (docs/design.md §3):

Intra-sequence (loop closure), one time-ordered sequence:

- Submap ``q`` is a *query* only if ``t_q - t_0 >= T`` (T = ``time_window_s``).
- Its *database* is the submaps with ``t_i <= t_q - T`` (at least T seconds older). Because the
  stamps are sorted, that is always a prefix ``[0, n_q)`` of the sequence; ``t_0`` is always in
  it, so every query has a non-empty database. (The Wild-Places script slices ``[:tt + 1]``
  where ``tt`` is the first submap *newer* than ``t_q - T``: one submap inside the window slips
  into its database. ``reference_window=True`` reproduces that off-by-one.)
- The query is a *revisit* if some database submap lies strictly closer than ``threshold_m``
  (planar x/y distance, like Wild-Places' easting/northing; ``< 3 m``: a submap exactly 3 m
  away is not a revisit).
- Top-1 = the database submap with the smallest descriptor distance (ties: the oldest, i.e.
  the lowest index, as ``np.argmin``). It is *correct* if it lies strictly closer than
  ``threshold_m``. ``R@1 = correct / revisits`` (NaN when a sequence has no revisit).
- Max F1: for each of 1000 thresholds ``linspace(0, 1, 1000)`` on the top-1 distance ``d``:
  ``d < threshold`` (strictly below) is a positive prediction, TP if the top-1 is correct,
  otherwise FP; ``d >= threshold`` (at or above) is a negative, FN if the query is a revisit,
  otherwise TN. ``P = TP / (TP + FP)``, ``R = TP / (TP + FN)``, ``F1 = 2PR / (P + R)``, taken as
  0 where TP = 0; the best F1 over the thresholds is reported. A sequence without any
  revisit has neither R@1 nor F1 (both NaN here, ``null`` in JSON; the script reports F1 0).

Inter-sequence (re-localisation), every ordered pair (database sequence, query sequence) of one
environment:

- A query is evaluated only if some database submap lies within ``threshold_m`` (``<= 3 m``,
  as sklearn's ``KDTree.query_radius`` that builds Wild-Places' ground truth; note the
  inclusive bound, unlike the intra protocol).
- The top 25 database submaps by descriptor distance are ranked (ties: lower database index
  first). ``R@1`` = fraction of evaluated queries whose rank-1 result is a true match; the
  reciprocal rank is ``1 / rank`` of the first true match in the top 25 and **0 when none of
  the top 25 is a true match** (docs/design.md; the Wild-Places script instead averages over the
  found queries only, reported here as ``mrr_found_only``). Both are averaged over the pairs.

Descriptor distance: cosine distance ``1 - cos`` between L2-normalised descriptors, which lies
in ``[0, 2]``; it is clipped to ``[0, 1]`` (anti-correlated descriptors count as distance 1),
which leaves the F1 sweep over ``[0, 1]`` unchanged because nothing at or above 1 is ever a
positive. Methods with their own score (Scan Context, MapClosures) must hand in distances in
``[0, 1]`` too; "no candidate" is top-1 index ``-1`` with distance 1.

All fractions are in ``[0, 1]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from forestlpr_ros.errors import BadDataset

NUM_F1_THRESHOLDS = 1000
INTER_TOP_K = 25
REVISIT_THRESHOLD_M = 3.0


def f1_thresholds(num: int = NUM_F1_THRESHOLDS) -> np.ndarray:
    """The Wild-Places F1 sweep: ``num`` thresholds evenly over ``[0, 1]``, float64 (num,)."""
    return np.linspace(0.0, 1.0, num)


def planar_positions(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses (or (N, >=2) positions) -> (N, 2) float64 x/y positions in metres."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 3 and poses.shape[1:] == (4, 4):
        return poses[:, :2, 3].copy()
    if poses.ndim == 2 and poses.shape[1] >= 2:
        return poses[:, :2].copy()
    raise BadDataset(f'expected (N, 4, 4) poses or (N, 2|3) positions, got shape {poses.shape!r}')


def cosine_distances(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """Cosine distance ``clip(1 - q . d, 0, 1)`` of L2-normalised descriptors.

    queries (Q, D), database (N, D), any float dtype -> (Q, N) float64 in [0, 1]. The inputs are
    assumed L2-normalised (the model's output is); they are not re-normalised here.
    """
    queries = np.asarray(queries, dtype=np.float64)
    database = np.asarray(database, dtype=np.float64)
    return np.clip(1.0 - queries @ database.T, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# intra-sequence


def _check_stamps(stamps_s: np.ndarray) -> np.ndarray:
    stamps_s = np.asarray(stamps_s, dtype=np.float64)
    if stamps_s.ndim != 1:
        raise BadDataset(f'stamps must be one-dimensional, got shape {stamps_s.shape!r}')
    if stamps_s.size and np.any(np.diff(stamps_s) < 0):
        first = int(np.argmax(np.diff(stamps_s) < 0))
        raise BadDataset(
            f'stamps must be in time order; stamp {first + 1} ({stamps_s[first + 1]!r} s) is '
            f'older than stamp {first} ({stamps_s[first]!r} s)'
        )
    return stamps_s


def database_sizes(
    stamps_s: np.ndarray,
    time_window_s: float,
    *,
    exclude_recent_n: int = 0,
    reference_window: bool = False,
) -> np.ndarray:
    """(N,) int64: submap ``q`` may match the prefix ``[0, size[q])`` of its own sequence: the
    submaps before it with ``t <= t_q - T`` and at least ``exclude_recent_n`` submaps stamped
    before it (the rule of ``PlaceDatabase.eligible_ranges``), plus the first newer one when
    ``reference_window``."""
    stamps_s = _check_stamps(stamps_s)
    sizes = np.searchsorted(stamps_s, stamps_s - time_window_s, side='right').astype(np.int64)
    order = np.arange(stamps_s.size)
    sizes = np.minimum(sizes + 1 if reference_window else sizes, order)  # only earlier ones
    if exclude_recent_n:
        before = np.searchsorted(stamps_s, stamps_s, side='left')  # stamped strictly before
        sizes = np.minimum(sizes, np.maximum(before - int(exclude_recent_n) + 1, 0))
    return sizes


def intra_windows(
    stamps_s: np.ndarray, time_window_s: float, *, reference_window: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Which submaps are queries and how large each one's database prefix is.

    stamps_s (N,) seconds, non-decreasing. Returns ``(is_query (N,) bool, database_size (N,)
    int64)``: submap ``q``'s database is ``[0, database_size[q])`` (:func:`database_sizes`).
    ``database_size`` is 0 for non-queries.
    """
    stamps_s = _check_stamps(stamps_s)
    if stamps_s.size == 0:
        return np.zeros(0, bool), np.zeros(0, np.int64)
    is_query = stamps_s - stamps_s[0] >= time_window_s
    sizes = database_sizes(stamps_s, time_window_s, reference_window=reference_window)
    sizes[~is_query] = 0
    return is_query, sizes


def nearest_eligible_m(
    positions: np.ndarray, sizes: np.ndarray, earlier_positions: np.ndarray | None = None
) -> np.ndarray:
    """(N,) planar metres from each submap to the nearest submap it may match: the prefix
    ``[0, sizes[q])`` of its own sequence and, for a later session, every submap of the
    earlier ones (``earlier_positions`` (M, 2|3) or poses); inf where there is none. A submap
    is a *revisit* when this is below the revisit threshold: the one definition the
    intra-sequence metrics and the closure scoring share."""
    xy = planar_positions(positions)
    sizes = np.asarray(sizes, np.int64)
    out = np.full(xy.shape[0], np.inf)
    if earlier_positions is not None and len(earlier_positions):
        from scipy.spatial import cKDTree

        out, _ = cKDTree(planar_positions(earlier_positions)).query(xy, k=1)
        out = np.asarray(out, np.float64)
    for q in np.flatnonzero(sizes > 0):
        own = np.sqrt(((xy[: sizes[q]] - xy[q]) ** 2).sum(axis=1)).min()
        out[q] = min(out[q], own)
    return out


def intra_top1_from_descriptors(
    descriptors: np.ndarray,
    stamps_s: np.ndarray,
    time_window_s: float,
    *,
    reference_window: bool = False,
    chunk: int = 1024,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-1 retrieval of every query against its own database prefix, by cosine distance.

    descriptors (N, D) L2-normalised, stamps_s (N,). Returns ``(top1_index (N,) int64,
    top1_distance (N,) float64)``; -1 and 1.0 for submaps that are not queries. Ties go to the
    lowest index (the oldest submap).
    """
    descriptors = np.asarray(descriptors)
    is_query, sizes = intra_windows(stamps_s, time_window_s, reference_window=reference_window)
    if descriptors.shape[0] != sizes.size:
        raise BadDataset(
            f'{descriptors.shape[0]} descriptors for {sizes.size} stamps; they must match'
        )
    top1 = np.full(sizes.size, -1, np.int64)
    dist = np.ones(sizes.size, np.float64)
    queries = np.flatnonzero(is_query)
    for start in range(0, queries.size, chunk):
        rows = queries[start : start + chunk]
        width = int(sizes[rows].max())
        d = cosine_distances(descriptors[rows], descriptors[:width])
        d[np.arange(width)[None, :] >= sizes[rows][:, None]] = np.inf
        top1[rows] = np.argmin(d, axis=1)
        dist[rows] = d[np.arange(rows.size), top1[rows]]
    return top1, dist


@dataclass(frozen=True)
class IntraMetrics:
    """Intra-sequence results of one method on one sequence.

    Per-query arrays are over the Q counted queries (in time order): ``query_index`` (Q,) int64
    into the sequence, ``top1_index`` (Q,) int64 (-1: no candidate), ``top1_distance`` (Q,)
    float64 in [0, 1], ``top1_geo_m`` (Q,) planar metres (inf: no candidate), ``is_revisit``,
    ``correct`` (Q,) bool. Curves are over ``thresholds`` (T,).
    """

    r1: float
    f1: float
    best_threshold: float
    num_submaps: int
    num_queries: int
    num_revisits: int
    num_correct: int
    query_index: np.ndarray
    top1_index: np.ndarray
    top1_distance: np.ndarray
    top1_geo_m: np.ndarray
    is_revisit: np.ndarray
    correct: np.ndarray
    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    f1_curve: np.ndarray

    def summary(self) -> dict[str, float | int | None]:
        """JSON-ready scalars (NaN -> None)."""
        return {
            'r1': _none_if_nan(self.r1),
            'f1': _none_if_nan(self.f1),
            'best_threshold': _none_if_nan(self.best_threshold),
            'num_submaps': self.num_submaps,
            'num_queries': self.num_queries,
            'num_revisits': self.num_revisits,
            'num_correct': self.num_correct,
        }


def _none_if_nan(value: float) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def max_f1(
    top1_distance: np.ndarray,
    correct: np.ndarray,
    is_revisit: np.ndarray,
    thresholds: np.ndarray | None = None,
) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
    """The F1 sweep on top-1 distances. Returns ``(f1_max, best_threshold, precision (T,),
    recall (T,), f1 (T,))``; positives are ``distance < threshold`` (strictly below)."""
    thresholds = f1_thresholds() if thresholds is None else np.asarray(thresholds, np.float64)
    d = np.asarray(top1_distance, np.float64)[:, None]
    correct = np.asarray(correct, bool)[:, None]
    revisit = np.asarray(is_revisit, bool)[:, None]
    positive = d < thresholds[None, :]
    tp = (positive & correct).sum(axis=0).astype(np.float64)
    fp = (positive & ~correct).sum(axis=0).astype(np.float64)
    fn = (~positive & revisit).sum(axis=0).astype(np.float64)
    with np.errstate(invalid='ignore', divide='ignore'):
        precision = np.where(tp > 0, tp / (tp + fp), 0.0)
        recall = np.where(tp > 0, tp / (tp + fn), 0.0)
        f1 = np.where(tp > 0, 2 * precision * recall / (precision + recall), 0.0)
    if f1.size == 0 or not np.any(f1 > 0):
        return 0.0, float('nan'), precision, recall, f1
    best = int(np.argmax(f1))  # first threshold reaching the maximum, like the reference's '>'
    return float(f1[best]), float(thresholds[best]), precision, recall, f1


def evaluate_intra(
    positions: np.ndarray,
    stamps_s: np.ndarray,
    top1_index: np.ndarray,
    top1_distance: np.ndarray,
    *,
    time_window_s: float,
    threshold_m: float = REVISIT_THRESHOLD_M,
    thresholds: np.ndarray | None = None,
    reference_window: bool = False,
    nearest_m: np.ndarray | None = None,
) -> IntraMetrics:
    """Score a method's top-1 answers on one sequence under the intra-sequence protocol.

    positions (N, 2|3) or poses (N, 4, 4) in metres (x/y used), stamps_s (N,) seconds in time
    order, top1_index (N,) int (the method's top-1 database submap for every submap; entries of
    non-queries are ignored; -1 = no candidate), top1_distance (N,) in [0, 1] (lower = more
    similar). Raises BadDataset if a top-1 lies outside the query's database window.
    ``nearest_m``: :func:`nearest_eligible_m` of the sequence, where the caller computed it
    already (once per sequence for every method).
    """
    positions = planar_positions(positions)
    is_query, sizes = intra_windows(stamps_s, time_window_s, reference_window=reference_window)
    n = sizes.size
    top1_index = np.asarray(top1_index, np.int64)
    top1_distance = np.clip(np.asarray(top1_distance, np.float64), 0.0, 1.0)
    if positions.shape[0] != n or top1_index.shape != (n,) or top1_distance.shape != (n,):
        raise BadDataset(
            f'positions {positions.shape!r}, top1_index {top1_index.shape!r} and top1_distance '
            f'{top1_distance.shape!r} must all have {n} rows'
        )
    rows = np.flatnonzero(is_query)
    t1 = top1_index[rows]
    outside = (t1 >= sizes[rows]) | (t1 < -1)
    if np.any(outside):
        bad = int(rows[np.argmax(outside)])
        raise BadDataset(
            f'top-1 of query {bad} is submap {int(top1_index[bad])!r}, outside its database '
            f'window [0, {int(sizes[bad])})'
        )
    dist = np.where(t1 >= 0, top1_distance[rows], 1.0)
    geo = np.full(rows.size, np.inf)
    has = t1 >= 0
    geo[has] = np.sqrt(((positions[t1[has]] - positions[rows[has]]) ** 2).sum(axis=1))
    if nearest_m is None:
        nearest_m = nearest_eligible_m(positions, sizes)
    revisit = np.asarray(nearest_m)[rows] < threshold_m
    correct = geo < threshold_m
    num_revisits = int(revisit.sum())
    num_correct = int(correct.sum())
    r1 = num_correct / num_revisits if num_revisits else float('nan')
    f1, best_t, precision, recall, f1_curve = max_f1(dist, correct, revisit, thresholds)
    if num_revisits == 0:
        f1 = float('nan')  # nothing to recall: undefined (the Wild-Places script reports 0)
    return IntraMetrics(
        r1=r1,
        f1=f1,
        best_threshold=best_t,
        num_submaps=n,
        num_queries=int(rows.size),
        num_revisits=num_revisits,
        num_correct=num_correct,
        query_index=rows,
        top1_index=t1,
        top1_distance=dist,
        top1_geo_m=geo,
        is_revisit=revisit,
        correct=correct,
        thresholds=f1_thresholds() if thresholds is None else np.asarray(thresholds),
        precision=precision,
        recall=recall,
        f1_curve=f1_curve,
    )


def intra_recall_vs_threshold(
    positions: np.ndarray,
    stamps_s: np.ndarray,
    top1_index: np.ndarray,
    *,
    time_window_s: float,
    thresholds_m: Sequence[float] = tuple(range(1, 11)),
    reference_window: bool = False,
    nearest_m: np.ndarray | None = None,
) -> np.ndarray:
    """R@1 of fixed top-1 answers as the revisit/correctness distance grows (paper Fig. 6).

    Both the denominator (revisits) and the numerator (correct top-1) use the same distance, so
    the curve need not be monotonic. Returns (len(thresholds_m),) float64, NaN where no query is
    a revisit at that distance.
    """
    positions = planar_positions(positions)
    is_query, sizes = intra_windows(stamps_s, time_window_s, reference_window=reference_window)
    rows = np.flatnonzero(is_query)
    t1 = np.asarray(top1_index, np.int64)[rows]
    if nearest_m is None:
        nearest_m = nearest_eligible_m(positions, sizes)
    nearest = np.asarray(nearest_m)[rows]
    geo = np.full(rows.size, np.inf)
    has = t1 >= 0
    geo[has] = np.sqrt(((positions[t1[has]] - positions[rows[has]]) ** 2).sum(axis=1))
    out = []
    for threshold in thresholds_m:
        revisits = int((nearest < threshold).sum())
        out.append((geo < threshold).sum() / revisits if revisits else float('nan'))
    return np.asarray(out, np.float64)


# ---------------------------------------------------------------------------------------------
# inter-sequence


def rank_by_distance(distances: np.ndarray, k: int = INTER_TOP_K) -> tuple[np.ndarray, np.ndarray]:
    """Top-k columns of a (Q, N) distance matrix per row, ties broken by the lower index.

    Returns ``(indices (Q, min(k, N)) int64, distances (Q, min(k, N)) float64)``.
    """
    distances = np.asarray(distances, np.float64)
    k = min(k, distances.shape[1])
    order = np.argsort(distances, axis=1, kind='stable')[:, :k]
    return order.astype(np.int64), np.take_along_axis(distances, order, axis=1)


def inter_rankings_from_descriptors(
    query_descriptors: np.ndarray, database_descriptors: np.ndarray, k: int = INTER_TOP_K
) -> tuple[np.ndarray, np.ndarray]:
    """Rank a database sequence for every query by cosine distance: (Q, k) indices, distances."""
    return rank_by_distance(cosine_distances(query_descriptors, database_descriptors), k)


@dataclass(frozen=True)
class InterPairMetrics:
    """One ordered (database, query) pair. ``rank`` (Q,) int64 over all queries of the query
    sequence: 1-based rank of the first true match in the top k, 0 = none in the top k, -1 =
    not evaluated (no database submap within the threshold)."""

    r1: float
    mrr: float
    mrr_found_only: float
    num_queries: int
    num_evaluated: int
    rank: np.ndarray


def evaluate_inter_pair(
    query_positions: np.ndarray,
    database_positions: np.ndarray,
    ranked_indices: np.ndarray,
    *,
    threshold_m: float = REVISIT_THRESHOLD_M,
    top_k: int = INTER_TOP_K,
) -> InterPairMetrics:
    """Score ranked retrievals of one ordered pair under the inter-sequence protocol.

    query_positions (Q, 2|3) or poses, database_positions (N, 2|3) or poses, ranked_indices
    (Q, K) int database indices best first, -1 = padding (a method returning fewer than K, e.g.
    MapClosures). Only the first ``top_k`` columns count. True match: planar distance
    ``<= threshold_m``.
    """
    q = planar_positions(query_positions)
    db = planar_positions(database_positions)
    ranked = np.asarray(ranked_indices, np.int64)
    if ranked.ndim != 2 or ranked.shape[0] != q.shape[0]:
        raise BadDataset(f'ranked_indices must be ({q.shape[0]}, K), got shape {ranked.shape!r}')
    ranked = ranked[:, :top_k]
    if np.any(ranked >= db.shape[0]):
        raise BadDataset(f'ranked index {int(ranked.max())!r} outside database of {db.shape[0]}')
    rank = np.full(q.shape[0], -1, np.int64)
    for i in range(q.shape[0]):
        d = np.sqrt(((db - q[i]) ** 2).sum(axis=1)) if db.size else np.zeros(0)
        if not np.any(d <= threshold_m):
            continue
        candidates = ranked[i]
        valid = candidates >= 0
        hits = np.zeros(candidates.size, bool)
        hits[valid] = d[candidates[valid]] <= threshold_m
        rank[i] = int(np.argmax(hits)) + 1 if hits.any() else 0
    evaluated = rank >= 0
    num_evaluated = int(evaluated.sum())
    if num_evaluated == 0:
        nan = float('nan')
        return InterPairMetrics(nan, nan, nan, q.shape[0], 0, rank)
    ranks = rank[evaluated]
    reciprocal = np.where(ranks > 0, 1.0 / np.maximum(ranks, 1), 0.0)
    found = ranks > 0
    return InterPairMetrics(
        r1=float((ranks == 1).mean()),
        mrr=float(reciprocal.mean()),
        mrr_found_only=float(reciprocal[found].mean()) if found.any() else float('nan'),
        num_queries=q.shape[0],
        num_evaluated=num_evaluated,
        rank=rank,
    )


def operating_point(
    rows: Sequence[IntraMetrics], thresholds: np.ndarray | None = None
) -> dict[str, float | int | None]:
    """The max-F1 operating point of several sequences pooled: one distance threshold for all
    of them (a deployed detector has one), with its F1, precision and recall over every query.

    This is where the default ``policy.distance_threshold`` of a checkpoint comes from. Returns
    ``{'threshold', 'f1', 'precision', 'recall', 'queries'}``; threshold None when no threshold
    gives a true positive.
    """
    queries = int(sum(m.top1_distance.size for m in rows))
    point = {'threshold': None, 'f1': None, 'precision': None, 'recall': None, 'queries': queries}
    if not rows:
        return point
    f1, best, precision, recall, curve = max_f1(
        np.concatenate([m.top1_distance for m in rows]),  # clipped, 1.0 without a candidate
        np.concatenate([m.correct for m in rows]),
        np.concatenate([m.is_revisit for m in rows]),
        thresholds,
    )
    if not np.isfinite(best):
        return {**point, 'f1': 0.0}
    index = int(np.argmax(curve))  # the index max_f1 chose
    return {
        **point,
        'threshold': best,
        'f1': f1,
        'precision': float(precision[index]),
        'recall': float(recall[index]),
    }


def average_pairs(pairs: Sequence[InterPairMetrics]) -> dict[str, float | int | None]:
    """Mean R@1 and MRR over the ordered pairs of one environment (pairs without any evaluated
    query are left out of the mean; None if no pair has one)."""
    usable = [p for p in pairs if p.num_evaluated > 0]
    if not usable:
        return {'r1': None, 'mrr': None, 'num_pairs': 0, 'num_evaluated': 0}
    return {
        'r1': float(np.mean([p.r1 for p in usable])),
        'mrr': float(np.mean([p.mrr for p in usable])),
        'num_pairs': len(usable),
        'num_evaluated': int(sum(p.num_evaluated for p in usable)),
    }


__all__ = [
    'INTER_TOP_K',
    'InterPairMetrics',
    'IntraMetrics',
    'NUM_F1_THRESHOLDS',
    'REVISIT_THRESHOLD_M',
    'average_pairs',
    'cosine_distances',
    'database_sizes',
    'evaluate_inter_pair',
    'evaluate_intra',
    'f1_thresholds',
    'inter_rankings_from_descriptors',
    'intra_recall_vs_threshold',
    'operating_point',
    'intra_top1_from_descriptors',
    'intra_windows',
    'max_f1',
    'nearest_eligible_m',
    'planar_positions',
    'rank_by_distance',
]
