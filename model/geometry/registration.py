"""Compatibility path: the pipeline that lived here is ``model.registration`` now.

Only the two names that training still imports from here remain, re-exported from
``model.geometry.correspondence``; import them from there.
"""

from .correspondence import correspondence_pose, sample_spacing

__all__ = ["correspondence_pose", "sample_spacing"]
