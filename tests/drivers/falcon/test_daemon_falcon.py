"""End to end through the daemon: a slave site whose device is ``type = "novint-falcon"``
with the serial transport pointed at the pty double (served from this test
process), against a point-mass master site over TCP; both run as
``hapbridge run`` processes, as in a lab."""

from __future__ import annotations

import numpy as np

from hapbridge.sim_devices.falcon import FalconPlant, FalconWire, PtyFalcon

DURATION_S = 1.5


def test_slave_site_runs_a_falcon_on_the_pty_double(two_sites, firmware_file, firmware_bytes):
    # a loose grip (soft hand) so the slave's small forces show as motion
    plant = FalconPlant(mass_kg=0.1, hand_stiffness_n_per_m=5.0, hand_damping_ns_per_m=0.5, friction_ns_per_m=1.0)
    double = PtyFalcon(wire=FalconWire(modem_lines_observable=False, fail_handshakes=1, plant=plant))
    two_sites.write(two_sites.held_master('{ kind = "step", value_m = 0.02, at_s = 0.1 }', "max_force_n = 10.0\n"), f"""
        [[devices]]
        name = "falcon"
        type = "novint-falcon"
        port = 0
        axis = 0
        max_force_n = 8.0
        [devices.options]
        transport = "serial"
        serial_port = "{double.slave_path}"
        firmware_file = "{firmware_file}"
        probe_cycles = 3
        homing_timeout_s = 10.0
        disconnect_timeout_s = 2.0
        """)
    try:
        two_sites.start(DURATION_S)
        two_sites.finish()
    finally:
        double.disconnect()

    wire = double.wire
    # the daemon's driver loaded our image, homed, and cycled packets for the run
    assert bytes(wire.firmware_received) == firmware_bytes and wire.firmware_loads == 1
    assert wire.plant.homed
    assert wire.packets_in > 100  # nominal 1500; wide margin for a loaded CI machine
    # closing left the motors off and the LEDs dark
    assert not np.any(wire.plant.commands) and wire.leds == 0

    cols, data = two_sites.records("slave")
    x = data[:, cols.index("pos_m[0]")]
    assert data.shape[0] > 0.2 * DURATION_S * 1000
    assert np.isfinite(x).all()
    # the master's operator steps +x; the slave Falcon follows it that way
    assert x.max() > x[0] + 1e-3
    assert np.abs(x).max() < 0.05
