"""Request and response models of the HTTP contract (DESIGN.md, "HTTP contract").

Field names, units and frames are the contract's: metres, ``T_target_source`` maps
source points into the target frame (y = R x + t), quaternions Hamilton (w, x, y, z)
with w >= 0. Unknown fields in a request are refused (422), so a misspelt option is an
error rather than silently ignored. Request models are strict: ``"count": true``,
``"count": "10"`` or ``"refine": "yes"`` are 422, not coerced (the multipart form's text
fields are converted by its reader before they get here).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

from model.registration.solvers import DEFAULT_SOLVERS, SOLVER_NAMES

__all__ = [
    "FiniteFloat",
    "PointArray",
    "RegisterRequest",
    "RegisterOptions",
    "GuessReport",
    "BatchRequest",
    "ModelRef",
    "Timings",
    "RegisterResponse",
    "ErrorBody",
    "ErrorResponse",
    "BatchItem",
    "BatchResponse",
]

FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
Matrix4Row = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
Matrix6Row = Annotated[list[float], Field(min_length=6, max_length=6)]
ProfileName = Literal["indoor", "outdoor"]
SolverName = Literal[SOLVER_NAMES]  # type: ignore[valid-type]  # the solver registry's names


class PointArray(BaseModel):
    """An (n, 3) cloud: base64 of the little-endian row-major array, compressed as named."""

    model_config = ConfigDict(extra="forbid", strict=True)

    data: str = Field(
        description="base64 (standard alphabet, padded) of the (count, 3) little-endian "
        "row-major array, compressed as `compression` says",
        json_schema_extra={"contentEncoding": "base64"},
    )
    dtype: Literal["float32", "float16"] = Field("float32", description="element type of the array")
    count: int = Field(ge=0, description="number of points (rows)")
    compression: Literal["none", "zstd", "lz4"] = Field(
        "none", description="compression of the raw bytes before base64 (lz4 = lz4 frame format)"
    )
    origin: Optional[list[FiniteFloat]] = Field(
        None,
        min_length=3,
        max_length=3,
        description="sensor origin [x, y, z] in m, in the cloud's frame; points are ordered by "
        "distance from it (default [0, 0, 0]); each |value| at most the server's `max_abs_coordinate`",
    )


class RegisterOptions(BaseModel):
    """The options of a registration, shared by the JSON and the multipart forms."""

    model_config = ConfigDict(extra="forbid", strict=True)

    profile: Optional[ProfileName] = Field(
        None,
        description="sensor profile (voxel size, thresholds); omitted: the server's `default_profile`, "
        "unset by default: inferred from the clouds (extent, point pattern; docs/decisions.md). A profile that "
        "clearly does not fit the clouds is refused (422 `profile_mismatch`)",
    )
    refine: Optional[bool] = Field(
        None, description="run ICP refinement after the solver; default: the server's `refine_default`"
    )
    solver: Optional[SolverName] = Field(
        None,
        description="pose solver; default: the server's `default_solver`, else the profile's ("
        + ", ".join(f"`{s}` for {p}" for p, s in DEFAULT_SOLVERS.items())
        + ")",
    )
    initial_guess: Optional[list[Matrix4Row]] = Field(
        None,
        min_length=4,
        max_length=4,
        description="a guess of `T_target_source` (4x4, row-major, rigid; "
        "422 `invalid_initial_guess` otherwise): where it verifies (ICP from it, inside the gate, fitness at least "
        "the server's `guess.accept_fitness`) the pose comes from ICP alone, without the network; otherwise the "
        "whole pipeline runs and a pose outside the gate is refused (422 `guess_mismatch`) unless `global_search`",
    )
    max_deviation_deg: Optional[FiniteFloat] = Field(
        None,
        gt=0,
        description="gate of `initial_guess`: the most the pose's rotation may differ from the guess's, "
        "in degrees; default: the server's `guess.max_deviation_deg`",
    )
    max_deviation_m: Optional[FiniteFloat] = Field(
        None,
        gt=0,
        description="gate of `initial_guess`: the farthest the pose may put the source's centroid from "
        "where the guess puts it, in m; default: the server's `guess.max_deviation_m`",
    )
    global_search: Optional[bool] = Field(
        None,
        description="with `initial_guess`: return the pipeline's pose even outside the gate (the guess "
        "then only offers the fast path); default false",
    )


class RegisterRequest(RegisterOptions):
    """`POST /register` as JSON: two clouds and the options."""

    source: PointArray = Field(description="the cloud to move (its frame is the pose's source frame)")
    target: PointArray = Field(description="the fixed cloud (its frame is the pose's target frame)")


class BatchRequest(BaseModel):
    """`POST /register/batch`: several registrations in one request (bounded by `max_batch_pairs`)."""

    pairs: list[RegisterRequest] = Field(description="the registrations, each as the JSON body of /register")


class GuessReport(BaseModel):
    """How the returned pose relates to the request's ``initial_guess``."""

    verified: bool = Field(
        description="the guess verified: the pose comes from ICP started at it, without the "
        "network or the solver (the fast path)"
    )
    rotation_deviation_deg: float = Field(description="rotation between the pose and the guess, degrees")
    translation_deviation_m: float = Field(
        description="distance between where the pose and the guess put the source's centroid, m"
    )


class ModelRef(BaseModel):
    name: str
    version: str
    execution_provider: str = Field(description="onnxruntime execution provider that ran the network")


class Timings(BaseModel):
    """Server-side milliseconds per stage. ``inference`` includes the wait for the micro-batch;
    ``total`` runs from the received body to the response, so it also holds scoring."""

    decode: float
    preprocess: float
    inference: float
    solve: float
    refine: float
    total: float


class RegisterResponse(BaseModel):
    T_target_source: list[list[float]] = Field(
        description="4x4 rigid transform mapping source points into the target frame (row-major)"
    )
    rotation_wxyz: list[float] = Field(description="the rotation as a unit quaternion (w, x, y, z), w >= 0")
    translation: list[float] = Field(description="the translation in m")
    fitness: float = Field(
        description="share of the source's voxels with a target voxel within the "
        "profile's tau after alignment (0..1); measured on at most 5000 of them, evenly "
        "strided (standard error under 0.01)"
    )
    inlier_rmse: Optional[float] = Field(description="RMS distance over those inliers in m; null when there is none")
    confidence: float = Field(
        ge=0.0,
        le=1.0,
        description="calibrated probability that the pose is right "
        "(the verification stage: docs/verification.md); under its threshold no pose "
        "is returned (422 no_overlap / ambiguous)",
    )
    winner: Literal["network", "classical", "initial_guess"] = Field(
        description="which candidate the pose is: the network's correspondences, the classical FPFH candidate, "
        "or ICP from the request's `initial_guess`"
    )
    information: Optional[list[Matrix6Row]] = Field(
        None,
        description="6x6 information matrix of the pose (the inverse of `covariance`), in GTSAM `Pose3` local "
        "coordinates: a pose near T is T * Exp(xi), xi = (rotation rad, translation m) in the source frame, rotation "
        "first (right perturbation; g2o orders translation first). From the final ICP's point-to-plane residuals "
        "(docs/information.md); counts sensor noise, not a wrong match",
    )
    covariance: Optional[list[Matrix6Row]] = Field(
        None,
        description="6x6 covariance of the pose in the same coordinates, for "
        "`gtsam.noiseModel.Gaussian.Covariance` with `BetweenFactorPose3(target, source, T_target_source, ...)`; "
        "null where a direction is unconstrained (the information matrix shows which)",
    )
    guess: Optional[GuessReport] = Field(
        None,
        description="with an `initial_guess`: whether it verified and how far the pose lies from it; null without one",
    )
    solver: SolverName
    profile: Optional[ProfileName] = Field(
        None,
        description="the profile that ran: the request's, or inferred from the clouds where it named none "
        "(docs/decisions.md, 'Profile inference')",
    )
    refined: bool
    model: ModelRef
    timings_ms: Timings
    request_id: str


class ErrorBody(BaseModel):
    code: str = Field(description="stable machine-readable error code")
    message: str
    field: Optional[str] = Field(
        description="the offending request field (e.g. `source.data`, `pairs[3].source.count`), null when none"
    )


class ErrorResponse(BaseModel):
    error: ErrorBody


class BatchItem(BaseModel):
    """One entry of a batch answer: ``status`` is the HTTP status this pair would have
    had alone; exactly one of ``result`` and ``error`` is set."""

    status: int
    result: Optional[RegisterResponse] = None
    error: Optional[ErrorBody] = None


class BatchResponse(BaseModel):
    results: list[BatchItem] = Field(description="one entry per pair, in request order")


def error_payload(code: str, message: str, field: str | None = None) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "field": field}}
