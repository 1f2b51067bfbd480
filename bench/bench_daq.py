"""Force-sensor DAQ: decode rates and end-to-end sample latency on the pty double.

- ``serial_decode_frames_per_s``: :class:`StreamDecoder` on a stream of
  3-channel frames fed in 4 KiB chunks (what the reader thread does).
- ``can_decode_frames_per_s``: :meth:`CanIdMap.decode_message` on python-can
  messages of 3 amplifier ids.
- ``pty_latency``: the driver reading the pty double at ~1 kHz; per sample,
  ``rx`` = arrival stamp - time the double wrote that frame (pty + reader
  thread), ``age`` = time of ``read()`` - write time (what a 1 kHz loop sees);
  reads refused because the stream stalled beyond ``stale_ms`` (20 ms) are counted.
"""

from __future__ import annotations

import time

import numpy as np


def _serial_decode(n_frames: int) -> dict:
    from hapbridge.drivers.force_sensor.serial_protocol import StreamDecoder, encode_frame

    rng = np.random.default_rng(0)
    counts = rng.integers(-2**23, 2**23, (n_frames, 3))
    stream = b"".join(encode_frame(k, 1000 * k, counts[k].tolist()) for k in range(n_frames))
    chunks = [stream[i:i + 4096] for i in range(0, len(stream), 4096)]
    dec = StreamDecoder(3)
    got = [0]

    def sink(frame):
        got[0] += 1

    t0 = time.perf_counter()
    for c in chunks:
        dec.feed_into(c, sink)
    dt = time.perf_counter() - t0
    assert got[0] == n_frames, (got[0], dec.stats)
    return {"frames": n_frames, "seconds": dt, "serial_decode_frames_per_s": n_frames / dt,
            "serial_decode_mb_per_s": len(stream) / dt / 1e6}


def _can_decode(n_frames: int) -> dict:
    import can

    from hapbridge.drivers.force_sensor.can_protocol import CanIdMap, encode_payload

    ids = [0x180, 0x181, 0x182]
    msgs = [can.Message(arbitration_id=ids[k % 3], is_extended_id=False, data=encode_payload(k, k // 3, 0, k))
            for k in range(n_frames)]
    m = CanIdMap(ids)
    t0 = time.perf_counter()
    ok = sum(1 for msg in msgs if m.decode_message(msg) is not None)
    dt = time.perf_counter() - t0
    assert ok == n_frames
    return {"frames": n_frames, "seconds": dt, "can_decode_frames_per_s": n_frames / dt}


def _pty_latency(duration_s: float, rate_hz: float) -> dict:
    from hapbridge.drivers.force_sensor.serial_daq import SerialForceSensor
    from hapbridge.sim_devices.daq import PtyDaqDouble

    dbl = PtyDaqDouble(n_channels=3, rate_hz=rate_hz, force_n=[1.0, 2.0, 3.0], noise_counts=5.0, seed=1)
    from hapbridge.errors import DeviceTimeoutError

    rx, age, stale, timeouts = [], [], 0, 0
    try:
        with SerialForceSensor(dbl.port, n_channels=3, calibration=dbl.calibration, rate_hz=rate_hz) as dev:
            time.sleep(0.1)
            t_end = time.perf_counter() + duration_s
            next_t = time.perf_counter()
            while time.perf_counter() < t_end:
                try:
                    s = dev.read()
                except DeviceTimeoutError:  # a stall longer than stale_ms (shared CPU): counted, not hidden
                    timeouts += 1
                    next_t = time.perf_counter() + 0.001
                    time.sleep(0.001)
                    continue
                t_read = time.perf_counter_ns()
                w = int(dbl.write_ns[dev.frame_seq & 0xFFFF])
                if s.status & s.status.STALE:
                    stale += 1
                rx.append(s.timestamp_ns - w)
                age.append(t_read - w)
                next_t += 0.001
                time.sleep(max(0.0, next_t - time.perf_counter()))
            stats = dev.transport_stats()
    finally:
        dbl.close()
    rx_us = np.array(rx) * 1e-3
    age_us = np.array(age) * 1e-3

    def summary(a):
        return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max())}

    return {"rate_hz": rate_hz, "reads": len(rx), "stale_reads": stale, "stale_ms_timeouts": timeouts, "rx_latency": summary(rx_us),
            "sample_age_at_read": summary(age_us), "decoder": stats, "double_frames_dropped": dbl.frames_dropped}


def run(quick: bool) -> dict:
    n = 20000 if quick else 200000
    return {
        "serial_decode": _serial_decode(n),
        "can_decode": _can_decode(n),
        "pty_latency_1khz": _pty_latency(1.0 if quick else 5.0, 1000.0),
        "pty_latency_2khz": _pty_latency(1.0 if quick else 5.0, 2000.0),
    }
