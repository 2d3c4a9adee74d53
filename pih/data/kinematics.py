"""Past-only kinematics for readers (the implementation lives in :mod:`pih.kinematics`)."""

from pih.kinematics import backward_velocity

__all__ = ["backward_velocity"]
