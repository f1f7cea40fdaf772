"""Training loss (paper eq. 10-11): L_total = L_rot + L_trans + beta L_reg.

    L_rot   = geodesic angle between predicted and ground-truth rotation (radians)
    L_trans = |t_pred - t_gt|^2 (squared metres)
    L_reg   = rank regulariser of the similarity matrix (model.network.similarity)

each averaged over the batch, beta = 0.05.

Decision: L_rot is computed as 2 atan2(|v|, |w|) of the relative quaternion
conj(q_gt) * q_pred, with |v| = sqrt(|v|^2 + eps), instead of the paper's
arccos((trace(R^T R*) - 1) / 2). Reason: the same angle, but arccos has an infinite
derivative at 0 and 180 degrees (and NaN once rounding pushes its argument past +-1);
the atan2 form has finite gradients at exactly 0 and 180 degrees and is accurate near 0.
"""

from __future__ import annotations

from torch import Tensor

from .rotations import matrix_to_quaternion, quaternion_geodesic

__all__ = ["registration_loss", "rotation_loss", "translation_loss"]


def _as_quaternion(rot: Tensor) -> Tensor:
    """(B, 4) quaternion or (B, 3, 3) rotation matrix -> (B, 4) quaternion."""
    if rot.dim() >= 2 and rot.shape[-2:] == (3, 3):
        return matrix_to_quaternion(rot)
    if rot.shape[-1] == 4:
        return rot
    raise ValueError(f"expected quaternions (B, 4) or rotation matrices (B, 3, 3), got {tuple(rot.shape)}")


def rotation_loss(pred_q: Tensor, gt_rot: Tensor) -> Tensor:
    """Geodesic angle in radians, per batch element: (B, 4), (B, 4) | (B, 3, 3) -> (B,)."""
    return quaternion_geodesic(pred_q, _as_quaternion(gt_rot).to(pred_q.dtype))


def translation_loss(pred_t: Tensor, gt_t: Tensor) -> Tensor:
    """Squared translation error per batch element: (B, 3), (B, 3) -> (B,)."""
    d = pred_t - gt_t.to(pred_t.dtype)
    return (d * d).sum(-1)


def registration_loss(
    pred_q: Tensor,
    pred_t: Tensor,
    gt_rot: Tensor,
    gt_t: Tensor,
    l_reg: Tensor | None = None,
    beta: float = 0.05,
) -> dict[str, Tensor]:
    """L_total = mean L_rot + mean L_trans + beta mean L_reg.

    Args:
        pred_q: predicted unit quaternions (B, 4), (w, x, y, z).
        pred_t: predicted translations (B, 3), metres.
        gt_rot: ground-truth quaternions (B, 4) or rotation matrices (B, 3, 3).
        gt_t: ground-truth translations (B, 3).
        l_reg: rank regulariser per pair (B,) or a scalar; None counts as 0.
        beta: weight of the regulariser (0.05 in the paper).

    Returns:
        dict with scalar tensors ``total``, ``rot`` (radians), ``trans`` (m^2), ``reg``.
    """
    rot = rotation_loss(pred_q, gt_rot).mean()
    trans = translation_loss(pred_t, gt_t).mean()
    reg = pred_q.new_zeros(()) if l_reg is None else l_reg.mean()
    return {"total": rot + trans + beta * reg, "rot": rot, "trans": trans, "reg": reg}
