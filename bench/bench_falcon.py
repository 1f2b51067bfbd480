"""Falcon driver costs: per-cycle computation, and packet round trips on the pty double.

- ``cycle_overhead_us``: what the I/O thread computes per 1 kHz cycle, without
  I/O: encode a command, decode a status packet, encoders -> angles, forward
  kinematics (warm start, as in the loop), force_to_motor_commands (inverse
  kinematics + Jacobian + J^T F + scaling). Each part is timed on its own too.
- ``pty_rtt_us``: write one 16-byte command through the pyserial transport to
  the pty double, wait for its reply (the double's ``latency_s`` set to 0, so
  this is the OS pty hop, both Python threads and the double's physics step).
- ``usb_fake_rtt_us``: the same through pyusb and the fake IBackend (pyusb's
  own Python code path; a real USB round trip is bounded below by the 1 ms
  frames of full-speed USB and the FTDI latency timer).
- ``pty_rtt_latency_500us_us``: the same round trip with the double's
  ``latency_s = 0.5 ms``: how precisely the double keeps its latency (the
  reply leaves 0.5 ms after the double's thread noticed the packet; its own
  wake-up and the host's come on top).
- ``device_cycle``: the FalconDevice I/O thread on the pty double (double
  latency 0.5 ms) for a few seconds: achieved cycle rate (``rate_hz``, nominal
  1 kHz), ``overruns`` (cycles that ended more than one period after the next
  deadline), ``skipped_deadlines`` and resends, while the caller reads and
  commands at ~1 kHz; with the interpreter's default 5 ms switch interval.
  ``device_cycle_switch_1e-4``: the same with ``sys.setswitchinterval(1e-4)``
  as ``hapbridge run`` sets it; ``device_cycle_fifo``: that plus SCHED_FIFO
  for the I/O thread (``realtime_priority = 50``) and the double's thread (60)
  when permitted. Timing on a shared 2-CPU machine is noisy: compare runs made
  side by side, and read ``loadavg_1min``.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from hapbridge.drivers.falcon import kinematics as K
from hapbridge.drivers.falcon.device import FalconDevice
from hapbridge.drivers.falcon import protocol as P
from hapbridge.drivers.falcon.transport import SerialTransport, UsbTransport
from hapbridge.sim_devices.falcon import FakeFtdiBackend, FalconWire, PtyFalcon


def _stats_us(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e6
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(a.max()), 2), "n": int(a.size)}


def _time_each(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _cycle_parts(n: int) -> dict:
    p = np.array([0.01, -0.005, 0.125])
    counts = K.angles_to_encoders(K.inverse_kinematics(p))
    status = P.encode_status(tuple(int(c) for c in counts), 0, 7)
    force = np.array([1.0, -0.5, 2.0])
    guess = p + 1e-4
    parts = {
        "encode_command": lambda: P.encode_command((100, -200, 300), P.LED_GREEN),
        "decode_status": lambda: P.decode_status(status),
        "forward_kinematics": lambda: K.forward_kinematics(K.encoders_to_angles(counts), guess),
        "jacobian": lambda: K.jacobian(p),
        "force_to_motor_commands": lambda: K.force_to_motor_commands(p, force),
    }

    def whole():
        pkt = P.decode_status(status)
        fk = K.forward_kinematics(K.encoders_to_angles(pkt.encoders), guess)
        mc = K.force_to_motor_commands(fk.position_m, force)
        P.encode_command(tuple(int(c) for c in mc.commands), P.LED_GREEN)

    out = {name: _stats_us(_time_each(fn, n)) for name, fn in parts.items()}
    out["whole_cycle"] = _stats_us(_time_each(whole, n))
    return out


def _rtt(transport, n: int) -> list[float]:
    a = P.PacketAssembler()
    pkt = P.encode_command((0, 0, 0))
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        transport.write(pkt)
        got = []
        while not got:
            got = a.feed(transport.read(64, 0.1))
        out.append(time.perf_counter() - t0)
    return out


LATENCY_S = 0.0005
"""Reply latency of the double in the device-cycle runs (the real Falcon answers well under 1 ms)."""
DAEMON_SWITCH_INTERVAL_S = 1e-4
"""What ``hapbridge run`` sets (bridge/daemon.py); the interpreter default is 5 ms."""


def device_cycle(seconds: float, *, device_cls=FalconDevice, double_cls=PtyFalcon, wire_cls=FalconWire,
                 caller_work_s: float = 0.0, device_options: dict | None = None,
                 double_options: dict | None = None) -> dict:
    """The FalconDevice I/O thread on the pty double for ``seconds`` while a caller reads and commands at ~1 kHz.

    ``caller_work_s`` of pure-Python computation per caller period stands for
    a control step holding the GIL. The classes are parameters so that an
    older version of the driver or the double can be measured side by side.
    Returns the achieved cycle rate (the nominal is 1 kHz), overruns (cycles
    that ended more than one period late), skipped deadlines, resends, the
    caller's own rate and the load average.
    """
    dbl = double_cls(wire=wire_cls(firmware_loaded=True, modem_lines_observable=False, latency_s=LATENCY_S),
                     **(double_options or {}))
    dev = device_cls(transport="serial", serial_port=dbl.slave_path, skip_firmware=True, probe_cycles=5,
                     disconnect_timeout_s=1.0, **(device_options or {}))
    try:
        dev.open()
        dev.activate()
        c0 = dict(dev.stats)
        n_caller = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            dev.read()
            dev.command_force([0.5, 0.0, 0.0])
            if caller_work_s > 0:
                t_end = time.perf_counter() + caller_work_s
                while time.perf_counter() < t_end:
                    pass
            n_caller += 1
            time.sleep(0.001)
        elapsed = time.perf_counter() - t0
        c1 = dict(dev.stats)
        schedulers = {"io_thread": getattr(dev, "io_thread_scheduler", "normal"),
                      "double": getattr(dbl, "scheduler", "normal")}
    finally:
        dev.close()
        dbl.disconnect()
    return {
        "seconds": round(elapsed, 3),
        "switch_interval_s": sys.getswitchinterval(),
        "rate_hz": round((c1["cycles"] - c0["cycles"]) / elapsed, 1),
        "overruns": c1["overruns"] - c0["overruns"],
        "skipped_deadlines": c1.get("skipped_deadlines", 0) - c0.get("skipped_deadlines", 0),
        "resends": c1["resends"] - c0["resends"],
        "caller_rate_hz": round(n_caller / elapsed, 1),
        "loadavg_1min": round(os.getloadavg()[0], 2),
        "schedulers": schedulers,
    }


def run(quick: bool) -> dict:
    load_start = os.getloadavg()[0]
    n_cpu = 2000 if quick else 20000
    n_io = 300 if quick else 3000
    result = {"cycle_overhead_us": _cycle_parts(n_cpu)}

    dbl = PtyFalcon(wire=FalconWire(firmware_loaded=True, modem_lines_observable=False, latency_s=0.0))
    t = SerialTransport(dbl.slave_path)
    try:
        P.enter_normal_mode(t)
        time.sleep(0.05)  # the double notices the baud change
        _rtt(t, 20)
        result["pty_rtt_us"] = _stats_us(_rtt(t, n_io))
    finally:
        t.close()
        dbl.disconnect()

    backend = FakeFtdiBackend(wire=FalconWire(firmware_loaded=True, latency_s=0.0))
    u = UsbTransport(backend=backend)
    try:
        P.enter_normal_mode(u)
        _rtt(u, 20)
        result["usb_fake_rtt_us"] = _stats_us(_rtt(u, n_io))
    finally:
        u.close()
    dbl = PtyFalcon(wire=FalconWire(firmware_loaded=True, modem_lines_observable=False, latency_s=LATENCY_S))
    t = SerialTransport(dbl.slave_path)
    try:
        P.enter_normal_mode(t)
        time.sleep(0.05)
        _rtt(t, 20)
        result["pty_rtt_latency_500us_us"] = _stats_us(_rtt(t, n_io))
    finally:
        t.close()
        dbl.disconnect()

    seconds = 1.0 if quick else 5.0
    result["device_cycle"] = device_cycle(seconds)
    previous = sys.getswitchinterval()
    sys.setswitchinterval(DAEMON_SWITCH_INTERVAL_S)
    try:
        result["device_cycle_switch_1e-4"] = device_cycle(seconds)
        result["device_cycle_fifo"] = device_cycle(seconds, device_options={"realtime_priority": 50},
                                                   double_options={"realtime_priority": 60})
    finally:
        sys.setswitchinterval(previous)
    result["notes"] = ("The cycle is interpreter-bound: kinematics run on Python floats (numpy per-call overhead "
                       "on 3-vectors was 3x slower); FK needs 1-3 Newton iterations from the previous solution. "
                       "The pty round trip is two thread wake-ups, two syscalls each way and the double's "
                       "physics step; p99 is scheduling on a shared 2-CPU machine. A device cycle is the wake-up "
                       "at the deadline, the round trip (latency + both wake-ups) and decode/FK/force; overruns "
                       "come from wake-ups delayed by other processes or by a thread holding the GIL. "
                       f"load average at start {load_start:.2f}, at end {os.getloadavg()[0]:.2f}, "
                       f"on {os.cpu_count()} CPUs.")
    return result
