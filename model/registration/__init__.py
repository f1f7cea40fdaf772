"""Point cloud registration, torch-free: one pipeline run by every driver.

Modules, one concept each:
- ``pipeline``: the stages (prepare -> infer -> solve -> verify -> refine -> accept),
  ``Pipeline.finish``, ``register`` (the one obvious call) and ``RegistrationResult``;
- ``solvers``: the solvers behind a registry, the single list of names;
- ``fpfh_solver``: the classical FPFH candidate;
- ``refinement``: the ICP stage;
- ``acceptance``: the acceptance and verification rules (fitness, ambiguity, floor);
- ``candidate``: a solver's pose hypothesis;
- ``pair_cache``: what the stages of one pair share (target index, spacing, deadline);
- ``worker_pool``: threads for the independent halves of one pair's work;
- ``deadline``: a request's time budget and cancel flag;
- ``errors``: the typed refusals, each with a stable code;
- ``config``: ``RegistrationConfig``, the tunables by section;
- ``information``: the 6x6 information and covariance of a final alignment (GTSAM
  ``Pose3`` tangent), and the SE(3) maps it is written in;
- ``guess``: the initial guess's validation, deviation and gate (its fast path is
  ``Pipeline.finish_from_guess``).

The engine (the network behind ``infer``) is ``model.engine``.
"""

from .config import AcceptanceConfig, FpfhConfig, GuessConfig, IcpConfig, RegistrationConfig, VerificationConfig
from .deadline import Deadline
from .errors import (
    AmbiguousPoseError,
    DeadlineExceeded,
    InvalidOptionError,
    InvalidPointsError,
    LowFitnessError,
    NonFiniteOutputError,
    NoOverlapError,
    NoPoseError,
    NotEnoughPointsError,
    RegistrationError,
    RequestCancelled,
    SolverFailedError,
)
from .pipeline import Options, Pipeline, Prepared, RegistrationResult, register
from .solvers import DEFAULT_SOLVERS, SOLVER_NAMES, default_solver

__all__ = [
    "AcceptanceConfig",
    "GuessConfig",
    "FpfhConfig",
    "IcpConfig",
    "RegistrationConfig",
    "VerificationConfig",
    "Deadline",
    "AmbiguousPoseError",
    "DeadlineExceeded",
    "InvalidOptionError",
    "InvalidPointsError",
    "LowFitnessError",
    "NoOverlapError",
    "NoPoseError",
    "NonFiniteOutputError",
    "NotEnoughPointsError",
    "RegistrationError",
    "RequestCancelled",
    "SolverFailedError",
    "Options",
    "Pipeline",
    "Prepared",
    "RegistrationResult",
    "register",
    "DEFAULT_SOLVERS",
    "SOLVER_NAMES",
    "default_solver",
]
