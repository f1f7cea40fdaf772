"""The pipeline's tunables with the verification stage reporting its confidence without
refusing (where the stage exists): for tests whose subject is another refusal (the
initial guess's gate) or the uncertainty, not the verification's own refusals."""

from __future__ import annotations

from model.registration import RegistrationConfig

REPORTING = RegistrationConfig(
    **({"verification": {"refuse": False}} if "verification" in RegistrationConfig.model_fields else {})
)
