"""Hosts simulated with Linux network namespaces: one "switch" namespace holding a Linux bridge,
and one namespace per host joined to it by a veth pair (``eth0`` in the host, ``p-<host>`` on
the switch). Every 10.x address lives inside the namespaces made here; nothing is added to the
root namespace. Namespace names carry a per-run tag, so concurrent runs do not collide.

Cutting a host's link is ``ip link set p-<host> down`` on the *switch* side: the host's own
``eth0`` stays administratively up (it only loses carrier), so its local routes and the
processes talking to each other on its 10.x address keep working, as on a real vehicle whose
radio drops.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


class NetnsUnavailableError(RuntimeError):
    """Network namespaces cannot be created here (the message says why)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def check_available() -> None:
    """Raise :class:`NetnsUnavailableError` unless we are root with a working ``ip netns``."""
    if shutil.which("ip") is None:
        raise NetnsUnavailableError("the 'ip' command (iproute2) is not installed")
    if os.geteuid() != 0:
        raise NetnsUnavailableError("creating network namespaces needs root (run the test as root)")
    probe = f"sfprobe-{uuid.uuid4().hex[:6]}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        raise NetnsUnavailableError(f"'ip netns add' failed: {made.stderr.strip()}")
    _ip("netns", "del", probe, check=False)


class Network:
    """A switch namespace and one namespace per host on ``<subnet>.0/24``."""

    def __init__(self, hosts: Mapping[str, int], subnet: str = "10.201.0") -> None:
        self.tag = f"sf{uuid.uuid4().hex[:6]}"
        self.switch = f"{self.tag}-sw"
        self.hosts = dict(hosts)
        self.subnet = subnet
        self.made: list[str] = []

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def addr(self, host: str) -> str:
        return f"{self.subnet}.{self.hosts[host]}"

    def port(self, host: str) -> str:
        return f"p-{host}"

    def create(self) -> None:
        _ip("netns", "add", self.switch)
        self.made.append(self.switch)
        _ip("-n", self.switch, "link", "set", "lo", "up")
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for host in self.hosts:
            ns = self.ns(host)
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", self.switch, "link", "add", self.port(host), "type", "veth",
                "peer", "name", "eth0", "netns", ns)
            _ip("-n", self.switch, "link", "set", self.port(host), "master", "br0")
            _ip("-n", self.switch, "link", "set", self.port(host), "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(host)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def set_link(self, host: str, up: bool) -> None:
        _ip("-n", self.switch, "link", "set", self.port(host), "up" if up else "down")

    def destroy(self) -> list[str]:
        """Kill whatever still runs in our namespaces (only ours), then delete them."""
        problems = []
        for ns in reversed(self.made):
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            gone = _ip("netns", "del", ns, check=False)
            if gone.returncode != 0:
                problems.append(f"{ns}: {gone.stderr.strip()}")
        self.made.clear()
        return problems


@contextlib.contextmanager
def network_for_test(hosts: Mapping[str, int], subnet: str = "10.201.0") -> Iterator[Network]:
    """A test's network: fails the test (never skips) where namespaces cannot be made, and
    fails it too if any namespace outlives it."""
    try:
        check_available()
    except NetnsUnavailableError as exc:
        pytest.fail(f"this test needs network namespaces (root, iproute2): {exc}")
    net = Network(hosts, subnet)
    try:
        net.create()
        yield net
    except BaseException as exc:
        # the test's own failure stays the one reported; leftovers are noted on it
        problems = net.destroy()
        if problems:
            exc.add_note(f"namespaces left behind: {problems}")
        raise
    problems = net.destroy()
    assert not problems, f"namespaces left behind: {problems}"


class NsProcess:
    """``ip netns exec <ns> python -m <module> ARGS`` with its output in a log file.

    ``ip netns exec`` execs the command, so the child's pid is the Python process itself.
    """

    def __init__(self, name: str, ns: str, args: Sequence[str], log_path: Path,
                 env: Mapping[str, str] | None = None, module: str = "services.cli") -> None:
        self.name = name
        self.log_path = log_path
        self._log = log_path.open("wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", module, *args],
            stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            cwd=REPO, env=full_env, start_new_session=True,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, chars: int = 1500) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")[-chars:]

    def stop(self, grace_s: float = 3.0) -> int | None:
        """SIGTERM (services stop on it), SIGKILL after ``grace_s``; the exit code or None."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                self._log.close()
                return None
        self._log.close()
        return self.proc.returncode
