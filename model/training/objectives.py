"""Training objectives beyond the paper's pose loss (which lives in model.network.losses).

``feature_matching_loss``: InfoNCE on the per-point invariant features. For every source
point with a ground-truth partner j* in the target (label >= 0), the cosine similarities
to all target points, divided by a temperature, are a softmax classifier whose right
answer is j*. The paper avoids correspondence supervision; this term is optional
(``feature_weight = 0`` trains the paper's loss alone) and both are measured.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["feature_matching_loss"]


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
