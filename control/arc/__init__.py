"""Adaptive robust control (ARC) of one master and N mobile-manipulator slaves (thesis chapter 7).

Pure control math, one concept per module, every function citing its
equation (docs/arc.md restates the chapter, fixes its signs and lists where the
implementation departs from the printed text):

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
- :mod:`.settings` -- the ``[controller]`` tables of scenarios and site configs.

Import the modules themselves (nothing is re-exported here): the master's and the
estimator's modules need no Pinocchio, the team's does.
"""
