"""Novint Falcon kinematics: the Stamper delta model (pure math, no I/O).

The Falcon is a three-leg parallel (delta) mechanism. R. E. Stamper's thesis
(University of Maryland, 1997, "A three degree of freedom parallel manipulator
with only translational degrees of freedom", ch. 3) gives a closed-form inverse
kinematics per leg; the forward kinematics has no closed form and is solved
here by Newton's method on the inverse. Geometry constants are the ones
libnifalcon measured (``FalconGeometry.h``; see docs/falcon.md).

Frames and units
----------------
*Kinematic frame* ``p_k`` (m): the frame of Stamper's equations, z pointing
out of the device towards the user; the reachable region spans roughly
z = 0.06 .. 0.18 m on the axis. The *device frame* that the driver reports is
``p = p_k - WORKSPACE_ORIGIN_M`` (libnifalcon's workspace origin, 0.150 m out).
Every function here works in the kinematic frame; the driver subtracts the
origin. Angles are radians, torques N m, forces N.

Per leg ``i`` (angle ``phi_i`` about z) the position is rotated into the leg's
``(u, v, w)`` frame (Stamper eq. 3.1)::

    u = cos(phi) x + sin(phi) y - r
    v = -sin(phi) x + cos(phi) y - s
    w = z

and the three joint angles of that leg follow (Stamper eqs. 3.6-3.10, the
"+" branch is the Falcon's assembly mode)::

    theta3 = acos((v + f) / b)
    Q      = d + e + b sin(theta3)
    K      = u^2 + w^2 + 2 c u + a^2 + c^2 - Q^2
    (K + 2a(u + c)) T^2 - 4 a w T + (K - 2a(u + c)) = 0,   T = tan(theta1 / 2)
    theta2 = acos((u + c - a cos(theta1)) / Q)

``theta1`` is the motor (upper arm) angle, the one the encoder measures.

Jacobian. Differentiating the leg closure gives each row of
``J_inv = d theta1 / d p`` (libnifalcon's derivation, with one correction)::

    den   = -a sin(theta3) sin(theta1 - theta2)
    J_inv[i] = [cos(phi) cos(theta2) sin(theta3) - sin(phi) cos(theta3),
                sin(phi) cos(theta2) sin(theta3) + cos(phi) cos(theta3),
                sin(theta2) sin(theta3)] / den

libnifalcon writes the z entry as ``sin(theta2)^2 / den``, which disagrees with
finite differences of the inverse kinematics; the ``sin(theta2) sin(theta3)``
form above agrees to 1e-8 (see ``tests/drivers/falcon/test_kinematics.py``).
The velocity Jacobian is ``J = J_inv^-1`` (``dp = J dtheta1``) and by virtual
work the motor torques that produce a Cartesian force are ``tau = J^T F``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --- geometry (m), libnifalcon FalconGeometry.h --------------------------------

A_M = 0.060
"""Leg base to knee (upper arm length)."""
B_M = 0.1025
"""Shin parallelogram side."""
C_M = 0.01443
"""Shin connection point to end-effector centre, u component."""
D_M = 0.01125
"""Shin to end-effector connection joint."""
E_M = D_M
"""Knee to shin connection joint."""
F_M = -0.025
"""Shin connection point to end-effector centre, v component."""
R_M = 0.0400
"""Fixed frame origin to leg base, u component."""
S_M = -0.02309
"""Fixed frame origin to leg base, v component."""

PHI_RAD = np.array([math.pi / 2 + math.pi / 12, -math.pi / 6 + math.pi / 12, -5 * math.pi / 6 + math.pi / 12])
"""Angle of each leg about z (15 degrees off the desk plane)."""

WORKSPACE_ORIGIN_M = np.array([0.0, 0.0, 0.150])
"""Kinematic-frame point reported as the device-frame origin."""

FK_START_M = np.array([0.0, 0.0, 0.12])
"""Newton start when no previous solution is known (inside the workspace)."""
FK_MAX_STEP_M = 0.01
"""Longest Newton step (trust region) of the forward kinematics."""

# --- encoders and motors ---------------------------------------------------------

ENCODER_COUNTS_PER_TURN = 1280
"""320 wheel slots, quadrature (x4)."""
SHAFT_DIAMETER_M = 0.01425
"""Motor capstan diameter."""
ARM_DIAMETER_M = 0.110
"""Diameter of the arm's capstan drum."""
THETA_OFFSET_DEG = 35.0
"""Arm angle when the encoder reads 0 (after homing)."""

DEG_PER_COUNT = (SHAFT_DIAMETER_M * math.pi / ENCODER_COUNTS_PER_TURN) / (math.pi * ARM_DIAMETER_M / 360.0)
"""Arm degrees per encoder count: cable travel per count over drum travel per degree."""

MAX_TORQUE = 30.0
"""libnifalcon's torque limit before scaling (in its torque units, see below)."""
COMMAND_PER_TORQUE = 10000.0
"""Motor command units per torque unit; the command is ``-10000 * tau``."""
MOTOR_COMMAND_LIMIT = 4096
"""libnifalcon's documented command cap; commands are clamped to +-this."""
INT16_MIN, INT16_MAX = -32768, 32767


class KinematicsError(ValueError):
    """A position outside the reachable region (inverse kinematics undefined)."""


def encoders_to_angles(counts) -> np.ndarray:
    """Motor (upper arm) angles from encoder counts.

    ``theta_deg = DEG_PER_COUNT * counts + 35`` (libnifalcon ``getTheta``).

    Parameters
    ----------
    counts : array_like of int, shape (3,)

    Returns
    -------
    ndarray, shape (3,)
        ``theta1`` per leg (rad).
    """
    c = np.asarray(counts, dtype=float)
    return np.radians(DEG_PER_COUNT * c + THETA_OFFSET_DEG)


def angles_to_encoders(theta1_rad) -> np.ndarray:
    """Inverse of :func:`encoders_to_angles`, rounded to whole counts (int64, shape (3,))."""
    t = np.asarray(theta1_rad, dtype=float)
    return np.rint((np.degrees(t) - THETA_OFFSET_DEG) / DEG_PER_COUNT).astype(np.int64)


@dataclass(frozen=True, slots=True)
class LegAngles:
    """All joint angles of the three legs (rad), each of shape (3,)."""

    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray


# The arithmetic below runs on Python floats: on 3-vectors numpy's per-call
# overhead (~1 us) costs more than the maths, and this runs every 1 kHz cycle.
_CP = [math.cos(v) for v in PHI_RAD]
_SP = [math.sin(v) for v in PHI_RAD]


def _legs(x: float, y: float, z: float):
    """Per-leg (theta1, theta2, theta3) lists, or raise KinematicsError (eqs. 3.6-3.10)."""
    t1s, t2s, t3s = [0.0] * 3, [0.0] * 3, [0.0] * 3
    for i in range(3):
        cp, sp = _CP[i], _SP[i]
        u = cp * x + sp * y - R_M
        v = -sp * x + cp * y - S_M
        cos3 = (v + F_M) / B_M
        if not -1.0 <= cos3 <= 1.0:
            raise KinematicsError(f"position {[x, y, z]} m is out of reach (|cos theta3| > 1 on leg {i})")
        t3 = math.acos(cos3)
        q = D_M + E_M + B_M * math.sin(t3)
        k = u * u + z * z + 2 * C_M * u + A_M * A_M + C_M * C_M - q * q
        l0 = k - 2 * A_M * (u + C_M)
        l2 = k + 2 * A_M * (u + C_M)
        l1 = -4 * A_M * z
        disc = l1 * l1 - 4 * l0 * l2
        if not disc >= 0.0 or l2 == 0.0:
            raise KinematicsError(f"position {[x, y, z]} m is out of reach (no real knee solution on leg {i})")
        t1 = 2 * math.atan((-l1 - math.sqrt(disc)) / (2 * l2))
        cos2 = (u + C_M - A_M * math.cos(t1)) / q
        if not -1.0 <= cos2 <= 1.0:
            raise KinematicsError(f"position {[x, y, z]} m is out of reach (|cos theta2| > 1 on leg {i})")
        t1s[i], t2s[i], t3s[i] = t1, math.acos(cos2), t3
    return t1s, t2s, t3s


def _jinv_rows(t1s, t2s, t3s):
    """Rows of ``d theta1 / d p`` (module docstring) as nested lists."""
    rows = []
    for i in range(3):
        t1, t2, t3 = t1s[i], t2s[i], t3s[i]
        s3, c3, c2 = math.sin(t3), math.cos(t3), math.cos(t2)
        den = -A_M * s3 * math.sin(t1 - t2)
        rows.append([(_CP[i] * c2 * s3 - _SP[i] * c3) / den,
                     (_SP[i] * c2 * s3 + _CP[i] * c3) / den,
                     math.sin(t2) * s3 / den])
    return rows


def _det3(m) -> float:
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def _solve3(m, b):
    """Solve ``m x = b`` (3x3) by Cramer's rule; None when singular."""
    det = _det3(m)
    if not (abs(det) > 1e-300 and math.isfinite(det)):
        return None
    out = []
    for col in range(3):
        mc = [[b[r] if c == col else m[r][c] for c in range(3)] for r in range(3)]
        out.append(_det3(mc) / det)
    return out


def _xyz(position_m) -> tuple[float, float, float]:
    if isinstance(position_m, np.ndarray) and position_m.shape == (3,):
        return float(position_m[0]), float(position_m[1]), float(position_m[2])
    x, y, z = (float(v) for v in np.asarray(position_m, dtype=float).reshape(3))
    return x, y, z


def leg_angles(position_m) -> LegAngles:
    """Closed-form inverse kinematics of all three legs (Stamper eqs. 3.6-3.10).

    Parameters
    ----------
    position_m : array_like, shape (3,)
        End-effector position in the kinematic frame (m).

    Returns
    -------
    LegAngles

    Raises
    ------
    KinematicsError
        When the position is out of reach (a square root or arccos undefined).
    """
    t1, t2, t3 = _legs(*_xyz(position_m))
    return LegAngles(np.array(t1), np.array(t2), np.array(t3))


def inverse_kinematics(position_m) -> np.ndarray:
    """Motor angles ``theta1`` (rad, shape (3,)) for a kinematic-frame position (m, shape (3,)).

    Raises :class:`KinematicsError` when out of reach.
    """
    return np.array(_legs(*_xyz(position_m))[0])


def jacobian_inverse(angles: LegAngles) -> np.ndarray:
    """``J_inv = d theta1 / d p`` (rad/m, shape (3, 3)), one row per leg (module docstring)."""
    return np.array(_jinv_rows(list(angles.theta1), list(angles.theta2), list(angles.theta3)))


def _jacobian_t_force(x: float, y: float, z: float, f) -> list:
    """``tau = J^T F = J_inv^-T F`` without forming the inverse."""
    rows = _jinv_rows(*_legs(x, y, z))
    tau = _solve3([[rows[c][r] for c in range(3)] for r in range(3)], f)
    if tau is None:
        raise KinematicsError(f"singular configuration at {[x, y, z]} m")
    return tau


def jacobian(position_m) -> np.ndarray:
    """Velocity Jacobian ``J = d p / d theta1`` (m/rad, shape (3, 3)) at a kinematic-frame position.

    ``dp = J dtheta1``; motor torques for a Cartesian force are ``tau = J^T F``.

    Raises
    ------
    KinematicsError
        Out of reach, or at a singular configuration.
    """
    jinv = np.array(_jinv_rows(*_legs(*_xyz(position_m))))
    try:
        j = np.linalg.inv(jinv)
    except np.linalg.LinAlgError:
        raise KinematicsError(f"singular configuration at {np.asarray(position_m).tolist()} m") from None
    if not np.isfinite(j).all():
        raise KinematicsError(f"singular configuration at {np.asarray(position_m).tolist()} m")
    return j


def torque_to_force(position_m, torque_nm) -> np.ndarray:
    """Cartesian force (N, shape (3,)) that motor torques ``torque_nm`` (shape (3,)) exert at ``position_m``.

    ``F = J^-T tau``; since ``J = J_inv^-1``, ``J^-T = J_inv^T`` and no solve
    is needed (the inverse of :func:`force_to_motor_commands`' ``tau = J^T F``).

    Raises
    ------
    KinematicsError
        Out of reach, or exactly singular.
    """
    x, y, z = _xyz(position_m)
    t = [float(v) for v in np.asarray(torque_nm, dtype=float).reshape(3)]
    try:
        rows = _jinv_rows(*_legs(x, y, z))
    except ZeroDivisionError:
        raise KinematicsError(f"singular configuration at {[x, y, z]} m") from None
    return np.array([rows[0][j] * t[0] + rows[1][j] * t[1] + rows[2][j] * t[2] for j in range(3)])


@dataclass(frozen=True, slots=True)
class FKResult:
    """Outcome of :func:`forward_kinematics`.

    Attributes
    ----------
    position_m : ndarray, shape (3,)
        Last iterate (kinematic frame). Meaningful only when ``converged``.
    converged : bool
    iterations : int
    residual_rad : float
        ``max |theta1(p) - theta1_target|`` at the last iterate.
    """

    position_m: np.ndarray
    converged: bool
    iterations: int
    residual_rad: float


def forward_kinematics(theta1_rad, guess_m=None, *, tol_rad: float = 1e-10, max_iter: int = 40) -> FKResult:
    """Position from motor angles by Newton's method on the inverse kinematics.

    ``p_{k+1} = p_k + J(p_k) (theta_target - theta1(p_k))``, the step
    limited to ``FK_MAX_STEP_M`` (trust region) and halved (up to 8 times)
    when it leaves the reachable region or does not reduce the residual.
    Unlike libnifalcon (which silently keeps its last value), failure is
    reported: ``converged`` is False and the caller decides.

    Parameters
    ----------
    theta1_rad : array_like, shape (3,)
        Target motor angles (rad).
    guess_m : array_like, shape (3,), optional
        Start (kinematic frame); the previous solution makes it 1-3 iterations.
    tol_rad : float
        Convergence when the residual is below this (1e-10 rad ~ sub-nanometre).
    max_iter : int

    Returns
    -------
    FKResult
    """
    target = [float(v) for v in np.asarray(theta1_rad, dtype=float).reshape(3)]
    p = list(_xyz(FK_START_M if guess_m is None else guess_m))
    if not all(math.isfinite(v) for v in target):
        return FKResult(np.array(p), False, 0, math.inf)
    try:
        angles = _legs(*p)
    except KinematicsError:
        p = [float(v) for v in FK_START_M]
        angles = _legs(*p)
    err = [target[i] - angles[0][i] for i in range(3)]
    res = max(abs(e) for e in err)
    for it in range(1, max_iter + 1):
        if res < tol_rad:
            return FKResult(np.array(p), True, it - 1, res)
        step = _solve3(_jinv_rows(*angles), err)
        if step is None:
            return FKResult(np.array(p), False, it, res)
        # trust region: far from the solution the linearisation is poor
        norm = math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
        alpha = min(1.0, FK_MAX_STEP_M / norm) if norm > 0 else 1.0
        for _ in range(9):
            cand = [p[i] + alpha * step[i] for i in range(3)]
            try:
                cand_angles = _legs(*cand)
            except KinematicsError:
                alpha *= 0.5
                continue
            cand_err = [target[i] - cand_angles[0][i] for i in range(3)]
            cand_res = max(abs(e) for e in cand_err)
            if cand_res < res or cand_res < tol_rad:
                break
            alpha *= 0.5
        else:
            return FKResult(np.array(p), False, it, res)
        p, angles, err, res = cand, cand_angles, cand_err, cand_res
    return FKResult(np.array(p), res < tol_rad, max_iter, res)


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """Outcome of :func:`force_to_motor_commands`.

    Attributes
    ----------
    commands : ndarray of int64, shape (3,)
        What goes on the wire, within ``[-limit, +limit]``.
    torque : ndarray, shape (3,)
        ``J^T F`` before scaling.
    scaled : bool
        True when all three torques were scaled down together (max |tau| > 30).
    clamped : bool
        True when a command exceeded the cap; all three were then scaled down
        together, so the force direction is kept.
    """

    commands: np.ndarray
    torque: np.ndarray
    scaled: bool
    clamped: bool


def force_to_motor_commands(position_m, force_n, *, limit: int = MOTOR_COMMAND_LIMIT) -> MotorCommand:
    """Motor commands for a Cartesian force at a kinematic-frame position.

    ``tau = J^T F``; if ``max |tau| > 30`` all three are scaled by the same
    factor (the direction of the force is kept); ``command = -10000 tau``,
    then, if any command exceeds ``limit``, all three are scaled down together
    to the cap (direction kept) and rounded; the result always lies within
    ``+-limit`` (itself within int16), so a huge force can never wrap to the
    opposite sign when packed in 16 bits (libnifalcon documents 4096 but never
    clamps).

    Parameters
    ----------
    position_m : array_like, shape (3,)
        Kinematic frame (m).
    force_n : array_like, shape (3,)
        Force on the end-effector (N), finite.
    limit : int
        Command cap, ``1 <= limit <= 32767`` (default libnifalcon's 4096).

    Returns
    -------
    MotorCommand

    Raises
    ------
    KinematicsError
        Out of reach or singular.
    ValueError
        Non-finite force or a bad limit.
    """
    if isinstance(limit, bool) or not (isinstance(limit, int) and 1 <= limit <= INT16_MAX):
        raise ValueError(f"limit = {limit!r}: must be an integer in 1..{INT16_MAX}")
    f = [float(v) for v in np.asarray(force_n, dtype=float).reshape(3)]
    if not all(math.isfinite(v) for v in f):
        raise ValueError(f"force must be finite; got {f}")
    tau = _jacobian_t_force(*_xyz(position_m), f)
    peak = max(abs(t) for t in tau)
    scaled = peak > MAX_TORQUE
    k = (MAX_TORQUE / peak) if scaled else 1.0
    raw = [-COMMAND_PER_TORQUE * k * t for t in tau]
    peak_cmd = max(abs(r) for r in raw)
    clamped = peak_cmd > limit
    if clamped:
        raw = [r * (limit / peak_cmd) for r in raw]
    cmd = np.array([min(limit, max(-limit, int(round(r)))) for r in raw], dtype=np.int64)
    return MotorCommand(cmd, np.array(tau), scaled, clamped)


def motor_commands_to_torque(commands) -> np.ndarray:
    """Torque the motors produce for wire commands (inverse of the scaling above, shape (3,))."""
    return -np.asarray(commands, dtype=float) / COMMAND_PER_TORQUE


__all__ = [
    "FKResult",
    "KinematicsError",
    "LegAngles",
    "MotorCommand",
    "WORKSPACE_ORIGIN_M",
    "angles_to_encoders",
    "encoders_to_angles",
    "force_to_motor_commands",
    "forward_kinematics",
    "inverse_kinematics",
    "jacobian",
    "jacobian_inverse",
    "leg_angles",
    "motor_commands_to_torque",
    "torque_to_force",
]
