"""Two hosts: leader_sim in one network namespace, follower_sim and
follower_controller in another, joined by a veth pair, DDS over UDPv4 only
(see :mod:`carry_follower.tools.two_hosts`).  Where user and network
namespaces are not available the test is skipped, saying why."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from carry_follower.params import config_dir
from carry_follower.tools.two_hosts import NO_NETNS, netns_unavailable

pytestmark = [pytest.mark.ros, pytest.mark.slow]

#: Wall-clock drive [s]: the start and the first corner (4-5.5 s) of the
#: straight path; what crosses the link does not change after that.
DRIVE_S = 6.0


def test_straight_scenario_across_two_network_namespaces(workspace,
                                                         domain_id,
                                                         tmp_path):
    why = netns_unavailable()
    if why is not None:
        pytest.skip(f"network namespaces not available here: {why}")
    out = tmp_path / "two_hosts.json"
    res = subprocess.run(
        [sys.executable, "-m", "carry_follower.tools.two_hosts",
         "--scenario", "straight", "--duration", str(DRIVE_S),
         # the transport between hosts, not the control: the 20 Hz follower
         "--params-file", str(config_dir() / "20hz.yaml"),
         "--prefix", str(workspace),
         "--domain", str(domain_id), "--work", str(tmp_path / "work"),
         "--summary-json", str(out)],
        capture_output=True, text=True, timeout=300)
    assert res.returncode != NO_NETNS, res.stderr
    assert res.returncode == 0, res.stdout + res.stderr[-3000:]
    s = json.loads(out.read_text())
    # Everything between the hosts crossed the veth pair, over UDP: each
    # host has its own empty /dev/shm, and Fast DDS made no shared-memory
    # segment in either.
    assert s["veth_tx_bytes"] > 100_000 and s["veth_rx_bytes"] > 100_000, s
    for host in ("shm_files_host_a", "shm_files_host_b"):
        assert not [f for f in s[host] if "fastrtps" in f
                    or "fastdds" in f], s[host]
    # The controller on host B followed the leader on host A: the whole
    # drive, inside the band.
    assert s["steps"] > 0.8 * DRIVE_S / 0.05, s
    assert s["violations"] == 0, s
    assert s["solver_failures"] == 0, s
