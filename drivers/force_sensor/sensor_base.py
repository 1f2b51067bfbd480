"""What the serial and CAN force-sensor DAQs share: a reader thread that
decodes into a preallocated latest-value slot, calibration, tare, and the
staleness and sanity rules.

A force sensor is a :class:`~hapbridge.drivers.base.HapticDevice` with
``sensed_dof = actuated_dof = 0`` and ``has_force_sensor = True``. Its samples
carry ``force_n`` of shape (3,): the calibrated channel forces put on the x, y,
z axes of the sensor frame (see :mod:`.calibration`); ``position_m`` and
``velocity_m_s`` have shape (0,). ``command_force`` accepts only a zero-length
array (the interface's rule for ``actuated_dof = 0``) and does nothing.

Rules of :meth:`read` (never a silent zero force):

- no frame since open, or no *new* sequence number on some channel for longer
  than ``stale_ms`` (frozen or unplugged-but-silent stream):
  :class:`DeviceTimeoutError`;
- the transport failed (port closed, USB gone, bus error):
  :class:`DeviceDisconnectedError`, on this and every later call;
- a channel saturated (status bit, or ``|counts| >= saturation_counts``):
  :class:`DeviceSaturatedError` (a :class:`DeviceDataError`); the ADC reports a fault: :class:`DeviceFaultError`;
- no new frame since the previous ``read()`` but within ``stale_ms``: the
  newest value with :attr:`Status.STALE` set.

``timestamp_ns`` is the host's monotonic time when the newest frame arrived
(the device clock is used only for the low-pass ``dt``).
"""

from __future__ import annotations

import inspect
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from hapbridge.drivers.base import Clock, DeviceSpec, DeviceState, HapticDevice, Sample, Status, monotonic_ns
from hapbridge.drivers.force_sensor.calibration import (
    Calibration,
    ChannelLowPass,
    default_calibration,
    load_calibration,
)
from hapbridge.errors import (
    ConfigError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceFaultError,
    DeviceSaturatedError,
    DeviceStateError,
    DeviceTimeoutError,
)
from hapbridge.validate import check_integer, check_number

STATUS_SATURATED = 0x01
STATUS_ADC_FAULT = 0x02

_EMPTY = np.zeros(0)


def resolve_calibration(options: dict[str, Any], *, base_dir: Path | None = None, key: str = "device") -> Calibration | None:
    """Pop ``calibration`` (a table) or ``calibration_file`` (a path) from ``options``."""
    table = options.pop("calibration", None)
    path = options.pop("calibration_file", None)
    if table is not None and path is not None:
        raise ConfigError(f"{key}.calibration_file", path, "give a calibration table or a calibration_file, not both")
    if isinstance(table, Calibration):
        return table
    if table is not None:
        return Calibration.from_table(table, key=f"{key}.calibration")
    if path is not None:
        if not isinstance(path, (str, Path)):
            raise ConfigError(f"{key}.calibration_file", path, "must be a path")
        p = Path(path)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return load_calibration(p)
    return None


class StreamingForceSensor(HapticDevice):
    """Base of the streaming DAQ drivers (see the module docstring).

    Parameters
    ----------
    n_channels : int
        Strain-gauge channels.
    calibration : Calibration, optional
        Default: raw counts as newtons (for probing and calibrating only).
    rate_hz : float
        Nominal frame rate (the spec's ``nominal_rate_hz``; the low-pass ``dt``
        of a channel's first frame).
    stale_ms : float
        A channel with no new sequence number for longer is an error.
    open_timeout_s : float
        ``open()`` waits this long for every channel's first frame.
    saturation_counts : int
        ``|counts| >= saturation_counts`` is saturation (default the 24-bit limit).
    raw_counts : bool
        Without a calibration, read raw counts as newtons (scale 1, no offset):
        only for probing and calibrating. Without a calibration and without
        this flag the device refuses to be built, so an uncalibrated sensor
        can never feed counts to a control loop as if they were newtons.
    model : str
    """

    type_name: ClassVar[str] = ""
    timestamp_bits: ClassVar[int] = 32
    poll_timeout_s: ClassVar[float] = 0.02

    def __init__(self, *, n_channels: int, calibration: Calibration | None = None, rate_hz: float = 1000.0,
                 stale_ms: float = 20.0, open_timeout_s: float = 1.0, saturation_counts: int = (1 << 23) - 1,
                 raw_counts: bool = False, model: str = "FUTEK LLB-130 via DAQ") -> None:
        super().__init__()
        key = f"device({self.type_name})"
        check_integer(f"{key}.n_channels", n_channels, minimum=1, maximum=8)
        for name, v in (("rate_hz", rate_hz), ("stale_ms", stale_ms), ("open_timeout_s", open_timeout_s)):
            check_number(f"{key}.{name}", v, positive=True)
        check_integer(f"{key}.saturation_counts", saturation_counts, minimum=1)
        if calibration is None and not raw_counts:
            raise ConfigError(f"{key}.calibration", None,
                              "is required: give a calibration table or calibration_file "
                              "(or raw_counts = true to read raw counts as newtons, for probing only)")
        cal = calibration if calibration is not None else default_calibration(n_channels)
        if cal.n_channels != n_channels:
            raise ConfigError(f"{key}.calibration.channels", cal.n_channels,
                              f"the calibration has {cal.n_channels} channels but n_channels = {n_channels}")
        self.n_channels = n_channels
        self.rate_hz = float(rate_hz)
        self.stale_ns = int(stale_ms * 1e6)
        self.open_timeout_s = float(open_timeout_s)
        self.saturation_counts = saturation_counts
        self.spec = DeviceSpec(
            model=model, manufacturer="FUTEK (load cell) / lab DAQ", sensed_dof=0, actuated_dof=0,
            max_force_n=0.0, max_stiffness_n_per_m=0.0, max_damping_ns_per_m=0.0, workspace_radius_m=0.0,
            nominal_rate_hz=self.rate_hz, has_force_sensor=True,
        )
        self._cal = cal
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # the latest-value slot (preallocated; written by the reader thread)
        n = n_channels
        self._raw = np.zeros(n)
        self._chan_f = np.zeros(n)
        self._rx_ns = np.zeros(n, dtype=np.int64)
        self._dev_t = [None] * n  # type: list[int | None]
        self._last_dev_seq = [None] * n  # type: list[int | None]
        self._chan_status = np.zeros(n, dtype=np.int64)
        self._seen = np.zeros(n, dtype=bool)
        self._filter = ChannelLowPass(cal.cutoff_hz, n)
        self._new_frames = 0
        self._frames_at_read = 0
        self._fault: DeviceError | None = None
        self._first = threading.Event()
        self.frame_seq: int | None = None
        """Device sequence number of channel 0's frame in the newest sample."""
        # raw-count collection for tare / calibration runs
        self._collect: np.ndarray | None = None
        self._collect_fill = np.zeros(n, dtype=np.int64)
        self._collect_done = threading.Event()

    # --- construction -------------------------------------------------------------

    @classmethod
    def from_config(cls, options: Mapping[str, Any], *, clock: Clock | None = None,
                    base_dir: Path | None = None) -> "StreamingForceSensor":
        """Build from a config table; ``calibration`` is a table or ``calibration_file`` a path.

        ``clock`` is not used: a DAQ streams in real time.
        """
        opts = dict(options)
        cal = resolve_calibration(opts, base_dir=base_dir, key=f"device({cls.type_name})")
        if cal is not None:
            opts["calibration"] = cal
            if "n_channels" in inspect.signature(cls.__init__).parameters:
                opts.setdefault("n_channels", cal.n_channels)
        return super().from_config(opts)

    # --- calibration ----------------------------------------------------------------

    @property
    def calibration(self) -> Calibration:
        return self._cal

    @calibration.setter
    def calibration(self, cal: Calibration) -> None:
        if cal.n_channels != self.n_channels:
            raise ConfigError("calibration.channels", cal.n_channels, f"must have {self.n_channels} channels")
        with self._lock:
            self._cal = cal
            self._filter = ChannelLowPass(cal.cutoff_hz, self.n_channels)
            self._chan_f[:] = cal.channel_forces(self._raw)

    def collect_counts(self, n_samples: int, timeout_s: float | None = None) -> np.ndarray:
        """Raw counts of the next ``n_samples`` new frames per channel.

        Returns
        -------
        ndarray, shape (n_samples, n_channels)

        Raises
        ------
        DeviceTimeoutError
            When they do not arrive within ``timeout_s`` (default: twice the
            nominal time plus one second).
        """
        check_integer("tare_samples", n_samples, minimum=1)
        if self._state is DeviceState.CLOSED:
            raise DeviceStateError("collect_counts() on a closed device")
        if timeout_s is None:
            timeout_s = 2.0 * n_samples / self.rate_hz + 1.0
        buf = np.zeros((n_samples, self.n_channels))
        with self._lock:
            self._collect_fill[:] = 0
            self._collect_done.clear()
            self._collect = buf
        ok = self._collect_done.wait(timeout_s)
        with self._lock:
            self._collect = None
            fault = self._fault
        if fault is not None:
            raise fault
        if not ok:
            raise DeviceTimeoutError(f"{self.type_name}: {n_samples} samples did not arrive within {timeout_s:.2f} s")
        return buf

    def tare(self, n_samples: int = 200, timeout_s: float | None = None) -> np.ndarray:
        """Set every channel's offset to its mean over ``n_samples`` frames at rest.

        Returns
        -------
        ndarray, shape (n_channels,)
            The new offsets (counts).
        """
        counts = self.collect_counts(n_samples, timeout_s)
        offsets = counts.mean(axis=0)
        self.calibration = self._cal.with_offsets(offsets)
        return offsets

    def calibrate(self) -> None:
        """Tare (the sensor must be at rest, unloaded)."""
        self.tare()

    # --- the reader thread's side -------------------------------------------------

    def _ingest_locked(self, c: int, counts: int, seq: int, dev_t_us: int, status: int, now_ns: int) -> None:
        """Store one channel's new reading; the caller holds ``self._lock``."""
        if self._last_dev_seq[c] == seq:
            return  # the same conversion again: not new data (frozen firmware repeats)
        self._last_dev_seq[c] = seq
        last_t = self._dev_t[c]
        if last_t is None:
            dt_s = 1.0 / self.rate_hz
        else:
            dt_s = ((dev_t_us - last_t) & ((1 << self.timestamp_bits) - 1)) * 1e-6
        self._dev_t[c] = dev_t_us
        self._raw[c] = counts
        self._chan_f[c] = self._filter.step(c, self._cal.channel_force(c, counts), dt_s)
        if abs(counts) >= self.saturation_counts:
            status |= STATUS_SATURATED
        self._chan_status[c] = status
        self._rx_ns[c] = now_ns
        self._seen[c] = True
        self._new_frames += 1
        buf = self._collect
        if buf is not None:
            k = self._collect_fill[c]
            if k < buf.shape[0]:
                buf[k, c] = counts
                self._collect_fill[c] = k + 1
                if (self._collect_fill >= buf.shape[0]).all():
                    self._collect_done.set()
        if not self._first.is_set() and self._seen.all():
            self._first.set()

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                self._poll()
            except DeviceError as exc:
                err: DeviceError = exc
            except Exception as exc:  # the transport's own exception types
                err = DeviceDisconnectedError(f"{self.type_name}: reader stopped: {type(exc).__name__}: {exc}")
            else:
                continue
            if self._stop.is_set():
                return
            with self._lock:
                self._fault = err
            self._first.set()
            self._collect_done.set()
            return

    # --- transport hooks (subclasses) ----------------------------------------------

    def _connect(self) -> None:
        raise NotImplementedError

    def _disconnect(self) -> None:
        raise NotImplementedError

    def _poll(self) -> None:
        """Wait up to ``poll_timeout_s`` for bytes or frames and ingest them."""
        raise NotImplementedError

    def transport_stats(self) -> dict[str, int]:
        return {}

    # --- HapticDevice hooks -----------------------------------------------------------

    def _reset_slot(self) -> None:
        self._raw[:] = 0.0
        self._chan_f[:] = 0.0
        self._rx_ns[:] = 0
        self._dev_t = [None] * self.n_channels
        self._last_dev_seq = [None] * self.n_channels
        self._chan_status[:] = 0
        self._seen[:] = False
        self._filter.reset()
        self._new_frames = self._frames_at_read = 0
        self._fault = None
        self._first.clear()

    def _open(self) -> None:
        self._reset_slot()
        self._stop.clear()
        self._connect()
        self._thread = threading.Thread(target=self._reader, name=f"{self.type_name}-reader", daemon=True)
        self._thread.start()
        if not self._first.wait(self.open_timeout_s):
            missing = [c for c in range(self.n_channels) if not self._seen[c]]
            raise DeviceTimeoutError(
                f"{self.type_name}: no frames on channel(s) {missing} within open_timeout_s = {self.open_timeout_s} s "
                f"(is the DAQ streaming, and n_channels / ids right?); transport: {self.transport_stats()}"
            )
        with self._lock:
            fault = self._fault
        if fault is not None:
            raise fault

    def _close(self) -> None:
        self._stop.set()
        try:
            self._disconnect()
        finally:
            t = self._thread
            if t is not None and t is not threading.current_thread():
                t.join(timeout=1.0)
            self._thread = None

    def _read(self) -> Sample:
        now = monotonic_ns()
        with self._lock:
            if self._fault is not None:
                raise self._fault
            if not self._seen.all():
                raise DeviceTimeoutError(f"{self.type_name}: no frame yet on channel(s) "
                                         f"{[c for c in range(self.n_channels) if not self._seen[c]]}")
            age_ns = now - self._rx_ns
            worst = int(np.argmax(age_ns))
            if age_ns[worst] > self.stale_ns:
                raise DeviceTimeoutError(
                    f"{self.type_name}: channel {worst} sent no new frame for {age_ns[worst] * 1e-6:.1f} ms "
                    f"(stale_ms = {self.stale_ns * 1e-6:g}): stream frozen or device gone"
                )
            st = self._chan_status
            if (st & STATUS_ADC_FAULT).any():
                raise DeviceFaultError(f"{self.type_name}: ADC reports a fault on channel(s) "
                                       f"{np.flatnonzero(st & STATUS_ADC_FAULT).tolist()}")
            if (st & STATUS_SATURATED).any():
                sat = np.flatnonzero(st & STATUS_SATURATED).tolist()
                raise DeviceSaturatedError(f"{self.type_name}: channel(s) {sat} saturated (counts "
                                      f"{self._raw[sat].tolist()}); the load is beyond the ADC range")
            force = self._cal.force_n(self._chan_f)
            fresh = self._new_frames != self._frames_at_read
            self._frames_at_read = self._new_frames
            ts = int(self._rx_ns.max())
            self.frame_seq = self._last_dev_seq[0]
        status = Status.OK if fresh else Status.STALE
        return Sample(timestamp_ns=ts, seq=self._next_seq(), position_m=_EMPTY, velocity_m_s=_EMPTY,
                      force_n=force, status=status)

    def _apply_force(self, force_n: np.ndarray) -> None:
        """A sensor has no actuators: the only valid command is the empty one."""

    def latest_counts(self) -> np.ndarray:
        """The newest raw counts, shape (n_channels,)."""
        with self._lock:
            return self._raw.copy()


__all__ = ["StreamingForceSensor", "resolve_calibration"]
