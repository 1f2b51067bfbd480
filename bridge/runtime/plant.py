"""The slave site's simulated plant: a team of mobile manipulators holding one object.

A team of robots does not fit one haptic device (N robots, four torques
each, an object between them, an environment against it), so the ARC slave
site drives it through this plant interface instead of
:class:`~hapbridge.drivers.base.HapticDevice`. Any plant a slave site can run
provides the same five members:

``read() -> TeamReading``
    What the slave laws may sense this period: every robot's ``q`` (N, 5) and
    ``eta`` (N, 4) and the environment force ``F_e`` on the two task axes
    (assumption 5: a force sensor between object and environment); raises
    :class:`~hapbridge.errors.DeviceNonFiniteError` when any of it is not finite.
``command(tau)``
    The torques (N, 4: ``[tau_R, tau_L, tau_1, tau_2]``, N m) held over the
    next period.
``advance()``
    One loop period of physics with the held torques; raises
    :class:`~hapbridge.errors.DeviceError` when the simulation fails.
``truth``
    The simulator's ground truth after the last period (a
    :class:`~hapbridge.sim_devices.mobile.sim.StepOutput`): object pose, end
    effectors, grasp forces -- for the records, rerun and the audit, never for
    the laws.
``team``
    The :class:`~hapbridge.sim_devices.mobile.team_setup.TeamSetup` (the design
    data the laws are built from, and the environment's true parameters).

Time: the simulated robots live in the site's process and advance one loop
period per :meth:`advance`, whatever the wall clock did. A frozen process
(SIGSTOP) freezes them too; a real team's drives would go on with their last
torques, which is why the site's stall rule (``loop.stall_periods``) treats a
late step as a fault and freezes the object reference. ``plant_time_s`` in the
records is the simulated time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hapbridge.errors import DeviceError, DeviceNonFiniteError
from hapbridge.sim_devices.mobile.team_setup import TeamSetup, build_team_sim


class TeamReading(NamedTuple):
    """What the slave laws sense in one period."""

    q: np.ndarray
    eta: np.ndarray
    f_e_n: list


class MobileTeamPlant:
    """The simulated team (see the module docstring).

    Parameters
    ----------
    team : TeamSetup
    dt_s : float
        The loop period (one physics step per period).
    substeps : int
        Physics sub-steps per period.
    drift_beta : float
        The simulator's grasp drift correction (the defaults of both: :class:`~hapbridge.bridge.config.PlantConfig`).
    """

    kind = "mobile-team"

    def __init__(self, team: TeamSetup, *, dt_s: float, substeps: int, drift_beta: float) -> None:
        self.team = team
        self.dt_s = float(dt_s)
        self.sim, self.environment = build_team_sim(team, dt_s=dt_s, substeps=substeps, drift_beta=drift_beta)
        self.truth = self.sim.output()
        self.tau = np.zeros((team.n_robots, 4))
        self.steps = 0

    @property
    def plant_time_s(self) -> float:
        return self.steps * self.dt_s

    def read(self) -> TeamReading:
        out = self.truth
        f_e = self.environment.contact_force(out.object_pose, out.object_twist)
        f = [float(f_e[0]), float(f_e[1])]
        if not (math.isfinite(f[0] + f[1]) and math.isfinite(float(np.add.reduce(out.q, axis=None)))
                and math.isfinite(float(np.add.reduce(out.eta, axis=None)))):
            raise DeviceNonFiniteError("the simulated team's state is not finite")
        return TeamReading(out.q, out.eta, f)

    def command(self, tau: np.ndarray) -> None:
        self.tau = tau

    def advance(self) -> None:
        try:
            self.truth = self.sim.step(self.tau)
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError, FloatingPointError) as exc:
            raise DeviceError(f"the team simulation failed: {type(exc).__name__}: {exc}") from None
        self.steps += 1

    def meta(self) -> dict:
        """The team description stored with the records (the audit's truth)."""
        t = self.team
        return {"plant": self.kind, "n_robots": t.n_robots, "theta_e_true": t.theta_e_true(),
                "task_axes": list(t.task_axes), "object_pose0": t.object_pose0.tolist(),
                "link1_length_m": t.params.link1_length_m, "object_mass_kg": t.object_mass_kg}
