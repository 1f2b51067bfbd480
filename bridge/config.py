"""Site configuration: one versioned TOML file per site, loaded into frozen,
validated dataclasses.

A site is one lab PC: the *master* site drives the masters (Phantom Omni, or
point-mass doubles with operator models), the *slave* site the slaves (Novint
Falcon with load cells, or doubles against a wall). Both sites run the same
switching TDPC of ``docs/tdpc.md`` split across the network: the master site
holds the master ports (3.39), (3.42), the slave site the slave ports (3.40),
(3.43).

Example (master site)::

    version = 1
    role = "master"
    session = 7

    [loop]
    rate_hz = 1000.0

    [controller]
    mode = "switching"            # none | switching | conventional
    b_ns_per_m = 2.5
    eps = 1.0
    alpha_v = [[1.0]]             # n_s rows (slaves) x n_m columns (masters)
    alpha_f = [[1.0]]             # n_m rows (masters) x n_s columns (slaves)
    weights_condition = "per-port"

    [[devices]]
    name = "omni-left"
    type = "point-mass"
    port = 0
    axis = 0
    [devices.options]
    mass_kg = 0.1

    [link]
    kind = "tcp"
    # ... passed to hapbridge.bridge.net.links.make_link

    [delay.backward]              # emulated on top of the network's, at this receiver
    kind = "constant"
    value_s = 0.05

A site runs one of two channels, chosen by ``[controller] mode``: the
switching TDPC above (``none``, ``switching``, ``conventional``: n masters x m
slaves, one device per port) or chapter 7's adaptive robust control
(``mode = "arc"``, docs/arc_bridge.md): the master site has one device on two
named axes, the slave site no device but a simulated team of mobile
manipulators::

    # master site                              # slave site
    [controller]                               [controller]
    mode = "arc"                               mode = "arc"
    k_m = 10.0                                 k_m = 10.0
    k_f = 0.1                                  [controller.estimator]  ...
    [controller.target]  ...                   [controller.slave]      ...
    [controller.master]  ...                   [controller.bases]      ...
    [[devices]]                                [plant]
    type = "master-arm"                        kind = "mobile-team"
    axes = [0, 1]                              [plant.model]  ...
    signs = [1, 1]                             [[plant.robots]] ...   (object, environment, graph)

The chapter-7 keys are the scenario files' (``kind = "arc"``), read by the
same functions (:mod:`hapbridge.control.arc.settings`,
:mod:`hapbridge.sim_devices.mobile.team_setup`). A key of the other channel,
a table of the other site or a second device is refused naming the key.

Every key is checked; a wrong one is a :class:`ConfigError` naming the key,
the value and the rule (the CLI turns it into exit status 2). Each default is
stated once, in the dataclass field; the parsers read it from there. The
``[controller]`` and ``[delay.*]`` tables use the same names as the scenario
files of ``hapbridge sim``; old spellings are refused with a message naming
the new key.

Paths in device options: any key named ``file`` or ending in ``_file`` or
``_path``, at any depth of a device's ``options`` table (nested tables and
arrays of tables included), whose value is a string is a path; a relative one
(after ``~`` expansion) is taken relative to the folder of the config file, not
the working directory, so ``calibration_file = "calib/slave1_force.toml"`` next
to the config works from anywhere. Absolute paths are kept. The same rule
holds for the ``file`` of a ``[delay.*]`` trace, for the zenoh TLS files of
``[link.tls]`` (``root_ca``, ``cert``, ``key``) and for ``[link] psk_file``. ``out_dir`` stays relative to
the working directory (where the run is started).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapbridge.bridge.net.links import DEFAULT_LINK
from hapbridge.control import tdpc
from hapbridge.control.tdpc import MODES, WEIGHT_CONDITIONS, check_weights
from hapbridge.errors import ConfigError
from hapbridge.validate import Table, load_toml, matrix_shape

CONFIG_VERSION = 1
ROLES = ("master", "slave")
RERUN_SINKS = ("off", "save", "spawn", "connect", "serve")
DEFAULT_FORCE_STEP_FRACTION = 0.1
"""The default slew limit per period, as a fraction of a device's applied force limit."""
ARC_MODES = ("arc", "force-feedback")
"""``[controller] mode`` of the ARC channel: chapter 7's scheme (the master's target driven by
the force predicted from the received estimate) or its baseline (driven by the received
measured force; the master site's mode, the slave site runs the same either way)."""
DELAY_RATE_ACTIONS = ("warn", "refuse", "safe")
"""What a site does when the measured delay rate exceeds the observers' bound ``eps``
(``[safety] on_delay_rate``): an event only, stop the run, or the safe state while it lasts."""
LINK_TLS_FILES = ("root_ca", "cert", "key")
"""Keys of ``[link.tls]`` that are paths (relative to the config file's folder)."""


FIFO_SPIN_US = 50.0
"""Default spin window under SCHED_FIFO: the sleep's own wake-up error is well inside it
(TDPC pair, 12 s: slave period error p99 3.8-4.4 us, as with 200 us, for 10-20 points of
a core less per site; docs/realtime.md)."""
NORMAL_SPIN_US = 200.0
"""Default spin window under the normal scheduler, whose wake-ups are later: p99 103 us
with 50 us, 3 us with 200 us (the same pair with ``priority = 0``)."""


@dataclass(frozen=True)
class LoopConfig:
    """Real-time loop settings.

    Attributes
    ----------
    rate_hz : float
        Loop rate (default 1 kHz, as the thesis' sampling).
    spin_us : float or None
        The hybrid wait sleeps until this long before each deadline, then spins.
        None (the default) takes :data:`FIFO_SPIN_US` when the loop thread got
        SCHED_FIFO and :data:`NORMAL_SPIN_US` when it did not (see :meth:`spin_ns`).
    priority : int
        SCHED_FIFO priority (1..99); 0 keeps the normal scheduler.
    cpu : int
        CPU to pin the loop thread to; -1 leaves affinity alone.
    duration_s : float
        Stop after this long; 0 runs until stopped.
    wait_peer_s : float
        Wait up to this long for the link's peer before starting the loop
        (0: start at once). The loop starts in the safe state either way.
    stall_periods : int
        A gap between two steps longer than this many periods is a stall of the
        site's own loop (the process was stopped or starved): a fault, handled
        like a watchdog trip (safe state, ramps, then recovery).
    max_step_periods : int
        No control law integrates over more than this many periods in one step,
        however long the real gap was (the steps where it applies are counted).
    """

    rate_hz: float = 1000.0
    spin_us: float | None = None
    priority: int = 0
    cpu: int = -1
    duration_s: float = 0.0
    wait_peer_s: float = 10.0
    stall_periods: int = 5
    max_step_periods: int = 2

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    def spin_ns(self, fifo: bool) -> int:
        """The spin window (ns): ``spin_us`` when set, else by the scheduler the loop
        thread got (``fifo``), at most half a period."""
        if self.spin_us is not None:
            return int(self.spin_us * 1e3)
        return min(int((FIFO_SPIN_US if fifo else NORMAL_SPIN_US) * 1e3), self.period_ns // 2)

    @property
    def dt_s(self) -> float:
        return self.period_ns * 1e-9


@dataclass(frozen=True)
class ControllerConfig:
    """The TDPC controller of this site's ports (docs/tdpc.md).

    Attributes
    ----------
    mode : str
        ``none`` (Case 0), ``switching`` (3.42, 3.43) or ``conventional`` (3.24, 3.25).
    b_ns_per_m : tuple of float
        Damping parameter ``b`` of each local port (Ns/m; default :data:`~hapbridge.control.tdpc.B_NS_PER_M`).
    b_remote_ns_per_m : tuple of float
        ``b`` of each remote port (used by the weight check only).
    eps : float
        Delay-rate bound ``eps >= |dT/dt|`` of the observers (3.39), (3.40), ``0 <= eps < 2``.
    alpha_v : ndarray, shape (n_s, n_m)
        Velocity weights (3.30).
    alpha_f : ndarray, shape (n_m, n_s)
        Force weights (3.31).
    p_n_per_m, d_ns_per_m : tuple of float, shape (n_s,)
        Each slave port's controller gains (used on the slave site; default
        :data:`~hapbridge.control.tdpc.P_N_PER_M`, :data:`~hapbridge.control.tdpc.D_NS_PER_M`: table 3.1).
    weights_condition : {"per-port", "aggregate"}
        The weighting condition the weights must meet: each port's own (default)
        or the thesis' aggregate (3.36), accepted with a warning.
    """

    alpha_v: np.ndarray
    alpha_f: np.ndarray
    b_ns_per_m: tuple[float, ...]
    b_remote_ns_per_m: tuple[float, ...]
    mode: str = tdpc.MODE
    eps: float = tdpc.EPS
    p_n_per_m: tuple[float, ...] = ()
    d_ns_per_m: tuple[float, ...] = ()
    weights_condition: str = "per-port"
    channel = "tdpc"

    @property
    def n_masters(self) -> int:
        return int(self.alpha_f.shape[0])

    @property
    def n_slaves(self) -> int:
        return int(self.alpha_v.shape[0])


@dataclass(frozen=True)
class ArcControllerConfig:
    """Chapter 7's adaptive robust control on this site (docs/arc_bridge.md).

    Attributes
    ----------
    k_m, k_f : float
        Position scale master -> object and force scale object -> master (both sites).
    target, master : dict or None
        The target impedance (7.40) and the master law (7.42)-(7.46)
        (:func:`~hapbridge.control.arc.settings.parse_target`,
        :func:`~hapbridge.control.arc.settings.parse_master`); master site only.
    estimator, slave, bases : dict or None
        The environment estimator, the object law with its distribution, the
        platforms' control; slave site only.
    """

    k_m: float
    k_f: float
    target: dict | None = None
    master: dict | None = None
    estimator: dict | None = None
    slave: dict | None = None
    bases: dict | None = None
    mode: str = ARC_MODES[0]
    channel = "arc"
    eps = math.inf
    """No delay-rate bound: chapter 7 has no passivity observers (the rate is measured and reported)."""


@dataclass(frozen=True)
class PlantConfig:
    """The slave site's simulated plant (``[plant]``): ``kind = "mobile-team"``.

    Attributes
    ----------
    team : TeamSetup
        The robots, the object, the environment and the slaves' graph
        (:func:`~hapbridge.sim_devices.mobile.team_setup.parse_team`).
    substeps : int
        Physics sub-steps per loop period.
    drift_beta : float
        The simulator's grasp drift correction (docs/mobile_model.md).
    """

    team: Any
    substeps: int = 1
    drift_beta: float = 0.3
    kind: str = "mobile-team"


@dataclass(frozen=True)
class DeviceConfig:
    """One device and the channel port it is.

    Attributes
    ----------
    name : str
    type : str
        Registry type name (``point-mass``, ``phantom-omni``, ``novint-falcon``...).
    port : int
        Channel port index (0-based master index on the master site, slave
        index on the slave site).
    axis : int
        Device axis carrying the 1-DOF channel.
    sign : float
        +1 or -1: flips the axis so both sites agree on "forward".
    max_force_n : float
        Force limit of this device; the applied limit is
        ``min(max_force_n, device spec max_force_n)``.
    max_force_step_n : float or None
        Slew limit: the commanded force vector never changes by more than this
        in one period, whatever computed it (the last line of defence against a
        step in a person's hand). None: :data:`DEFAULT_FORCE_STEP_FRACTION` of
        the applied force limit (full force in 10 periods).
    hold_stiffness_n_per_m, hold_damping_ns_per_m : float
        Local spring-damper holding the other axes at their start position.
    options : mapping
        Passed to the device's ``from_config``.
    axes, signs : tuple
        The device axes the channel uses and their signs: ``(axis,)`` and
        ``(sign,)`` for a TDPC port; the two named axes (``axes = [0, 1]``,
        ``signs = [1, 1]``) of the ARC master.
    """

    name: str
    type: str
    port: int
    axis: int = 0
    sign: float = 1.0
    max_force_n: float = 10.0
    max_force_step_n: float | None = None
    hold_stiffness_n_per_m: float = 200.0
    hold_damping_ns_per_m: float = 2.0
    options: Mapping[str, Any] = field(default_factory=dict)
    axes: tuple[int, ...] | None = None
    signs: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.axes is None:
            object.__setattr__(self, "axes", (self.axis,))
        if self.signs is None:
            object.__setattr__(self, "signs", (self.sign,))


@dataclass(frozen=True)
class SafetyConfig:
    """Safety limits (each one named, unit-suffixed).

    Attributes
    ----------
    watchdog_ms : float
        No fresh valid remote sample for this long -> safe state.
    ramp_ms : float
        Time over which remote signals are ramped out (safe state) and back in
        (recovery); never a step.
    max_velocity_m_s, max_position_m : float
        Device readings beyond these are out of range -> safe state.
    max_remote_abs : float
        Remote channel values beyond this magnitude are rejected.
    recover_samples : int
        Consecutive valid device readings needed to leave a device fault.
    on_delay_rate : str
        What to do when the measured delay rate exceeds ``eps``:
        ``warn`` (event only), ``refuse`` (stop the run) or ``safe`` (safe state).
    max_reference_speed_m_s : float
        ARC slave site: the object reference input never moves faster than this
        (object scale), so a recovery after a stale master position blends the
        new position in without a jump.
    """

    watchdog_ms: float = 100.0
    ramp_ms: float = 20.0
    max_velocity_m_s: float = 5.0
    max_position_m: float = 1.0
    max_remote_abs: float = 1000.0
    recover_samples: int = 50
    on_delay_rate: str = "warn"
    max_reference_speed_m_s: float = 0.5


@dataclass(frozen=True)
class MonitorConfig:
    """Live monitoring and records.

    Attributes
    ----------
    rerun : str
        ``off``, ``save`` (write run.rrd), ``spawn`` (a viewer), ``connect``
        (to ``url``) or ``serve`` (a gRPC server bound to ``bind``).
    url : str
        Viewer URL for ``connect``.
    bind : str
        Address ``serve`` binds (127.0.0.1 unless configured).
    port : int
        Port ``serve`` listens on.
    batch_ms : float
        The monitor thread sends a batch this often.
    record : bool
        Write the per-step records (records.arrow, streamed during the run) the audit reads.
    ping_hz : float
        Clock-offset pings per second.
    """

    rerun: str = "save"
    url: str = "rerun+http://127.0.0.1:9876/proxy"
    bind: str = "127.0.0.1"
    port: int = 9876
    batch_ms: float = 200.0
    record: bool = True
    ping_hz: float = 5.0


@dataclass(frozen=True)
class SiteConfig:
    """One site's whole configuration (see the module docstring).

    Attributes
    ----------
    role : str
        ``master`` or ``slave``.
    session : int
        Session id carried in every frame; both sites must agree.
    loop, controller, safety, monitor : the sections above
    devices : tuple of DeviceConfig
        One per local port, ordered by port index.
    link : mapping
        The ``[link]`` table, handed to ``links.make_link``.
    delay : mapping or None
        The emulated delay profile applied to received samples (``[delay.forward]``
        on the slave site, ``[delay.backward]`` on the master site); None for none.
    out_dir : Path
        Where stats.json, records.arrow and run.rrd go.
    control_socket : Path
        The unix socket ``hapbridge stop`` talks to.
    source : Path or None
        The file it was read from.
    out_dir_key : str
        Where ``out_dir`` came from, for messages: ``out_dir`` or ``--out``.
    plant : PlantConfig or None
        The ARC slave site's simulated team (no devices then).
    """

    role: str
    session: int
    loop: LoopConfig
    controller: ControllerConfig | ArcControllerConfig
    safety: SafetyConfig
    monitor: MonitorConfig
    devices: tuple[DeviceConfig, ...]
    link: Mapping[str, Any]
    delay: Mapping[str, Any] | None
    out_dir: Path
    control_socket: Path
    source: Path | None = None
    out_dir_key: str = "out_dir"
    plant: PlantConfig | None = None

    @property
    def channel(self) -> str:
        """``"tdpc"`` or ``"arc"``."""
        return self.controller.channel

    @property
    def n_local(self) -> int:
        """Local ports: one per device, or one for the slave site's plant."""
        return len(self.devices) if self.plant is None else 1


def load_site_config(path: str | Path, *, overrides: Mapping[str, Any] | None = None) -> SiteConfig:
    """Read and validate a site config file.

    Parameters
    ----------
    path : str or Path
    overrides : mapping, optional
        ``out_dir`` and ``duration_s`` from the command line (flags only override).

    Raises
    ------
    ConfigError
        Naming the key, the value and the rule.
    """
    p = Path(path)
    return parse_site_config(load_toml(p, key="--config"), source=p, overrides=overrides)


def parse_site_config(data: Mapping[str, Any], *, source: Path | None = None,
                      overrides: Mapping[str, Any] | None = None) -> SiteConfig:
    """Validate a parsed TOML document into a :class:`SiteConfig` (see :func:`load_site_config`)."""
    overrides = dict(overrides or {})
    root = Table(data)
    version = root.integer("version")
    if version != CONFIG_VERSION:
        raise ConfigError("version", version, f"must be {CONFIG_VERSION} (this build reads site config version {CONFIG_VERSION})")
    role = root.string("role", choices=ROLES)
    session = root.integer("session", minimum=0, maximum=2**32 - 1)
    base_dir = source.parent.resolve() if source is not None else Path.cwd()

    loop = _parse_loop(root.table("loop", required=False))
    if overrides.get("duration_s") is not None:
        loop = dataclasses.replace(loop, duration_s=check_duration("--duration", overrides["duration_s"]))

    ct = root.table("controller")
    arc = ct.raw("mode", ControllerConfig.mode) in ARC_MODES
    plant = None
    if arc and role == "slave":
        plant = _parse_plant(root)
        if root.has("devices"):
            raise ConfigError("devices", root.raw("devices"), 'an ARC slave site drives its [plant] (kind = "mobile-team"), '
                              "not haptic devices: remove [[devices]]")
        devices = []
    else:
        if root.has("plant"):
            raise ConfigError("plant", root.raw("plant"), "a mobile-team plant belongs to the slave site of an ARC "
                              'channel (role = "slave", [controller] mode = "arc")')
        dev_list = root.raw("devices", required=True)
        if not isinstance(dev_list, list) or not dev_list:
            raise ConfigError("devices", dev_list, "must be a non-empty array of tables ([[devices]])")
        devices = [_parse_device(d, i, base_dir, arc=arc) for i, d in enumerate(dev_list)]
        if arc and len(devices) != 1:
            raise ConfigError("devices", [d.name for d in devices], "an ARC master site has exactly one device (the "
                              "master, on two named axes)")
        ports = sorted(d.port for d in devices)
        if ports != list(range(len(devices))):
            raise ConfigError("devices.port", [d.port for d in devices], f"ports must be exactly 0..{len(devices) - 1}, each once")
        names = [d.name for d in devices]
        if len(set(names)) != len(names):
            raise ConfigError("devices.name", names, "device names must be unique")
        devices.sort(key=lambda d: d.port)

    if arc:
        controller = _parse_arc_controller(ct, role, plant)
    else:
        controller = _parse_controller(ct, role, len(devices))

    link = _parse_link(root, base_dir)

    delay_t = root.table("delay", required=False)
    wanted = "backward" if role == "master" else "forward"
    other = "forward" if role == "master" else "backward"
    delay = delay_t.raw(wanted, None)
    if delay_t.has(other):
        delay_t.raw(other)
        raise ConfigError(f"delay.{other}", delay_t.data[other],
                          f"a {role} site receives only the {wanted} direction; emulated delay is applied at the receiver, "
                          f"so put [delay.{other}] in the other site's config")
    delay_t.reject_unknown()
    if delay is not None:
        if not isinstance(delay, Mapping) or "kind" not in delay:
            raise ConfigError(f"delay.{wanted}", delay, "must be a table with kind (none, constant, sines, trace)")
        delay = dict(delay)
        if delay.get("kind") == "none":
            delay = None
        elif delay.get("kind") == "trace" and "file" in delay and not Path(delay["file"]).is_absolute():
            delay["file"] = str((base_dir / delay["file"]).resolve())
    safety = _parse_safety(root.table("safety", required=False))
    monitor = _parse_monitor(root.table("monitor", required=False))

    out_file = root.string("out_dir", f"out/{role}")   # read first: a key the file sets is known even when overridden
    out_raw = overrides.get("out_dir") or out_file
    out_dir = Path(out_raw)
    if not out_dir.is_absolute() and overrides.get("out_dir") is None:
        out_dir = (Path.cwd() / out_dir)
    sock_file = root.string("control_socket", "")
    sock_raw = overrides.get("control_socket") or sock_file
    control_socket = Path(sock_raw) if sock_raw else out_dir / "control.sock"
    if len(str(control_socket)) > 100:
        raise ConfigError("control_socket", str(control_socket), "unix socket paths must be shorter than 100 characters")
    root.reject_unknown()

    if delay is not None:
        # Build it once here so a bad profile is refused before any device opens.
        make_delay_profile(delay, key=f"delay.{wanted}")

    return SiteConfig(
        role=role, session=session, loop=loop, controller=controller, safety=safety, monitor=monitor,
        devices=tuple(devices), link=dict(link), delay=delay, out_dir=out_dir,
        control_socket=control_socket, source=source,
        out_dir_key="--out" if overrides.get("out_dir") else "out_dir", plant=plant,
    )


def _parse_link(root: Table, base_dir: Path) -> dict:
    """``[link]`` (checked by the link's own ``from_config``), its files relative to the config's folder."""
    link = root.raw("link", required=True)
    if not isinstance(link, Mapping):
        raise ConfigError("link", link, "must be a table (see hapbridge.bridge.net.links)")
    link = {"kind": DEFAULT_LINK, **link}
    if isinstance(link.get("tls"), Mapping):
        tls = dict(link["tls"])
        for k in LINK_TLS_FILES:
            v = tls.get(k)
            if isinstance(v, str) and v:
                q = Path(v).expanduser()
                tls[k] = str(q if q.is_absolute() else (base_dir / q).resolve())
        link["tls"] = tls
    if isinstance(link.get("psk_file"), str) and link["psk_file"]:
        q = Path(link["psk_file"]).expanduser()
        link["psk_file"] = str(q if q.is_absolute() else (base_dir / q).resolve())
    return link


def make_delay_profile(table: Mapping[str, Any], *, key: str):
    """Build an emulated delay profile (a callable ``profile(t_s) -> delay_s`` with
    ``max_rate()``) from its table, with :mod:`hapbridge.bridge.delay`."""
    from hapbridge.bridge import delay as delay_mod

    return delay_mod.make_profile(dict(table), key=key)


def _parse_loop(t: Table) -> LoopConfig:
    d = LoopConfig
    rate = t.number("rate_hz", d.rate_hz, positive=True)
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise ConfigError(t.key("rate_hz"), rate, f"must be {MIN_RATE_HZ:g} .. {MAX_RATE_HZ:g} Hz (a haptic loop; "
                                                  "below 100 Hz a period is longer than the watchdog and the ramps)")
    spin = t.number("spin_us", nonneg=True) if t.has("spin_us") else None
    if spin is not None and spin * 1e-6 >= 1.0 / rate:
        raise ConfigError(t.key("spin_us"), spin, f"must be shorter than one period ({1e6 / rate:.0f} us)")
    prio = t.integer("priority", d.priority, minimum=0, maximum=99)
    cpu = t.integer("cpu", d.cpu, minimum=-1, maximum=4095)
    dur = check_duration(t.key("duration_s"), t.raw("duration_s", d.duration_s))
    wait = t.number("wait_peer_s", d.wait_peer_s, nonneg=True, le=3600.0)
    stall = t.integer("stall_periods", d.stall_periods, minimum=2, maximum=1000)
    max_step = t.integer("max_step_periods", d.max_step_periods, minimum=1, maximum=stall)
    t.reject_unknown()
    return LoopConfig(rate, spin, prio, cpu, dur, wait, stall, max_step)


MIN_RATE_HZ, MAX_RATE_HZ = 100.0, 20000.0
"""The loop rates a site accepts."""
MAX_DURATION_S = 30 * 86400.0
"""The longest run a site accepts (0 = until stopped)."""


def check_duration(key: str, value: Any) -> float:
    """A run duration in seconds: a finite number, 0 (until stopped) .. 30 days."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(key, value, "must be a finite number of seconds")
    if not 0 <= value <= MAX_DURATION_S:
        raise ConfigError(key, value, f"must be 0 (until stopped) .. {MAX_DURATION_S:g} s (30 days)")
    return float(value)


def _parse_controller(t: Table, role: str, n_local: int) -> ControllerConfig:
    d = ControllerConfig
    mode = t.string("mode", d.mode, choices=MODES)
    t.refuse_old("accept_aggregate", f'{t.path}.weights_condition = "aggregate"')
    t.refuse_old("delay_rate_bound", f"{t.path}.eps")
    eps = tdpc.check_eps(t.key("eps"), t.raw("eps", d.eps))
    n_s, n_m = weight_shapes(t, role, n_local)
    alpha_v = t.matrix("alpha_v", n_s, n_m, what="n_s rows (slaves) x n_m columns (masters)")
    alpha_f = t.matrix("alpha_f", n_m, n_s, what="n_m rows (masters) x n_s columns (slaves), the transpose shape of alpha_v")
    for name, a in (("alpha_v", alpha_v), ("alpha_f", alpha_f)):
        if (a < 0).any():
            raise ConfigError(t.key(name), a.tolist(), "weights must be >= 0")
    n_expected = n_m if role == "master" else n_s
    if n_local != n_expected:
        raise ConfigError("devices", n_local, f"a {role} site with alpha_v of shape {n_s}x{n_m} needs {n_expected} "
                                              f"devices (one [[devices]] per {role} port), {n_local} listed; or "
                                              f"change alpha_v and alpha_f")
    n_remote = n_s if role == "master" else n_m
    b = tuple(t.per_item("b_ns_per_m", n_local, tdpc.B_NS_PER_M, positive=True))
    b_remote = tuple(t.per_item("b_remote_ns_per_m", n_remote, b[0] if len(set(b)) == 1 else tdpc.B_NS_PER_M,
                                positive=True))
    p = tuple(t.per_item("p_n_per_m", n_s, tdpc.P_N_PER_M, nonneg=True))
    dd = tuple(t.per_item("d_ns_per_m", n_s, tdpc.D_NS_PER_M, nonneg=True))
    condition = t.string("weights_condition", d.weights_condition, choices=WEIGHT_CONDITIONS)
    t.reject_unknown()
    cfg = ControllerConfig(alpha_v, alpha_f, b, b_remote, mode, eps, p, dd, condition)
    check_controller_weights(cfg, role, key=t.path)
    return cfg


def weight_shapes(t: Table, role: str, n_local: int) -> tuple[int, int]:
    """``(n_s, n_m)`` of ``alpha_v`` (n_s x n_m) and ``alpha_f`` (n_m x n_s), naming the
    matrix that is wrong.

    When the two disagree, this site's devices (one per local port: n_m on a master
    site, n_s on a slave site) decide which one is wrong, and the message says what it
    must be for the devices listed; when both fit the devices and disagree on the other
    site's ports, both are named.
    """
    av, af = t.raw("alpha_v", required=True), t.raw("alpha_f", required=True)
    sv, sf = matrix_shape(av), matrix_shape(af)
    for name, v, shape, what in (("alpha_v", av, sv, "n_s rows (one per slave) x n_m columns (one per master)"),
                                 ("alpha_f", af, sf, "n_m rows (one per master) x n_s columns (one per slave)")):
        if shape is None:
            raise ConfigError(t.key(name), v, f"must be a matrix of {what}: a list of equally long lists of numbers")
    if sv == (sf[1], sf[0]):
        return sv  # consistent: the device count is checked against them next
    listed = f"this {role} site lists {n_local} device(s), one per {role} port"
    local_v, local_f = (sv[1], sf[0]) if role == "master" else (sv[0], sf[1])
    it = "; it is {} x {}"
    if local_f == n_local and local_v != n_local:
        raise ConfigError(t.key("alpha_v"), av, f"must be {sf[1]} rows (slaves) x {sf[0]} columns (masters), the "
                          f"transpose shape of alpha_f ({sf[0]} x {sf[1]}; {listed})" + it.format(*sv))
    if local_v == n_local and local_f != n_local:
        raise ConfigError(t.key("alpha_f"), af, f"must be {sv[1]} rows (masters) x {sv[0]} columns (slaves), the "
                          f"transpose shape of alpha_v ({sv[0]} x {sv[1]}; {listed})" + it.format(*sf))
    if local_v != n_local:
        axis = "columns (one per master)" if role == "master" else "rows (one per slave)"
        raise ConfigError(t.key("alpha_v"), av, f"must have {n_local} {axis} ({listed})" + it.format(*sv))
    other, count_v, count_f = (("slaves", sv[0], sf[1]) if role == "master" else ("masters", sv[1], sf[0]))
    raise ConfigError(t.key("alpha_f"), af, f"gives {count_f} {other} but alpha_v ({sv[0]} x {sv[1]}) gives "
                      f"{count_v}: both must count the other site's ports alike (alpha_v n_s x n_m, alpha_f n_m x "
                      f"n_s)" + it.format(*sf))


TDPC_KEYS = ("alpha_v", "alpha_f", "b_ns_per_m", "b_remote_ns_per_m", "eps", "p_n_per_m", "d_ns_per_m",
             "weights_condition")
"""``[controller]`` keys of the TDPC channel (refused with ``mode = "arc"``)."""


def _parse_arc_controller(t: Table, role: str, plant: PlantConfig | None) -> ArcControllerConfig:
    """``[controller]`` with ``mode = "arc"``: the chapter-7 tables of this site (see the module docstring)."""
    from hapbridge.control.arc import settings

    mode = t.string("mode", choices=ARC_MODES)
    for k in TDPC_KEYS:
        if t.has(k):
            raise ConfigError(t.key(k), t.raw(k), 'is a TDPC key: mode = "arc" runs chapter 7\'s control (k_m, k_f '
                              "and the [controller.target|master|estimator|slave|bases] tables)")
    mine, theirs = ((settings.MASTER_TABLES, settings.SLAVE_TABLES) if role == "master"
                    else (settings.SLAVE_TABLES, settings.MASTER_TABLES))
    for k in theirs:
        if t.has(k):
            other = "slave" if role == "master" else "master"
            raise ConfigError(t.key(k), t.raw(k), f"belongs to the {other} site's config (the {k} law runs there)")
    k_m, k_f = settings.parse_gains(t)
    if role == "master":
        cfg = ArcControllerConfig(k_m, k_f, target=settings.parse_target(t), master=settings.parse_master(t), mode=mode)
    else:
        n = plant.team.n_robots
        cfg = ArcControllerConfig(k_m, k_f, estimator=settings.parse_estimator(t), slave=settings.parse_slave(t, n),
                                  bases=settings.parse_bases(t, n), mode=mode)
    t.reject_unknown()
    return cfg


def _parse_plant(root: Table) -> PlantConfig:
    """``[plant]`` of an ARC slave site: ``kind = "mobile-team"`` and the team's tables under it."""
    from hapbridge import extras

    extras.require("mobile", "an ARC slave site's mobile-team plant")
    from hapbridge.sim_devices.mobile.team_setup import parse_team

    pt = root.table("plant")
    pt.string("kind", choices=["mobile-team"])
    d = PlantConfig
    substeps = pt.integer("substeps", d.substeps, minimum=1, maximum=20)
    beta = pt.number("drift_beta", d.drift_beta, nonneg=True, le=1.0)
    team = parse_team(pt)
    pt.reject_unknown()
    return PlantConfig(team, substeps, beta)


def check_controller_weights(cfg: ControllerConfig, role: str, *, key: str = "controller") -> list[str]:
    """Check the weights per port (docs/tdpc.md) under ``cfg.weights_condition``.

    Returns the warnings (empty when the per-port test passes); raises
    :class:`ConfigError` naming ``<key>.alpha_f`` or ``<key>.alpha_v`` when refused.
    """
    b_m = cfg.b_ns_per_m if role == "master" else cfg.b_remote_ns_per_m
    b_s = cfg.b_remote_ns_per_m if role == "master" else cfg.b_ns_per_m
    warning = check_weights(cfg.alpha_v, cfg.alpha_f, list(b_m), list(b_s)).enforce(cfg.weights_condition, key=key)
    return [warning] if warning else []


def _parse_device(d: Any, i: int, base_dir: Path, *, arc: bool = False) -> DeviceConfig:
    t = Table(d, f"devices[{i}]")
    d = DeviceConfig
    name = t.string("name", f"device{i}")
    if not name.strip():
        raise ConfigError(t.key("name"), name, "must not be empty (it names the device in every message)")
    type_name = t.string("type")
    port = t.integer("port", 0 if arc else ..., minimum=0)
    axes = signs = None
    if arc:
        for k in ("axis", "sign"):
            if t.has(k):
                raise ConfigError(t.key(k), t.raw(k), f'the ARC master uses two axes: give axes = [a, b] and signs = [+-1, +-1] '
                                  f"instead of {k}")
        raw = t.raw("axes", [0, 1])
        if not (isinstance(raw, list) and len(raw) == 2 and raw[0] != raw[1]
                and all(isinstance(a, int) and not isinstance(a, bool) and 0 <= a <= 2 for a in raw)):
            raise ConfigError(t.key("axes"), raw, "must be two different device axes in 0..2")
        axes = tuple(raw)
        signs = tuple(t.vector("signs", 2, [1.0, 1.0]))
        if any(x not in (1.0, -1.0) for x in signs):
            raise ConfigError(t.key("signs"), list(signs), "must be two of 1 or -1")
        axis, sign = axes[0], signs[0]
    else:
        for k in ("axes", "signs"):
            if t.has(k):
                raise ConfigError(t.key(k), t.raw(k), "a TDPC port uses one axis: give axis and sign")
        axis = t.integer("axis", d.axis, minimum=0, maximum=2)
        sign = t.number("sign", d.sign)
        if sign not in (1.0, -1.0):
            raise ConfigError(t.key("sign"), sign, "must be 1 or -1")
    max_force = t.number("max_force_n", d.max_force_n, positive=True)
    step = t.number("max_force_step_n", positive=True) if t.has("max_force_step_n") else None
    k_hold = t.number("hold_stiffness_n_per_m", d.hold_stiffness_n_per_m, nonneg=True)
    b_hold = t.number("hold_damping_ns_per_m", d.hold_damping_ns_per_m, nonneg=True)
    options = t.raw("options", {})
    if not isinstance(options, Mapping):
        raise ConfigError(t.key("options"), options, "must be a table")
    t.reject_unknown()
    return DeviceConfig(name, type_name, port, axis, sign, max_force, step, k_hold, b_hold,
                        resolve_option_paths(options, base_dir), axes, signs)


def is_path_key(key: str) -> bool:
    """True for an option key that holds a path: ``file``, ``*_file`` or ``*_path``."""
    return key == "file" or key.endswith("_file") or key.endswith("_path")


def resolve_option_paths(options: Any, base_dir: Path) -> Any:
    """A copy of ``options`` with every relative path made relative to ``base_dir``.

    Path keys are those of :func:`is_path_key`, at any depth (tables and arrays
    of tables); only string values are touched (anything else is left for the
    device to refuse, naming the key). ``~`` is expanded first.

    Parameters
    ----------
    options : mapping, list or scalar
    base_dir : Path
        The config file's folder.
    """
    if isinstance(options, Mapping):
        out = {}
        for k, v in options.items():
            if isinstance(k, str) and is_path_key(k) and isinstance(v, str) and v:
                p = Path(v).expanduser()
                out[k] = str(p if p.is_absolute() else (base_dir / p).resolve())
            else:
                out[k] = resolve_option_paths(v, base_dir)
        return out
    if isinstance(options, list):
        return [resolve_option_paths(v, base_dir) for v in options]
    return options


MAX_SAFETY_MS = 60_000.0
"""The longest watchdog or ramp a site accepts (ms): a minute without a sample, or to ramp a
force, is no safety rule any more (and a larger value would overflow the loop's ns clock)."""


def _parse_safety(t: Table) -> SafetyConfig:
    d = SafetyConfig
    s = SafetyConfig(
        watchdog_ms=t.number("watchdog_ms", d.watchdog_ms, positive=True, le=MAX_SAFETY_MS),
        ramp_ms=t.number("ramp_ms", d.ramp_ms, positive=True, le=MAX_SAFETY_MS),
        max_velocity_m_s=t.number("max_velocity_m_s", d.max_velocity_m_s, positive=True),
        max_position_m=t.number("max_position_m", d.max_position_m, positive=True),
        max_remote_abs=t.number("max_remote_abs", d.max_remote_abs, positive=True),
        recover_samples=t.integer("recover_samples", d.recover_samples, minimum=1),
        on_delay_rate=t.string("on_delay_rate", d.on_delay_rate, choices=DELAY_RATE_ACTIONS),
        max_reference_speed_m_s=t.number("max_reference_speed_m_s", d.max_reference_speed_m_s, positive=True),
    )
    t.reject_unknown()
    return s


def _parse_monitor(t: Table) -> MonitorConfig:
    d = MonitorConfig
    m = MonitorConfig(
        rerun=t.string("rerun", d.rerun, choices=RERUN_SINKS),
        url=t.string("url", d.url),
        bind=t.string("bind", d.bind),
        port=t.integer("port", d.port, minimum=1, maximum=65535),
        batch_ms=t.number("batch_ms", d.batch_ms, positive=True),
        record=t.boolean("record", d.record),
        ping_hz=t.number("ping_hz", d.ping_hz, positive=True, le=100.0),
    )
    t.reject_unknown()
    return m
