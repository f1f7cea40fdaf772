"""Equi-GSPR: SE(3)-equivariant graph network for sparse point cloud registration.

    source, target (B, N, 3)            canonical frame, descending ray length, N fixed
      -> graph (kNN or ball query, k)    per cloud, on the input points
      -> descriptor (eq. 1)              h (B, N, 32), invariant
      -> 4 x EquivariantGraphLayer       h invariant, x equivariant (eqs. 2-6)
      -> H = [h, mean_k x_k]             (B, N, 35)
      -> LRFT (eq. 7)                    (B, N', 35)
      -> similarity, check, L_reg        S_hat (B, N', N')
      -> PoseDecoder                     quaternion (B, 4), translation (B, 3)

The encoder is shared (siamese): source and target run as one batch of 2B clouds.

Decision: geometry inside the encoder is in units of ``config.length_scale`` (points
are divided once on entry; the graph is built in metres with the radius in metres),
and the coordinate channels of H are in units of ``config.coord_scale``. Reason: one
set of weights sees O(1) numbers indoors and outdoors, see NetworkConfig.

Decision: mean neighbour coordinates (the paper's x_hat_i) average the valid neighbours
of the *updated* coordinates; a node with no valid neighbour (ball query) uses its own.
Reason: the paper defines x_hat_i from the edge embeddings of the last layer; the
fallback keeps it defined without NaN.

Invariance: node features (``source_features``, ``target_features``) are invariant to a
rigid motion of each input separately and equivariant to permutations. The LRFT mixes
points in their input order and its coordinate channels are rotation-equivariant, so
the pose regressor is neither invariant nor exactly equivariant; that is the paper's
design (the pose is learned, not solved).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from .config import NetworkConfig
from .decoder import PoseDecoder
from .descriptor import PointDescriptor, PointNetDescriptor, SuppliedDescriptor
from .egnn_layer import EquivariantGraphLayer
from .graph import GraphBuilder, gather_slots_cf, slot_centre_cf, slot_graph, slot_mean_cf
from .lrft import LowRankFeatureTransform
from .procrustes_head import ProcrustesHead
from .similarity import SimilarityMatcher

__all__ = [
    "NetworkOutput",
    "EncoderOutput",
    "EquiGSPREncoder",
    "EquiGSPR",
    "OnnxWrapper",
    "OnnxEncoderWrapper",
    "OnnxHeadWrapper",
    "count_parameters",
]


class EncoderOutput(NamedTuple):
    features: Tensor  # (B, N, C) invariant node features after the graph layers
    coords: Tensor  # (B, N, 3) updated coordinates, metres (equivariant)
    H: Tensor  # (B, N, C + 3) LRFT input: [features, mean neighbour coords / coord_scale]


class NetworkOutput(NamedTuple):
    quaternion: Tensor  # (B, 4) unit, (w, x, y, z), w >= 0, source -> target, canonical frame
    translation: Tensor  # (B, 3) metres, canonical frame
    source_features: Tensor  # (B, N, C) invariant per-point features of the source
    target_features: Tensor  # (B, N, C) invariant per-point features of the target
    s_hat: Tensor  # (B, N', N') row-softmax similarity (before the check)
    row_mask: Tensor  # (B, N') bool, rows that passed the determinant check
    l_reg: Tensor  # (B,) rank regulariser


class EquiGSPREncoder(nn.Module):
    """Graph -> descriptor -> equivariant layers -> H, for one batch of clouds.

    Shapes: forward(points (B, N, 3) metres, descriptors (B, N, D) | None) -> EncoderOutput.
    """

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        # slots in any order: every block only reduces over (valid) slots
        self.graph = GraphBuilder(config.graph, config.k, config.radius, ordered=False)
        self.descriptor: PointDescriptor
        if config.descriptor == "pointnet":
            self.descriptor = PointNetDescriptor(
                config.feature_dim, config.feature_dim, config.descriptor_layers, config.frame_eps
            )
        else:
            self.descriptor = SuppliedDescriptor(
                config.supplied_dim, config.feature_dim, max(config.feature_dim, config.supplied_dim)
            )
        self.layers = nn.ModuleList(
            EquivariantGraphLayer(
                config.feature_dim, config.edge_hidden, config.node_hidden, config.max_coord_step, config.frame_eps
            )
            for _ in range(config.layers)
        )

    def forward(self, points: Tensor, descriptors: Tensor | None = None) -> EncoderOutput:
        cfg = self.config
        idx, mask = self.graph(points)  # (B, N, k), radius in metres
        valid = None if cfg.graph == "knn" else mask  # kNN: every slot valid, skip masking
        graph = slot_graph(idx, valid, points.dtype, k=cfg.k)  # slot-major form, shared by every block
        p = points / cfg.length_scale  # (B, N, 3), local units
        # neighbour positions and centres of p (component tuples): used by the descriptor and by layer 0
        cols = p.reshape(-1, 3).t()  # (3, M)
        p_nb = gather_slots_cf(cols, graph)  # 3 x (k, M)
        geometry = (p_nb, slot_centre_cf(tuple(cols.unbind(0)), p_nb, graph))
        h = self.descriptor(p, idx, valid, descriptors, graph=graph, geometry=geometry)  # (B, N, C)
        x = p
        for i, layer in enumerate(self.layers):
            h, x = layer(h, x, idx, valid, graph=graph, geometry=geometry if i == 0 else None)
        x_mean = torch.stack(slot_mean_cf(gather_slots_cf(x.reshape(-1, 3).t(), graph), graph), dim=-1).reshape(x.shape)
        if valid is not None:
            x_mean = torch.where((graph.count > 0).reshape(x.shape[:-1]).unsqueeze(-1), x_mean, x)
        H = torch.cat([h, x_mean * (cfg.length_scale / cfg.coord_scale)], dim=-1)  # (B, N, C + 3)
        return EncoderOutput(h, x * cfg.length_scale, H)


class EquiGSPR(nn.Module):
    """The full network (see module docstring).

    Args:
        config: NetworkConfig (defaults: the paper's 1024 / 16 / 32 / 4 / 35 / 128).

    Shapes:
        forward(source (B, N, 3), target (B, N, 3), source_descriptors (B, N, D) | None,
        target_descriptors (B, N, D) | None) -> NetworkOutput; N = config.n_points.
        Descriptors are needed iff config.descriptor == "supplied".
    """

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or NetworkConfig()
        self.encoder = EquiGSPREncoder(config)
        self.lrft = LowRankFeatureTransform(config.n_points, config.rank, config.n_prime)
        self.matcher = SimilarityMatcher(config.temperature, config.rank, config.det_threshold, config.min_rank)
        self.decoder = PoseDecoder(config.lrft_width, config.decoder_hidden, config.coord_scale)
        self.procrustes = ProcrustesHead(
            config.head_candidates, config.head_seeds, config.head_inlier_factor, config.head_min_spacing
        )

    def forward(
        self,
        source: Tensor,
        target: Tensor,
        source_descriptors: Tensor | None = None,
        target_descriptors: Tensor | None = None,
        detach_head: bool = False,
    ) -> NetworkOutput:
        """``detach_head``: the LRFT, similarity and decoder see the encoder's output
        without a gradient path back into it (training: the pose regression then cannot
        steer the per-point features)."""
        n = self.config.n_points
        if source.shape[1:] != (n, 3) or target.shape[1:] != (n, 3):
            raise ValueError(f"expected (B, {n}, 3) clouds, got {tuple(source.shape)} and {tuple(target.shape)}")
        if source.shape[0] != target.shape[0]:
            raise ValueError("source and target batch sizes differ")
        bsz = source.shape[0]
        desc = None
        if self.config.descriptor == "supplied":
            if source_descriptors is None or target_descriptors is None:
                raise ValueError("config.descriptor='supplied' needs source_descriptors and target_descriptors")
            desc = torch.cat([source_descriptors, target_descriptors], dim=0)
        enc = self.encoder(torch.cat([source, target], dim=0), desc)  # siamese: one batch of 2B
        hh = self.lrft(enc.H.detach() if detach_head else enc.H)  # (2B, N', C + 3)
        hs, ht = hh[:bsz], hh[bsz:]
        sim = self.matcher(hs, ht)
        quaternion, translation = self.decoder(sim.s_checked, hs, ht)
        return NetworkOutput(
            quaternion=quaternion,
            translation=translation,
            source_features=enc.features[:bsz],
            target_features=enc.features[bsz:],
            s_hat=sim.s_hat,
            row_mask=sim.row_mask,
            l_reg=sim.l_reg,
        )


class OnnxWrapper(nn.Module):
    """Export view of :class:`EquiGSPR`: forward(source_points, target_points) ->
    (quaternion (B, 4), translation (B, 3), source_features (B, N, C), target_features (B, N, C)),
    the ONNX contract's outputs (DESIGN.md). Descriptors are passed for a model with
    supplied descriptors. The pose is the head named by ``config.pose_head``: the
    paper's decoder or the Procrustes head on the features and input points."""

    output_names = ("quaternion", "translation", "source_features", "target_features")

    def __init__(self, model: EquiGSPR) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        source_points: Tensor,
        target_points: Tensor,
        source_descriptors: Tensor | None = None,
        target_descriptors: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        out = self.model(source_points, target_points, source_descriptors, target_descriptors)
        if self.model.config.pose_head == "procrustes":
            q, t = self.model.procrustes(source_points, target_points, out.source_features, out.target_features)
            return q, t, out.source_features, out.target_features
        return out.quaternion, out.translation, out.source_features, out.target_features


class OnnxEncoderWrapper(nn.Module):
    """Export view of the encoder of one cloud: forward(points (B, N, 3)[, descriptors
    (B, N, D)]) -> (features (B, N, C), H (B, N, C + 3)), the per-cloud half of
    :class:`OnnxWrapper` (descriptors for a model with supplied descriptors).

    With :class:`OnnxHeadWrapper` it splits the exported network in two, so that the
    source and target encoders (most of the work) can run as two concurrent
    onnxruntime calls on two cores. onnxruntime's own ORT_PARALLEL mode does not do
    this on CPU: every node of two independent branches ran on one thread. Encoding
    each cloud separately is the same function as the siamese batch of
    :class:`EquiGSPR` (every encoder op is per cloud).
    """

    output_names = ("features", "H")

    def __init__(self, model: EquiGSPR) -> None:
        super().__init__()
        self.model = model

    def forward(self, points: Tensor, descriptors: Tensor | None = None) -> tuple[Tensor, Tensor]:
        enc = self.model.encoder(points, descriptors)
        return enc.features, enc.H


class OnnxHeadWrapper(nn.Module):
    """Export view of the rest of the network, by ``config.pose_head``:

    - regression: forward(source_H (B, N, C + 3), target_H (B, N, C + 3)) ->
      (quaternion (B, 4), translation (B, 3)): LRFT of each cloud, similarity,
      determinant check and pose decoder;
    - procrustes: forward(source_points, target_points (B, N, 3), source_features,
      target_features (B, N, C)) -> (quaternion, translation): the Procrustes head.
    """

    output_names = ("quaternion", "translation")

    def __init__(self, model: EquiGSPR) -> None:
        super().__init__()
        self.model = model

    @property
    def input_names(self) -> tuple[str, ...]:
        if self.model.config.pose_head == "procrustes":
            return ("source_points", "target_points", "source_features", "target_features")
        return ("source_H", "target_H")

    def forward(self, *inputs: Tensor) -> tuple[Tensor, Tensor]:
        m = self.model
        if m.config.pose_head == "procrustes":
            return m.procrustes(*inputs)
        source_H, target_H = inputs
        hs, ht = m.lrft(source_H), m.lrft(target_H)  # (B, N', C + 3) each
        sim = m.matcher(hs, ht)
        return m.decoder(sim.s_checked, hs, ht)


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of a module."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
