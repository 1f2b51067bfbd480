"""The two sites in two network stacks: network namespaces joined by a veth pair.

The test creates both namespaces and the veth pair with unique names, puts
10.213.x.y/30 addresses on the pair *inside the namespaces it made* (the
project's own test hosts), runs the master in one and the slave in the other,
and removes everything afterwards. Skips with the reason where namespaces are
not available (no root, no ``ip``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time

import pytest

from hapbridge.analysis.audit import audit
from hapbridge.bridge import launch

pytestmark = [pytest.mark.slow, pytest.mark.netns]


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    tag = f"{os.getpid() % 100000}"
    ns_m, ns_s = f"hbm{tag}", f"hbs{tag}"
    veth_m, veth_s = f"hbvm{tag}", f"hbvs{tag}"
    octet = os.getpid() % 60 * 4  # a /30 of our own: .1 master, .2 slave
    addr_m, addr_s = f"10.213.{os.getpid() % 250}.{octet + 1}", f"10.213.{os.getpid() % 250}.{octet + 2}"
    try:
        r = _ip("netns", "add", ns_m, check=False)
        if r.returncode != 0:
            pytest.skip(f"network namespaces unavailable here: {r.stderr.strip()}")
        _ip("netns", "add", ns_s)
        _ip("link", "add", veth_m, "type", "veth", "peer", "name", veth_s)
        _ip("link", "set", veth_m, "netns", ns_m)
        _ip("link", "set", veth_s, "netns", ns_s)
        for ns, dev, addr in ((ns_m, veth_m, addr_m), (ns_s, veth_s, addr_s)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield {"ns_m": ns_m, "ns_s": ns_s, "addr_m": addr_m, "addr_s": addr_s}
    finally:
        _ip("netns", "del", ns_m, check=False)
        _ip("netns", "del", ns_s, check=False)


@pytest.mark.parametrize("link", ["tcp", "zenoh"])
def test_two_sites_in_two_network_namespaces(tmp_path, two_hosts, link):
    out = tmp_path / "run"
    m_cfg, s_cfg = launch.site_configs(out, link=link, delay_ms=20.0, port=7461, master_host=two_hosts["addr_m"],
                                     rerun="off", watchdog_ms=1000.0)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg), prefix=["ip", "netns", "exec", two_hosts["ns_m"]])
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg), prefix=["ip", "netns", "exec", two_hosts["ns_s"]])
    try:
        assert launch.wait_connected([master, slave], 30.0), master.log_text() + slave.log_text()
        time.sleep(2.0)
    finally:
        master.stop()
        slave.stop()
        codes = [master.wait(20), slave.wait(20)]
    assert codes == [0, 0], master.log_text() + slave.log_text()
    for role in ("master", "slave"):
        st = json.loads((out / role / "stats.json").read_text())
        assert st["link"]["accepted"] > 0.25 * st["loop"]["steps"]
        assert st["delay_ms"]["emulated"]["p50"] == pytest.approx(20.0)
        assert st["delay_ms"]["total"]["p50"] >= 20.0
        assert st["clock"]["offset_valid"]
    a, _, _ = audit(out / "master", out / "slave")
    assert a["passive"], a["channel_energy_min_j"]
