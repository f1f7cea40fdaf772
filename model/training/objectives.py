"""Training objectives beyond the paper's pose loss (which lives in model.network.losses).

``feature_matching_loss``: InfoNCE on the per-point invariant features. For every source
point with a ground-truth partner j* in the target (label >= 0), the cosine similarities
to all target points, divided by a temperature, are a softmax classifier whose right
answer is j*. The paper avoids correspondence supervision; this term is optional
(``feature_weight = 0`` trains the paper's loss alone) and both are measured.

``radius_matching_loss``: the same classifier with every target point within a positive
radius counted as right (multi-positive InfoNCE) and a safe band of ignored near misses,
for independently sampled clouds whose exact partner is rarely sampled.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["feature_matching_loss", "radius_matching_loss"]


def feature_matching_loss(
    source_features: torch.Tensor,  # (B, N, C)
    target_features: torch.Tensor,  # (B, N, C)
    labels: torch.Tensor,  # (B, N) long, partner index or -1
    temperature: float = 0.07,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, top-1 matching accuracy) over the labelled source points; 0 when none are."""
    fs = F.normalize(source_features, dim=-1)
    ft = F.normalize(target_features, dim=-1)
    logits = torch.einsum("bnc,bmc->bnm", fs, ft) / temperature  # (B, N, N)
    valid = labels >= 0
    if not bool(valid.any()):
        zero = source_features.sum() * 0.0
        return zero, zero.detach()
    lg = logits[valid]  # (V, N)
    lb = labels[valid]
    loss_st = F.cross_entropy(lg, lb)
    # the symmetric direction: target point j* should pick its source point
    logits_t = logits.transpose(1, 2)  # (B, N_t, N_s)
    b_idx, s_idx = valid.nonzero(as_tuple=True)
    lt = logits_t[b_idx, labels[valid]]  # (V, N_s)
    loss_ts = F.cross_entropy(lt, s_idx)
    acc = (lg.argmax(dim=1) == lb).float().mean()
    return 0.5 * (loss_st + loss_ts), acc.detach()


def radius_matching_loss(
    source_features: torch.Tensor,  # (B, N, C)
    target_features: torch.Tensor,  # (B, N, C)
    source_points: torch.Tensor,  # (B, N, 3) canonical
    target_points: torch.Tensor,  # (B, N, 3) canonical
    T: torch.Tensor,  # (B, 4, 4) T_target_source
    radius: torch.Tensor,  # (B,) positive radius (m)
    temperature: float = 0.1,
    safe_factor: float = 2.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, top-1 accuracy): multi-positive InfoNCE with a positive radius.

    Every target point within ``radius`` of a source point under the ground truth is a
    positive of it, every one beyond ``safe_factor * radius`` a negative, and the band
    between them is ignored (the two clouds are sampled independently, so a point's
    nearest partner is only one of several equally right answers, and near misses are no
    negatives). Per source row with at least one positive::

        loss_i = logsumexp_{j in P_i u N_i} s_ij / t  -  logsumexp_{j in P_i} s_ij / t

    with s the cosine similarity, and the same over target rows; the loss is the mean of
    the two directions. Accuracy: share of source rows whose best target is a positive.
    """
    fs = F.normalize(source_features, dim=-1)
    ft = F.normalize(target_features, dim=-1)
    logits = torch.einsum("bnc,bmc->bnm", fs, ft) / temperature  # (B, N, M)
    with torch.no_grad():
        moved = torch.einsum("bij,bnj->bni", T[:, :3, :3], source_points) + T[:, None, :3, 3]
        d = torch.cdist(moved, target_points)  # (B, N, M)
        r = radius.to(d.dtype)[:, None, None]
        pos = d < r
        use = pos | (d >= safe_factor * r)
    neg_inf = torch.finfo(logits.dtype).min
    total = 0.0
    n_dirs = 0
    for lg, p, u in ((logits, pos, use), (logits.transpose(1, 2), pos.transpose(1, 2), use.transpose(1, 2))):
        rows = p.any(dim=-1)  # (B, N)
        if not bool(rows.any()):
            continue
        all_ = torch.logsumexp(lg.masked_fill(~u, neg_inf), dim=-1)
        posl = torch.logsumexp(lg.masked_fill(~p, neg_inf), dim=-1)
        total = total + (all_ - posl)[rows].mean()
        n_dirs += 1
    if n_dirs == 0:
        zero = source_features.sum() * 0.0
        return zero, zero.detach()
    rows = pos.any(dim=-1)
    best = logits.argmax(dim=-1, keepdim=True)
    acc = torch.gather(pos, -1, best).squeeze(-1)[rows].float().mean() if bool(rows.any()) else logits.new_zeros(())
    return total / n_dirs, acc.detach()
