"""Run a DAQ double standalone: python -m hapbridge.sim_devices.daq serial|can ..."""

from __future__ import annotations

import argparse
import sys
import time

from hapbridge.sim_devices.daq.can_double import CanAmplifierDouble
from hapbridge.sim_devices.daq.serial_double import PtyDaqDouble


def main(argv: list[str] | None = None) -> int:
    """Run a DAQ double until interrupted (or ``--duration-s``)."""
    p = argparse.ArgumentParser(prog="python -m hapbridge.sim_devices.daq", description=main.__doc__)
    p.add_argument("transport", choices=["serial", "can"])
    p.add_argument("--channels", type=int, default=1)
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--force-n", type=float, default=0.0, help="constant force on every channel (N)")
    p.add_argument("--noise-counts", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--interface", default="virtual", help="python-can interface (can)")
    p.add_argument("--channel", default="hapbridge-daq", help="python-can channel (can)")
    p.add_argument("--can-ids", default="0x180", help="comma-separated ids (can)")
    p.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0: run until Ctrl-C)")
    a = p.parse_args(argv)
    if a.transport == "serial":
        dbl = PtyDaqDouble(a.channels, a.rate_hz, a.force_n, noise_counts=a.noise_counts, seed=a.seed)
        print(dbl.port, flush=True)
    else:
        ids = [int(x, 0) for x in a.can_ids.split(",")]
        dbl = CanAmplifierDouble(a.interface, a.channel, ids, a.rate_hz, a.force_n,
                                 noise_counts=a.noise_counts, seed=a.seed)
        print(f"{a.interface}:{a.channel} ids {[hex(i) for i in ids]}", flush=True)
    try:
        if a.duration_s > 0:
            time.sleep(a.duration_s)
        else:
            while True:
                time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        dbl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
