"""Tunables of the registration pipeline, by section (one line of description each).

``RegistrationConfig`` (sections ``fpfh``, ``icp``, ``acceptance``, ``verification``) is a frozen pydantic
model: the in-process call takes it as an argument and the service reads it from its
settings (``EQUIGSPR_REGISTRATION__<SECTION>__<FIELD>``). Why each default has its value,
and the command that measured it, is in ``docs/decisions.md``.
"""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["FpfhConfig", "IcpConfig", "AcceptanceConfig", "VerificationConfig", "GuessConfig", "RegistrationConfig"]

_FROZEN = ConfigDict(frozen=True, extra="forbid")


class FpfhConfig(BaseModel):
    """The classical candidate: FPFH descriptors of the voxelised clouds."""

    model_config = _FROZEN

    radius_voxels: float = Field(
        7.5, gt=0, description="FPFH feature radius, in grid cells (profile voxels unless coarsened)."
    )
    max_points: int = Field(
        6000,
        ge=3,
        description="Most source points matched (an even stride), each against every described target point.",
    )
    max_described: int = Field(
        60000,
        ge=100,
        description="Most points described per cloud; larger clouds are described on a coarser common grid, counted.",
    )
    grid_step: float = Field(1.5, gt=1, description="Factor by which the description grid grows per coarsening step.")
    max_matches: int = Field(
        3000, ge=3, description="Most mutual matches given to the robust solver (its work grows as their square)."
    )


class IcpConfig(BaseModel):
    """Refinement: point-to-plane ICP of the voxelised source onto the voxelised target."""

    model_config = _FROZEN

    start_spacings: float = Field(
        3.0, gt=0, description="First match radius, in sample spacings of the network points (the solver's accuracy)."
    )
    end_voxels: float = Field(1.5, gt=0, description="Last match radius, in profile voxels.")
    coarse_radius_voxels: float = Field(
        3.0,
        ge=0,
        description="While the match radius is over this many voxels, only coarse_points source points are matched.",
    )
    coarse_points: int = Field(500, ge=10, description="Source points matched while the match radius is coarse.")
    max_source_points: int = Field(
        1000,
        ge=10,
        description="Source points matched per iteration after the coarse phase (an even stride over the voxels).",
    )
    iterations: int = Field(30, ge=1, description="Most ICP iterations in all, the shrinking ones included.")
    shrink_iterations: int = Field(
        6, ge=1, description="Iterations over which the match radius shrinks from its first to its last value."
    )
    tolerance: float = Field(
        1e-3,
        gt=0,
        description="Stop when an update moves the pose by less than this (radians plus metres over the match radius).",
    )
    robust_scale: float = Field(
        1.0, gt=0, description="Robust kernel scale at the first match radius, as a multiple of that radius."
    )
    final_robust_scale: float = Field(
        1.0 / 3.0, gt=0, description="Robust kernel scale at the last match radius, as a multiple of that radius."
    )


class AcceptanceConfig(BaseModel):
    """When a pose is returned, and which of two candidates wins."""

    model_config = _FROZEN

    min_fitness: float = Field(
        0.2,
        ge=0.0,
        le=1.0,
        description="Fitness below which no pose is returned (422 registration_failed); 0 disables the check.",
    )
    hybrid_accept_fitness: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="hybrid: a network pose with this fitness after ICP is kept without computing the FPFH candidate.",
    )
    ambiguity_margin: float = Field(
        0.1,
        ge=0.0,
        le=1.0,
        description="hybrid: two refined candidates that lie apart and whose fitness differs by less than this give no pose.",
    )
    fitness_max_points: int = Field(
        5000, ge=100, description="Fitness is scored on at most this many source voxels, an even stride over them."
    )


class VerificationConfig(BaseModel):
    """The verification stage: the calibrated confidence of the final pose (docs/verification.md)."""

    model_config = _FROZEN

    refuse: bool = Field(
        True,
        description="Return no pose (422 no_overlap / ambiguous) under the confidence threshold; false only reports the confidence.",
    )
    min_confidence: Optional[float] = Field(
        None,
        ge=0.0,
        le=1.0,
        description="Confidence below which no pose is returned; unset: the calibration's threshold.",
    )
    max_points: int = Field(
        3000, ge=100, description="Voxels asked per direction by the overlap and free-space cues (an even stride)."
    )
    calibration: Optional[str] = Field(
        None,
        description="Path of a calibration table (JSON); unset: the shipped model/registration/verification/calibration.json.",
    )


class GuessConfig(BaseModel):
    """An initial guess (``Options.initial_guess``): its fast ICP-only path and its gate."""

    model_config = _FROZEN

    max_deviation_deg: float = Field(
        10.0,
        gt=0,
        description="Gate: the returned rotation may differ from the guess's by at most this (deg), unless the request asks for a global search.",
    )
    max_deviation_m: float = Field(
        1.0,
        gt=0,
        description="Gate: the returned pose may move the source's centroid at most this far (m) from where the guess puts it.",
    )
    accept_fitness: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="ICP from the guess, within the gate, with at least this fitness is returned without the network or the solver.",
    )


class RegistrationConfig(BaseModel):
    """Every tunable of the pipeline: ``fpfh``, ``icp`` and ``acceptance`` sections."""

    model_config = _FROZEN

    fpfh: FpfhConfig = Field(default_factory=FpfhConfig, description="The classical FPFH candidate.")
    icp: IcpConfig = Field(default_factory=IcpConfig, description="ICP refinement.")
    acceptance: AcceptanceConfig = Field(
        default_factory=AcceptanceConfig, description="Acceptance and candidate choice."
    )
    verification: VerificationConfig = Field(
        default_factory=VerificationConfig, description="Verification and the calibrated confidence."
    )
    guess: GuessConfig = Field(default_factory=GuessConfig, description="The initial guess: fast path and gate.")
