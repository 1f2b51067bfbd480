"""Adaptive robust control (ARC) of one master and N mobile-manipulator slaves (thesis chapter 7).

Pure control math, one concept per module, every function citing its
equation (spec/arc.md restates the chapter and fixes its signs; docs/arc.md
lists where the implementation departs from the printed text):

- :mod:`.projection` -- projection-type adaptation on a box (7.29)-(7.32).
- :mod:`.robust` -- the robust terms (7.46), (7.55) with a capped gain.
- :mod:`.estimator` -- environment model (7.4), filtered RLS estimator
  (7.33)-(7.37) and the master's force predictor (7.39).
- :mod:`.master` -- the planar master arm's model, target impedance (7.40)
  and the master law (7.42)-(7.46).
- :mod:`.slave` -- the object reference ``H_r`` and the object law (7.51)-(7.55).
- :mod:`.distribution` -- the weighted distribution to the slaves (7.60), (7.61).
- :mod:`.bases` -- null-space platform control with delayed velocity consensus.
- :mod:`.team` -- the slave site as one stateful step.
"""

from hapbridge.control.arc.bases import NullSpaceBases
from hapbridge.control.arc.distribution import internal_force, squeeze_forces, weighted_pseudo_inverse
from hapbridge.control.arc.estimator import THETA_E_NAMES, EnvironmentEstimator, environment_force, predict_force
from hapbridge.control.arc.master import MasterARC, PlanarArm, TargetImpedance
from hapbridge.control.arc.projection import clip_to_box, project_componentwise, project_gamma, projected_step
from hapbridge.control.arc.robust import robust_gain
from hapbridge.control.arc.slave import ObjectARC, ObjectReference, object_state_from_grasps
from hapbridge.control.arc.team import HoldGains, SlaveTeamARC

__all__ = [
    "THETA_E_NAMES", "EnvironmentEstimator", "HoldGains", "MasterARC", "NullSpaceBases", "ObjectARC",
    "ObjectReference", "PlanarArm", "SlaveTeamARC", "TargetImpedance", "clip_to_box", "environment_force",
    "internal_force", "object_state_from_grasps", "predict_force", "project_componentwise", "project_gamma",
    "projected_step", "robust_gain", "squeeze_forces", "weighted_pseudo_inverse",
]
