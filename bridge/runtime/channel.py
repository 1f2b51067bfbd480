"""The channel-half interface: what a site (the daemon's, the simulator's, a test's) steps.

A site runs one half of a channel: the master half or the slave half of the
switching TDPC (:mod:`~hapbridge.bridge.runtime.ports`, docs/tdpc.md) or of
chapter 7's adaptive robust control (:mod:`~hapbridge.bridge.runtime.arc`,
docs/arc_bridge.md). Every half has the members of :class:`ChannelHalf`, and
:func:`make_half` builds the one a site config asks for from the table
:data:`HALVES`, keyed by ``(channel, role)``: the
:class:`~hapbridge.bridge.runtime.site.Site` never branches on the channel or
the role, and ``hapbridge sim`` steps the very same objects on a fake clock
(:mod:`hapbridge.offline`), as ros2_control runs one controller on the robot
and in simulation.

One period, with time passed in (never read from a clock)::

    half.read(now_ns)                          every local device (or the plant)
    half.compute(now_ns, remote, g, dt_s)      every law, with the remote values and the gain g
    half.write(now_ns)                         every device commanded (the plant steps)
    then: half.sent (if half.send_ok), half.power_w, half.record(row, k)

``remote`` is the newest remote sample the site released (``n_remote``
values, the remote ports' values in port order) and ``g`` the safety
supervisor's remote gain (0 safe .. 1 normal, ramped). Within :meth:`read` and
:meth:`compute` a half calls its own :meth:`restart` for a port whose device
(re)started this period (its law is re-based on the reading) and :meth:`hold`
for a port whose reading may not be used (its law does not run, its command
ramps out, nothing of it is sent); tests call them directly.

What the layout leaves room for (not built yet): a port of ``k`` axes would send
``k`` values in port order, so ``n_remote`` counts values, not ports; samples
from several peers would be one ``remote`` vector in the same port order (the
weights index remote ports, not peers), with ``g`` then given per peer.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

from hapbridge.bridge.runtime.device_io import DeviceIO
from hapbridge.drivers.base import HapticDevice


@runtime_checkable
class ChannelHalf(Protocol):
    """One site's half of a channel (see the module docstring).

    Attributes
    ----------
    role : str
        ``"master"`` or ``"slave"``.
    n_ports : int
        Local ports (the safety supervisor's, one fault ramp each).
    n_remote : int
        Values per remote sample.
    columns : sequence of str
        This half's record columns, written by :meth:`record` after the site's own
        (units in every name, never changing unit with the role).
    sent : sequence of float
        This period's values for the peer (``len(sent)`` values per sample).
    send_ok : bool
        Whether :attr:`sent` may go out this period (False while a fault holds it back).
    power_w : float
        This period's local channel power (W; NaN where the channel defines none).
    parameter : float
        The channel parameter both sites must agree on (the HELLO's; ``k_m`` for ARC, 0 for TDPC).
    session_ports : tuple of int
        ``(master ports, slave ports)`` of the session as this half is configured (the HELLO's).
    sample_values : tuple of int
        ``(values per master -> slave sample, values per slave -> master sample)``: what both
        sites must agree on, whichever end this half is.
    io : sequence of DeviceIO
        The local device ports in port order (none where the half drives a simulated plant).
    meta : dict
        What the records' metadata adds (the audit's and the monitor's inputs).
    """

    role: str
    n_ports: int
    n_remote: int
    columns: Sequence[str]
    sent: Sequence[float]
    send_ok: bool
    power_w: float
    parameter: float
    session_ports: tuple[int, int]
    sample_values: tuple[int, int]
    io: Sequence[DeviceIO]
    meta: dict

    def read(self, now_ns: int) -> None:
        """Read every local device (or the plant) at ``now_ns``."""

    def compute(self, now_ns: int, remote: Sequence[float], g: float, dt_s: float) -> None:
        """Every law for this period: ``remote`` the newest remote sample, ``g`` the remote
        gain, ``dt_s`` the (bounded) time step the laws integrate over."""

    def restart(self, port: int, now_ns: int) -> None:
        """Re-base ``port``'s law on its reading: its device just started or recovered."""

    def hold(self, port: int, now_ns: int) -> None:
        """``port``'s reading may not be used this period: no law, the command ramps out, nothing sent."""

    def write(self, now_ns: int) -> None:
        """Command every device (the plant takes its step)."""

    def record(self, row: list, k: int) -> None:
        """Write this period's values into ``row`` from index ``k`` on, in :attr:`columns` order."""

    def zero(self) -> None:
        """Zero force on every active device (the last resort of a stop)."""


HalfFactory = Callable[..., ChannelHalf]
"""``build(cfg, devices, sup) -> ChannelHalf``: the builder of one (channel, role)."""


def _halves() -> dict[tuple[str, str], HalfFactory]:
    from hapbridge.bridge.runtime import arc, ports

    return {("tdpc", "master"): ports.TdpcMasterHalf.build, ("tdpc", "slave"): ports.TdpcSlaveHalf.build,
            ("arc", "master"): arc.ArcMasterHalf.build, ("arc", "slave"): arc.ArcSlaveHalf.build}


HALVES: dict[tuple[str, str], HalfFactory] = {}
"""``(channel, role)`` -> the builder of that half (filled on first use: the ARC halves
import the mobile-manipulator model, which a TDPC site does not need)."""


def make_half(cfg, devices: Sequence[HapticDevice], sup) -> ChannelHalf:
    """The channel half a site config asks for.

    Parameters
    ----------
    cfg : SiteConfig
    devices : sequence of HapticDevice
        The site's devices in port order (none where the half drives a simulated plant).
    sup : SafetySupervisor
        The site's supervisor (the halves report device faults and read the fault ramps).

    Returns
    -------
    ChannelHalf
    """
    if not HALVES:
        HALVES.update(_halves())
    return HALVES[cfg.channel, cfg.role](cfg, devices, sup)
