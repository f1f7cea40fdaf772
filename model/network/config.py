"""Configuration of the Equi-GSPR network (one pydantic model, validated, frozen).

Defaults are the paper's (Experiments, Implementation Details): N = 1024 points, k = 16
neighbours, 32-d descriptors, 4 equivariant graph layers, LRFT 1024 / 35 / 128, 7x7 and
5x5 determinant windows and the supplement's minimum rank 16. Fields the paper does not
fix (temperature, determinant threshold, length scales, hidden widths) are documented
where they are defined. ``NetworkConfig.for_profile("indoor" | "outdoor")`` gives the
per-profile settings (graph kind, radius and scales) of ``model.geometry.profiles``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["NetworkConfig"]

# Coordinate scale (metres) of the LRFT coordinate channels and of the regressed
# translation, per profile: indoor fragments span a few metres, outdoor sweeps tens.
_COORD_SCALE = {"indoor": 1.0, "outdoor": 10.0}


class NetworkConfig(BaseModel):
    """Hyper-parameters of :class:`model.network.EquiGSPR`.

    Scale. The network sees metres. All local geometry (descriptor invariants, edge
    invariants, frame guards, coordinate updates) is computed in units of
    ``length_scale`` so that the learned functions see numbers of order one both indoors
    (5 cm voxels, 0.3 m ball) and outdoors (30 cm voxels, neighbours a metre or more
    apart). The coordinate channels handed to the LRFT and the regressed translation are
    in units of ``coord_scale``. ``for_profile`` sets both from the profile's radius.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- input and graph -------------------------------------------------------------
    n_points: int = Field(1024, ge=8, description="N, points per cloud (fixed: LRFT's A is N x r)")
    k: int = Field(16, ge=1, description="neighbours per node (fixed, also for ball query)")
    graph: Literal["knn", "ball"] = Field("knn", description="kNN graph or ball query padded to k")
    radius: float = Field(0.3, gt=0, description="ball-query radius in metres")
    length_scale: float = Field(
        0.1,
        gt=0,
        description="metres per unit of local geometry (descriptor, edge invariants, "
        "frame guards, coordinate steps); about radius / 3",
    )
    coord_scale: float = Field(
        1.0, gt=0, description="metres per unit of the LRFT coordinate channels and the translation"
    )

    # --- descriptor (eq. 1) ----------------------------------------------------------
    descriptor: Literal["pointnet", "supplied"] = Field(
        "pointnet", description="learned PointNet++-style descriptor or a supplied one (e.g. FPFH)"
    )
    supplied_dim: int = Field(33, ge=1, description="width of supplied descriptors (FPFH: 33)")
    descriptor_layers: int = Field(2, ge=1, description="l_1, layers of eq. 1")
    feature_dim: int = Field(32, ge=1, description="node feature width (descriptor and graph layers)")

    # --- equivariant graph layers (eqs. 2-6) ---------------------------------------
    layers: int = Field(4, ge=0, description="l_2, equivariant graph layers")
    edge_hidden: int = Field(32, ge=1, description="hidden width of the message MLP phi_m")
    node_hidden: int = Field(32, ge=1, description="hidden width of the node MLP phi_h")
    max_coord_step: float = Field(
        1.0,
        gt=0,
        description="bound (in length_scale units) of each frame coefficient of a "
        "coordinate update: coefficients are max_coord_step * tanh(.)",
    )
    frame_eps: float = Field(
        1e-6,
        gt=0,
        description="eps of the smooth normalisation v / sqrt(|v|^2 + eps) and of smooth "
        "norms, in length_scale^2 units",
    )

    # --- LRFT and similarity (eqs. 7-9) ---------------------------------------------
    rank: int = Field(35, ge=1, description="r, inner rank of LRFT and the regulariser's target rank")
    n_prime: int = Field(128, ge=7, description="N', rows after LRFT (similarity is N' x N')")
    temperature: float = Field(
        0.05,
        gt=0,
        description="softmax temperature of the row normalisation of S (cosines in [-1, 1])",
    )
    det_threshold: float = Field(
        1e-3,
        ge=0,
        le=1,
        description="rows whose window |det| (in [0, 1]) is below this are zeroed",
    )
    min_rank: int = Field(16, ge=1, description="if fewer rows pass the check, keep all (supplement)")

    # --- decoder ------------------------------------------------------------------
    decoder_hidden: int = Field(128, ge=1, description="width of the decoder's shared MLP and FC")

    # --- pose heads ---------------------------------------------------------------
    pose_head: Literal["regression", "procrustes"] = Field(
        "regression",
        description="head whose pose the exported graph outputs: the paper's decoder or "
        "the equivariant Procrustes head (model.network.procrustes_head)",
    )
    head_candidates: int = Field(256, ge=3, description="Procrustes head: feature matches kept")
    head_seeds: int = Field(32, ge=1, description="Procrustes head: hypotheses")
    head_inlier_factor: float = Field(1.5, gt=0, description="Procrustes head: inlier threshold / sample spacing")
    head_min_spacing: float = Field(0.05, gt=0, description="Procrustes head: spacing floor in metres (voxel size)")

    @model_validator(mode="after")
    def _check(self) -> "NetworkConfig":
        if self.k >= self.n_points:
            raise ValueError(f"k={self.k} must be smaller than n_points={self.n_points}")
        if self.rank > min(self.n_points, self.n_prime):
            raise ValueError(f"rank={self.rank} must be <= min(n_points, n_prime)")
        if self.min_rank > self.n_prime:
            raise ValueError(f"min_rank={self.min_rank} must be <= n_prime={self.n_prime}")
        return self

    @property
    def lrft_width(self) -> int:
        """Columns of H: node features plus the 3 mean-neighbour coordinates."""
        return self.feature_dim + 3

    @classmethod
    def for_profile(cls, profile: str, **overrides: Any) -> "NetworkConfig":
        """Settings of a sensor profile ("indoor": ball query r = 0.3 m; "outdoor": kNN).

        length_scale = radius / 3 (0.1 m indoor, 0.6 m outdoor), coord_scale 1 m indoor
        and 10 m outdoor; ``overrides`` replace any field.
        """
        from model.geometry.profiles import get_profile

        p = get_profile(profile)
        values: dict[str, Any] = {
            "graph": p.graph,
            "radius": p.radius,
            "length_scale": p.radius / 3.0,
            "coord_scale": _COORD_SCALE[p.name],
            "head_min_spacing": p.voxel_size,
        }
        values.update(overrides)
        return cls(**values)
