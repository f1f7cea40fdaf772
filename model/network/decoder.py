"""Pose decoder (paper, section Similarity Calculation and Fig. 1).

    F  = [ S_hat^T H_hat_src ,  S_hat H_hat_tar ]          (B, N', 2C), C = 35
    g  = [ max_rows MLP(F) , mean_rows MLP(F) ]            (B, 2 hidden)
    (t, q) = FC(g);   t *= coord_scale;   q = q / |q|, sign flipped so that w >= 0

MLP is shared over rows (Linear -> SiLU -> Linear -> SiLU), FC is Linear -> SiLU ->
Linear(7). H_hat are the LRFT outputs (not the unit rows used for S): their coordinate
channels carry the pose. S_hat is the checked matrix (failed rows zeroed).

Decision: the last FC layer starts with small weights (Xavier, gain 0.01) and bias
(t, q) = (0, 0, 0, 1, 0, 0, 0). Reason: an untrained network predicts (nearly) the
identity pose with a well-defined normalisation instead of a random quaternion of
near-zero norm; the weights are small but not zero, so gradients reach the encoder from
the first step.
Decision: the translation is regressed in units of coord_scale. Reason: outputs of
order one for indoor (metres) and outdoor (tens of metres) scenes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .rotations import canonical_quaternion

__all__ = ["PoseDecoder"]


class PoseDecoder(nn.Module):
    """[S^T Hs, S Ht] -> shared MLP -> max + mean pooling -> FC -> (quaternion, translation).

    Args:
        in_dim: C, width of each H_hat (feature_dim + 3).
        hidden: width of the shared MLP and the FC layer.
        coord_scale: metres per unit of the regressed translation.

    Shapes: forward(s_hat (B, N', N'), hs (B, N', C), ht (B, N', C)) ->
        quaternion (B, 4) unit, (w, x, y, z), w >= 0; translation (B, 3).
    """

    def __init__(self, in_dim: int = 35, hidden: int = 128, coord_scale: float = 1.0) -> None:
        super().__init__()
        self.coord_scale = coord_scale
        self.mlp = nn.Sequential(nn.Linear(2 * in_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU())
        self.fc = nn.Linear(2 * hidden, hidden)
        self.out = nn.Linear(hidden, 7)
        nn.init.xavier_uniform_(self.out.weight, gain=1e-2)
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))

    def forward(self, s_hat: Tensor, hs: Tensor, ht: Tensor) -> tuple[Tensor, Tensor]:
        src_to_tar = torch.matmul(s_hat.transpose(-1, -2), hs)  # (B, N', C)
        tar_to_src = torch.matmul(s_hat, ht)  # (B, N', C)
        f = self.mlp(torch.cat([src_to_tar, tar_to_src], dim=-1))  # (B, N', hidden)
        g = torch.cat([f.amax(dim=1), f.mean(dim=1)], dim=-1)  # (B, 2 hidden)
        out = self.out(F.silu(self.fc(g)))  # (B, 7)
        translation = self.coord_scale * out[:, :3]
        quaternion = canonical_quaternion(out[:, 3:])
        return quaternion, translation
