"""A router keeps routing its own host's traffic while the link to its remote clients is cut.

Two hosts in network namespaces: on ``vehicle`` the router, a publisher (``cut/local``, 100 Hz)
and a subscriber that logs when each of its samples arrives; on ``ground`` REMOTE_CLIENTS
clients that publish and subscribe to everything, so the router always has data queued for
them. The ground link is cut for CUT_S. The clients' leases expire ~1 s into the cut and the
router closes their links with data unsent: zenoh (1.10) lingers on such a close for up to
10 s, on a thread of its receive runtime. With zenoh's default runtime (2 receive threads) the
local samples then stopped arriving until the link came back: 1.82-1.83 s gaps in 3 runs of 3
with three remote clients (none with one or two). ``build_zenoh_config`` gives that runtime
more threads (services/runtime/zenoh_config.py); this test fails without it
(``ZENOH_RUNTIME='(rx: (worker_threads: 2))'`` in its environment brings the stall back).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.multihost.netns import Network, NsProcess, network_for_test
from tests.support import wait_for

pytestmark = pytest.mark.timeout(120)

HOSTS = {"ground": 10, "vehicle": 20}
SUBNET = "10.202.0"  # apart from the three-host test's 10.201.0
PORT = 7461
REMOTE_CLIENTS = 4  # the three-host deployment has three (tracker, filter, localisation)
SETTLE_S = 3.0  # every client connected and publishing before the cut
CUT_S = 3.0
# Local samples are 10 ms apart; a loaded 2-core machine may delay one by a few tens of ms.
# A stalled router shows the rest of the cut (~2 s).
LOCAL_GAP_MAX_S = 0.3


@pytest.fixture
def network() -> Iterator[Network]:
    with network_for_test(HOSTS, SUBNET) as net:
        yield net


def _started(procs: list[NsProcess], timeout_s: float = 30.0) -> None:
    for p in procs:
        def up(p: NsProcess = p) -> bool:
            assert p.alive(), f"{p.name} exited:\n{p.tail()}"
            return "started" in p.tail()

        wait_for(up, timeout_s, f"{p.name} to start", poll_s=0.05)


def test_that_a_router_keeps_routing_local_traffic_while_its_remote_clients_link_is_cut(
    network: Network, tmp_path: Path
) -> None:
    net = network
    endpoint = f"tcp/{net.addr('vehicle')}:{PORT}"
    arrivals_path = tmp_path / "arrivals.txt"
    procs: list[NsProcess] = []

    def start(name: str, host: str, *args: str) -> NsProcess:
        proc = NsProcess(name, net.ns(host), list(args), tmp_path / f"{name}.log",
                         module="tests.multihost.cut_node")
        procs.append(proc)
        return proc

    try:
        _started([start("router", "vehicle", "router", endpoint, "router")])
        local = [start("sub", "vehicle", "sub", endpoint, "sub", str(arrivals_path)),
                 start("local", "vehicle", "pub", endpoint, "local")]
        remote = [start(f"remote{i}", "ground", "pub", endpoint, f"remote{i}")
                  for i in range(REMOTE_CLIENTS)]
        _started(local + remote)
        time.sleep(SETTLE_S)
        cut_down = time.time()
        net.set_link("ground", up=False)
        time.sleep(CUT_S)
        net.set_link("ground", up=True)
        cut_up = time.time()
        time.sleep(1.0)
    finally:
        for p in reversed(procs):
            p.stop()

    arrivals = np.array([float(x) for x in arrivals_path.read_text().split()])
    before = arrivals[arrivals < cut_down]
    assert before.size > 100, f"only {before.size} local samples before the cut"
    # The window's ends count as arrivals: a stall that outlasts the window is a gap too.
    window = (cut_down - 0.1, cut_up + 0.5)
    during = arrivals[(arrivals >= window[0]) & (arrivals <= window[1])]
    gap_s = float(np.diff(np.concatenate([[window[0]], during, [window[1]]])).max())
    print(f"\nlocal samples through the router, {REMOTE_CLIENTS} remote clients cut "
          f"{cut_up - cut_down:.2f} s: longest gap {gap_s * 1000:.0f} ms ({during.size} samples)")
    assert gap_s < LOCAL_GAP_MAX_S, (
        f"the router stopped routing local traffic for {gap_s:.2f} s while the remote link was cut")
