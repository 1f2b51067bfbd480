"""Simulated nonholonomic mobile manipulators carrying an object (thesis chapters 4-7).

The model geometry comes from :mod:`hapbridge.control.mobile_model`; the
constrained multi-robot physics is :mod:`.sim`, environments on the object
are :mod:`.environment`. API: ``docs/mobile_api.md``.
"""

from .environment import FreeSpace, LinearContact, WallContact
from .sim import MobileSim, ObjectSetup, RobotSensors, RobotSetup, StepOutput, TeamSensors

__all__ = ["FreeSpace", "LinearContact", "WallContact", "MobileSim", "ObjectSetup", "RobotSensors", "RobotSetup", "StepOutput",
           "TeamSensors"]
