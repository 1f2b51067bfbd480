"""Physics of the Falcon double: the end-effector as a point mass in the delta workspace."""

from __future__ import annotations

import math

import numpy as np

from hapbridge.drivers.falcon import kinematics as K


class FalconPlant:
    """End-effector physics of the double (module docstring).

    Parameters
    ----------
    mass_kg : float
        Effective moving mass at the grip.
    friction_ns_per_m : float
    hand_stiffness_n_per_m, hand_damping_ns_per_m : float
        The simulated hand holding the grip (0 for a released grip).
    rest_position_m : array_like, shape (3,)
        Device-frame point the hand holds (device frame = kinematic - origin).
    workspace_radius_m : float
        Radius about ``rest_position_m`` beyond which the limit spring acts.
    limit_stiffness_n_per_m : float
    substep_s : float
    encoder_offset_counts : array_like of int, shape (3,)
        Offset reported until the device is homed.
    """

    MAX_STEP_S = 0.02
    MAX_MOTOR_FORCE_N = 30.0

    def __init__(self, mass_kg: float = 0.06, friction_ns_per_m: float = 1.0, hand_stiffness_n_per_m: float = 200.0,
                 hand_damping_ns_per_m: float = 2.0, rest_position_m=(0.0, 0.0, -0.025), workspace_radius_m: float = 0.04,
                 limit_stiffness_n_per_m: float = 5000.0, substep_s: float = 1e-4, encoder_offset_counts=(1500, -900, 700)) -> None:
        self.mass_kg = float(mass_kg)
        self.friction = float(friction_ns_per_m)
        self.k_hand = float(hand_stiffness_n_per_m)
        self.b_hand = float(hand_damping_ns_per_m)
        self.rest_k = np.asarray(rest_position_m, dtype=float) + K.WORKSPACE_ORIGIN_M
        self.radius = float(workspace_radius_m)
        self.k_limit = float(limit_stiffness_n_per_m)
        self.h = float(substep_s)
        self.offset = np.asarray(encoder_offset_counts, dtype=np.int64)
        self.p = self.rest_k.copy()
        self.v = np.zeros(3)
        self.commands = np.zeros(3, dtype=np.int64)
        self.external_force_n = np.zeros(3)
        self.homed = False
        self.skipped_steps = 0
        self.end_stops = 0

    def motor_force_n(self, p: np.ndarray) -> np.ndarray:
        """Cartesian force of the motors at ``p`` (kinematic frame): ``F = J^-T tau`` (N, shape (3,)).

        Raises :class:`~hapbridge.drivers.falcon.kinematics.KinematicsError`
        out of reach or at an exact singularity.
        """
        return K.torque_to_force(p, K.motor_commands_to_torque(self.commands))

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` of time with the current motor commands held.

        The motor force is evaluated once at the start of the interval (the
        motor currents are held between packets, and J changes little in a
        period); the hand, limit and friction forces every sub-step. Plain
        floats, not numpy: on 3-vectors numpy's per-call overhead made one
        1 ms step ~3x slower, and the double shares the interpreter (and the
        GIL) with the driver under test.
        """
        if dt_s <= 0.0:
            return
        if dt_s > self.MAX_STEP_S:
            self.skipped_steps += 1
            dt_s = self.MAX_STEP_S
        n = max(1, int(math.ceil(dt_s / self.h)))
        h = dt_s / n
        px, py, pz = (float(c) for c in self.p)
        vx, vy, vz = (float(c) for c in self.v)
        try:
            fmx, fmy, fmz = (float(f) for f in self.motor_force_n(self.p))
        except K.KinematicsError:
            fmx = fmy = fmz = 0.0
        # near a singular pose J^-T amplifies torque without bound; the real
        # motors saturate, so the Cartesian motor force is capped
        fm = math.sqrt(fmx * fmx + fmy * fmy + fmz * fmz)
        if not math.isfinite(fm):
            fmx = fmy = fmz = 0.0
        elif fm > self.MAX_MOTOR_FORCE_N:
            scale = self.MAX_MOTOR_FORCE_N / fm
            fmx, fmy, fmz = fmx * scale, fmy * scale, fmz * scale
        ext = self.external_force_n
        fmx, fmy, fmz = fmx + float(ext[0]), fmy + float(ext[1]), fmz + float(ext[2])
        c = self.friction + self.b_hand
        k, k_lim, r = self.k_hand, self.k_limit, self.radius
        rx, ry, rz = (float(v) for v in self.rest_k)
        hm = h / self.mass_kg
        for _ in range(n):
            dx, dy, dz = px - rx, py - ry, pz - rz
            fx = fmx - k * dx - c * vx
            fy = fmy - k * dy - c * vy
            fz = fmz - k * dz - c * vz
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dist > r:
                s = k_lim * (dist - r) / dist
                fx, fy, fz = fx - s * dx, fy - s * dy, fz - s * dz
            vx, vy, vz = vx + hm * fx, vy + hm * fy, vz + hm * fz
            px, py, pz = px + h * vx, py + h * vy, pz + h * vz
        p_new = np.array([px, py, pz])
        try:
            K.inverse_kinematics(p_new)
        except K.KinematicsError:
            # the mechanism's end stop: the grip cannot leave the reachable set
            self.end_stops += 1
            self.v = np.zeros(3)
            return
        self.p = p_new
        self.v = np.array([vx, vy, vz])

    @property
    def position_m(self) -> np.ndarray:
        """Device-frame position (m, shape (3,))."""
        return self.p - K.WORKSPACE_ORIGIN_M

    def encoder_counts(self) -> tuple[int, int, int]:
        counts = K.angles_to_encoders(K.inverse_kinematics(self.p))
        if not self.homed:
            counts = counts + self.offset
        c = np.clip(counts, -32768, 32767)
        return int(c[0]), int(c[1]), int(c[2])
