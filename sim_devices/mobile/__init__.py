"""Simulated nonholonomic mobile manipulators carrying an object (thesis chapters 4-7).

The model geometry comes from :mod:`hapbridge.models.mobile`; the
constrained multi-robot physics is :mod:`.sim`, environments on the object
are :mod:`.environment`. API: ``docs/mobile_api.md``.
"""

from hapbridge.sim_devices.mobile.environment import FreeSpace, LinearContact, WallContact
from hapbridge.sim_devices.mobile.sim import MobileSim, ObjectSetup, RobotSensors, RobotSetup, StepOutput, TeamSensors

__all__ = ["FreeSpace", "LinearContact", "WallContact", "MobileSim", "ObjectSetup", "RobotSensors", "RobotSetup", "StepOutput",
           "TeamSensors"]
