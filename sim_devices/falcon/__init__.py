"""A wire-level Novint Falcon double: the real driver's bytes go in, a device's bytes come out.

Three layers:

- :class:`FalconPlant` — physics. A point mass (the grip and arms reduced to
  the end-effector) in the delta workspace, in the kinematic frame of
  :mod:`hapbridge.drivers.falcon.kinematics`::

      m a = J^-T tau(cmd) + f_hand + f_limit - c v,     tau = -cmd / 10000

  (the motor torques map to a Cartesian force through the same model the
  driver inverts), integrated by semi-implicit Euler in sub-steps of
  ``substep_s``; ``f_hand`` is an optional spring-damper hand holding the grip
  near ``rest_position_m``; ``f_limit`` a stiff spring beyond
  ``workspace_radius_m`` that keeps the grip inside the reachable region.
  Encoder counts come from the inverse kinematics, plus an unknown offset per
  motor until homing is done.
- :class:`FalconWire` — the device's protocol behaviour, transport-agnostic:
  the boot loader (handshake 1 at 9600 baud with DTR high and RTS low,
  handshake 2 at the firmware baud with DTR low, chunk echo), then the
  16-byte packet protocol, replying to each valid command packet after
  ``latency_s``. Faults: failed first handshakes, echo mismatches, garbage
  bytes before replies, stall (stops replying), disconnect (front end).
- Front ends: :class:`PtyFalcon` serves a pty (the pyserial transport opens
  ``slave_path``; baud read back with TCGETS2; a pty carries no modem lines,
  so the DTR/RTS gates are off there), and :class:`FakeFtdiBackend`, a
  ``usb.backend.IBackend`` so pyusb's own ``find``/``ctrl_transfer``/
  ``read``/``write`` code paths run against the double (modem-line gates on,
  2 status bytes on every IN transfer, latency-timer behaviour).

Time is the host's monotonic clock: the plant advances by the real time
between packets (capped), as a device in the lab would.
"""


from hapbridge.sim_devices.falcon.plant import FalconPlant
from hapbridge.sim_devices.falcon.pty_server import PtyFalcon
from hapbridge.sim_devices.falcon.usb_backend import FakeFtdiBackend
from hapbridge.sim_devices.falcon.wire import REPLY_SPIN_S, FalconWire

__all__ = ["FakeFtdiBackend", "FalconPlant", "FalconWire", "PtyFalcon", "REPLY_SPIN_S"]
