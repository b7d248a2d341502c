"""Metric-learning losses on L2-normalised descriptors.

- The paper's triplet loss (Sec. 3.5): ``L = max(d(G_q, G_p) - d(G_q, G_n) + m, 0)`` with
  ``d(a, b) = 1 - a . b``, averaged over the ``k`` negatives of every triplet and the batch.
- Losses over every pair of a batch of P places x K views (``training.loss``): the
  multi-similarity loss and a supervised InfoNCE with a temperature. A batch of P x K
  images holds ``P K (K - 1)`` positive and about ``P (P - 1) K^2`` negative pairs, where a
  triplet batch of the same size holds ``B (1 + k)``.
- A global-threshold loss beside them: one learnt similarity that every positive pair
  clears and every anchor's hardest negative does not (what max F1 rewards).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Pair label of two places of one environment near enough to share most of their submaps
#: (``TrainingConfig.neighbour_distance``): only :func:`neighbour_ranking_loss` reads it.
NEIGHBOUR = -2


def cosine_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``1 - a . b`` along the last axis for L2-normalised ``a``, ``b`` (..., D) -> (...)."""
    return 1.0 - (a * b).sum(dim=-1)


def triplet_loss(
    descriptors: torch.Tensor, margin: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """descriptors (B, 2 + k, D): query, positive, k negatives per row (L2-normalised).

    Returns the scalar loss and statistics: mean positive and negative distances and the
    fraction of (query, negative) pairs that still violate the margin.
    """
    if descriptors.ndim != 3 or descriptors.shape[1] < 3:
        raise ValueError(f'descriptors must be (B, 2 + k, D), got {tuple(descriptors.shape)}')
    query = descriptors[:, :1]
    d_pos = cosine_distance(query[:, 0], descriptors[:, 1])  # (B,)
    d_neg = cosine_distance(query, descriptors[:, 2:])  # (B, k)
    hinge = torch.relu(d_pos[:, None] - d_neg + margin)
    loss = hinge.mean()
    stats = {
        'd_pos': float(d_pos.mean().detach()),
        'd_neg': float(d_neg.mean().detach()),
        'active': float((hinge > 0).float().mean().detach()),
    }
    return loss, stats


# ---------------------------------------------------------------------------------------------
# losses over every pair of a P places x K views batch


def pair_labels_valid(labels: torch.Tensor) -> None:
    if labels.ndim != 2 or labels.shape[0] != labels.shape[1]:
        raise ValueError(f'labels must be (M, M), got {tuple(labels.shape)}')


def multi_similarity_loss(
    descriptors: torch.Tensor,
    labels: torch.Tensor,
    *,
    alpha: float = 2.0,
    beta: float = 50.0,
    base: float = 0.5,
    mining_margin: float = 0.1,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Multi-similarity loss (Wang et al., CVPR 2019) over all pairs of a batch.

    descriptors (M, D) L2-normalised; labels (M, M) int: 1 positive pair, -1 negative pair,
    0 neither (a neighbour that is not a positive, or the diagonal). Every anchor weighs its
    informative pairs by their similarity, so one forward pass teaches from M^2 pairs
    instead of the B x k of a triplet batch. Pairs are mined as in the paper: negatives
    more similar than the anchor's hardest positive minus ``mining_margin``, positives less
    similar than its hardest negative plus ``mining_margin``.
    """
    pair_labels_valid(labels)
    similarity = descriptors @ descriptors.T
    positive = labels > 0
    negative = labels < 0
    detached = similarity.detach()
    inf = torch.tensor(float('inf'), device=similarity.device)
    hardest_positive = torch.where(positive, detached, inf).amin(dim=1, keepdim=True)
    hardest_negative = torch.where(negative, detached, -inf).amax(dim=1, keepdim=True)
    keep_negative = negative & (detached + mining_margin > hardest_positive)
    keep_positive = positive & (detached - mining_margin < hardest_negative)
    anchors = positive.any(dim=1) & negative.any(dim=1)
    zero = torch.zeros_like(similarity)
    pos_term = (
        torch.log1p(
            torch.where(keep_positive, torch.exp(-alpha * (similarity - base)), zero).sum(dim=1)
        )
        / alpha
    )
    neg_term = (
        torch.log1p(
            torch.where(keep_negative, torch.exp(beta * (similarity - base)), zero).sum(dim=1)
        )
        / beta
    )
    per_anchor = (pos_term + neg_term)[anchors]
    loss = per_anchor.mean() if per_anchor.numel() else similarity.sum() * 0.0
    return loss, _pair_stats(similarity, positive, negative, keep_positive | keep_negative)


def info_nce_loss(
    descriptors: torch.Tensor, labels: torch.Tensor, *, temperature: float = 0.07
) -> tuple[torch.Tensor, dict[str, float]]:
    """Supervised contrastive (InfoNCE) loss with a temperature over all pairs of a batch.

    For each anchor and each of its positives: ``-log(exp(s_p / t) / (exp(s_p / t) +
    sum_n exp(s_n / t)))`` over the anchor's negatives; pairs labelled 0 take no part. The
    temperature sets how hard the negatives are weighed (small t: the hardest dominate).
    """
    pair_labels_valid(labels)
    similarity = descriptors @ descriptors.T
    positive = labels > 0
    negative = labels < 0
    logits = similarity / temperature
    neg_inf = torch.tensor(float('-inf'), device=similarity.device)
    negative_lse = torch.logsumexp(torch.where(negative, logits, neg_inf), dim=1, keepdim=True)
    # log(exp(l_p) + exp(lse_n)) - l_p for every positive pair
    per_pair = torch.logaddexp(logits, negative_lse) - logits
    usable = positive & negative.any(dim=1, keepdim=True)
    loss = per_pair[usable].mean() if usable.any() else similarity.sum() * 0.0
    return loss, _pair_stats(similarity, positive, negative, usable)


def supervised_contrastive_loss(
    descriptors: torch.Tensor, labels: torch.Tensor, temperature: float
) -> torch.Tensor:
    """Supervised contrastive loss (Khosla et al., NeurIPS 2020) over all pairs of a batch:
    each anchor's positives against all its positives and negatives together,
    ``-mean_p log(exp(s_p / t) / sum_{p' or n} exp(s / t))`` (labels as
    :func:`multi_similarity_loss`'s). Unlike in :func:`info_nce_loss`, an anchor's positives
    sit in each other's denominators too (the loss the spectrum head is fitted with)."""
    pair_labels_valid(labels)
    logits = descriptors @ descriptors.T / temperature
    taking = labels != 0
    log_share = logits - torch.logsumexp(logits.masked_fill(~taking, -1e9), dim=1, keepdim=True)
    positive = labels > 0
    anchors = positive.any(dim=1) & (labels < 0).any(dim=1)
    if not anchors.any():
        return logits.sum() * 0.0
    per_anchor = (log_share * positive).sum(dim=1)[anchors] / positive.sum(dim=1)[anchors]
    return -per_anchor.mean()


def threshold_loss(
    descriptors: torch.Tensor, labels: torch.Tensor, threshold: torch.Tensor, temperature: float
) -> torch.Tensor:
    """One similarity ``threshold`` for every anchor: each positive pair above it and each
    anchor's most similar negative below it, ``softplus((t - s_p) / T)`` and ``softplus((s_n^max
    - t) / T)`` averaged apart. Max F1 sweeps one distance threshold over every query's top-1
    match; a contrastive loss only ranks each anchor's own pairs, so a place whose top match
    is false may still sit nearer than another's true one (labels as
    :func:`multi_similarity_loss`'s; ``threshold`` a learnt scalar)."""
    pair_labels_valid(labels)
    similarity = descriptors @ descriptors.T
    positive = labels > 0
    negative = labels < 0
    anchors = negative.any(dim=1)
    if not positive.any() or not anchors.any():
        return similarity.sum() * 0.0
    hardest = similarity.masked_fill(~negative, -2.0).amax(dim=1)[anchors]
    above = F.softplus((threshold - similarity[positive]) / temperature).mean()
    below = F.softplus((hardest - threshold) / temperature).mean()
    return above + below


def neighbour_ranking_loss(
    descriptors: torch.Tensor, labels: torch.Tensor, *, margin: float = 0.05
) -> tuple[torch.Tensor, float]:
    """Each anchor's positives nearer than its neighbours (labels ``NEIGHBOUR``) by
    ``margin`` in cosine: the mean of ``max(0, s_an - s_ap + margin)`` over every (anchor,
    positive, neighbour) triple of the batch, and the fraction of them still violated.
    Zero where the batch holds no such triple."""
    pair_labels_valid(labels)
    similarity = descriptors @ descriptors.T
    positive = labels > 0
    neighbour = labels == NEIGHBOUR
    triples = positive[:, :, None] & neighbour[:, None, :]
    if not triples.any():
        return similarity.sum() * 0.0, 0.0
    hinge = torch.relu(similarity[:, None, :] - similarity[:, :, None] + margin)
    violated = float(((hinge.detach() > 0) & triples).sum()) / float(triples.sum())
    return hinge[triples].mean(), violated


def without_neighbours(labels: torch.Tensor) -> torch.Tensor:
    """The labels the pair losses read: neighbours count as neither (0)."""
    return torch.where(labels == NEIGHBOUR, torch.zeros_like(labels), labels)


def turn_consistency_loss(descriptors: torch.Tensor) -> torch.Tensor:
    """descriptors (P, V, D) L2-normalised, the last view of each place its first turned by
    another yaw: the mean of ``1 - cos`` between the two."""
    if descriptors.ndim != 3 or descriptors.shape[1] < 2:
        raise ValueError(f'descriptors must be (P, V >= 2, D), got {tuple(descriptors.shape)}')
    return cosine_distance(descriptors[:, 0], descriptors[:, -1]).mean()


def _pair_stats(
    similarity: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, active: torch.Tensor
) -> dict[str, float]:
    """Mean positive / negative cosine distances and the fraction of pairs still learning."""
    distance = 1.0 - similarity.detach()
    labelled = positive | negative
    return {
        'd_pos': float(distance[positive].mean()) if positive.any() else float('nan'),
        'd_neg': float(distance[negative].mean()) if negative.any() else float('nan'),
        'active': float(active[labelled].float().mean()) if labelled.any() else 0.0,
    }
