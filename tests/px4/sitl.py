"""Real PX4 SITL (SIH) for tests, each instance in its own network namespace.

``Px4Sitl`` makes a fresh namespace (``ip netns add``, ``lo`` up), starts
``$SAFEFOLLOW_PX4_SITL/start.sh RUN_DIR SDLOG_MODE=-1 [PARAM=VALUE ...]`` inside it with a
private ``/tmp`` (PX4's lock file and daemon socket, ``/tmp/px4_lock-<i>`` and
``/tmp/px4-sock-<i>``, live there and are not per network namespace: two PX4 instances on
one machine would otherwise refuse each other), waits for PX4's HEARTBEAT with a probe
process inside the namespace, and tears everything down bounded in time (SIGTERM, SIGKILL
after a grace period, then whatever still runs in the namespace, then ``ip netns del``).

``cut_link`` drops every MAVLink datagram between the bridge and PX4 (UDP to 14540 and 14580
on the namespace's loopback) in the kernel: an HTB qdisc with a u32 filter sending those
ports to a class whose leaf is ``pfifo limit 0``. Zenoh (TCP) and PX4's display port (19410,
the truth the test scores with) are untouched. ``tc`` with ``prio``/``netem``/drop actions is
not available on every kernel (it was not here); HTB, u32 and pfifo are.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
ENV_VAR = "SAFEFOLLOW_PX4_SITL"
# PX4's offboard (onboard-mode) link: it listens on 14580 and sends to 14540 (instance 0).
PX4_LISTEN_PORT = 14580
BRIDGE_PORT = 14540


class Px4UnavailableError(RuntimeError):
    """PX4 SITL cannot run here (the message says why)."""


def sitl_dir() -> Path:
    """The PX4 SITL folder from ``$SAFEFOLLOW_PX4_SITL``; raises with the reason otherwise."""
    value = os.environ.get(ENV_VAR, "")
    if not value:
        raise Px4UnavailableError(f"{ENV_VAR} is not set")
    path = Path(value)
    if not (path / "start.sh").is_file() or not (path / "bin" / "px4").is_file():
        raise Px4UnavailableError(f"{ENV_VAR}={value}: no start.sh and bin/px4 there")
    if os.geteuid() != 0:
        raise Px4UnavailableError("network namespaces need root")
    for tool in ("ip", "unshare", "tc", "mount"):
        if shutil.which(tool) is None:
            raise Px4UnavailableError(f"'{tool}' is not installed")
    return path


def _run(args: Sequence[str], check: bool = True, timeout_s: float = 10.0) -> str:
    proc = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout_s)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc.stdout


@dataclass
class Px4Sitl:
    """One fresh PX4 SITL in its own namespace. Use as a context manager."""

    work_dir: Path
    params: Mapping[str, str | int | float] = field(default_factory=dict)
    speed_factor: float | None = None
    heartbeat_timeout_s: float = 60.0
    ns: str = field(default_factory=lambda: f"sfpx4-{uuid.uuid4().hex[:8]}")
    started_unix: float = 0.0
    taken_unix: float = 0.0  # when a test took it (a spare is started ahead)
    heartbeat_after_s: float | None = None
    probe: dict[str, Any] = field(default_factory=dict)
    _proc: subprocess.Popen[bytes] | None = None
    _made_ns: bool = False
    _cut: bool = False

    @property
    def log_path(self) -> Path:
        return self.work_dir / "px4.log"

    def __enter__(self) -> Px4Sitl:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        here = sitl_dir()
        self.work_dir.mkdir(parents=True, exist_ok=True)
        private_tmp = self.work_dir / "tmp"
        private_tmp.mkdir(exist_ok=True)
        _run(["ip", "netns", "add", self.ns])
        self._made_ns = True
        _run(["ip", "-n", self.ns, "link", "set", "lo", "up"])
        kv = {"SDLOG_MODE": -1, **self.params}
        pairs = [f"{k}={v}" for k, v in kv.items()]
        env = dict(os.environ)
        if self.speed_factor is not None:
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speed_factor:g}"
        # A private mount namespace with our own /tmp under the network namespace.
        inner = (
            f'mount --bind "{private_tmp}" /tmp && exec "{here}/start.sh" '
            f'"{self.work_dir / "run"}" ' + " ".join(pairs)
        )
        self.started_unix = time.time()
        self._proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns, "unshare", "-m", "--propagation", "private",
             "sh", "-c", inner],
            stdout=self.log_path.open("wb"), stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, env=env, start_new_session=True,
        )
        self.wait_heartbeat()

    def exec_args(self, *args: str) -> list[str]:
        """A command line that runs ``args`` inside this namespace."""
        return ["ip", "netns", "exec", self.ns, *args]

    def wait_heartbeat(self) -> None:
        out = self.work_dir / "probe.json"
        proc = subprocess.run(
            self.exec_args(sys.executable, "-m", "tests.px4.probe", "--timeout",
                           str(self.heartbeat_timeout_s), "--out", str(out)),
            cwd=REPO, capture_output=True, text=True, timeout=self.heartbeat_timeout_s + 15,
        )
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(
                f"no PX4 HEARTBEAT within {self.heartbeat_timeout_s:.0f} s in {self.ns}: "
                f"{proc.stderr.strip()[-500:]}; PX4 log tail: {self.log_tail()}"
            )
        self.probe = json.loads(out.read_text())
        self.heartbeat_after_s = self.probe["heartbeat_unix"] - self.started_unix

    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def log_tail(self, n_chars: int = 800) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:]
        except OSError:
            return "(no log)"

    # ------------------------------------------------------------------ link cut
    def cut_link(self) -> None:
        """Drop bridge<->PX4 MAVLink (UDP dport 14540 and 14580) on the namespace's loopback."""
        tc = ["ip", "netns", "exec", self.ns, "tc"]
        _run([*tc, "qdisc", "add", "dev", "lo", "root", "handle", "1:", "htb", "default", "1"])
        self._cut = True
        for cls in ("1:1", "1:2"):
            _run([*tc, "class", "add", "dev", "lo", "parent", "1:", "classid", cls,
                  "htb", "rate", "10gbit"])
        _run([*tc, "qdisc", "add", "dev", "lo", "parent", "1:2", "handle", "20:",
              "pfifo", "limit", "0"])
        for port in (BRIDGE_PORT, PX4_LISTEN_PORT):
            _run([*tc, "filter", "add", "dev", "lo", "parent", "1:", "protocol", "ip", "prio",
                  "1", "u32", "match", "ip", "protocol", "17", "0xff",
                  "match", "ip", "dport", str(port), "0xffff", "flowid", "1:2"])

    def restore_link(self) -> int:
        """Remove the cut; returns how many datagrams it dropped."""
        if not self._cut:
            return 0
        stats = _run(["ip", "netns", "exec", self.ns, "tc", "-s", "qdisc", "show", "dev", "lo"],
                     check=False)
        dropped = 0
        lines = stats.splitlines()
        for i, line in enumerate(lines):
            if line.startswith("qdisc pfifo 20:") and i + 1 < len(lines):
                part = lines[i + 1].split("dropped", 1)[1]
                dropped = int(part.strip().split(",")[0])
        _run(["ip", "netns", "exec", self.ns, "tc", "qdisc", "del", "dev", "lo", "root"])
        self._cut = False
        return dropped

    # ------------------------------------------------------------------ teardown
    def stop(self, grace_s: float = 5.0) -> None:
        """SIGTERM PX4, SIGKILL after ``grace_s``, kill what is left in the namespace, delete it."""
        proc = self._proc
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(2.0)
        if self._made_ns:
            pids = _run(["ip", "netns", "pids", self.ns], check=False).split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                if not _run(["ip", "netns", "pids", self.ns], check=False).split():
                    break
                time.sleep(0.1)
            _run(["ip", "netns", "del", self.ns], check=False)
            self._made_ns = False
        self._proc = None


@dataclass
class StackRun:
    """The outcome of one ``safefollow run`` inside a PX4 namespace."""

    returncode: int
    out_dir: Path
    wall_s: float
    metrics: dict[str, Any] | None
    stderr_tail: str
    flying_after_s: float | None  # wall time from the run's start to "target=flying"
    events: dict[str, float]


def run_stack(
    px4: Px4Sitl,
    out_dir: Path,
    *,
    scenario: str,
    source: str,
    mode: str = "robust",
    extra: Sequence[str] = (),
    timeout_s: float = 300.0,
    on_flying: Any = None,
) -> StackRun:
    """``safefollow run ... --autopilot udpin:0.0.0.0:14540`` inside ``px4``'s namespace.

    ``on_flying(proc)`` is called once, from this thread, when the run's progress line first
    shows the target flying (how a test times a fault the run cannot inject itself).
    """
    args = px4.exec_args(
        sys.executable, "-m", "services.cli", "run", "--scenario", scenario, "--source", source,
        "--mode", mode, "--autopilot", f"udpin:0.0.0.0:{BRIDGE_PORT}", "--out", str(out_dir),
        "--timeout", "240", *extra,
    )
    t0 = time.monotonic()
    events: dict[str, float] = {}
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stderr is not None
    buf = b""
    flying_after: float | None = None
    os.set_blocking(proc.stderr.fileno(), False)
    while True:
        try:
            chunk = proc.stderr.read()
        except BlockingIOError:
            chunk = None
        if chunk:
            buf += chunk
            if flying_after is None and b"target=flying" in buf:
                flying_after = time.monotonic() - t0
                if on_flying is not None:
                    events.update(on_flying(proc) or {})
        if proc.poll() is not None:
            rest = proc.stderr.read()
            if rest:
                buf += rest
            break
        if time.monotonic() - t0 > timeout_s:
            proc.send_signal(signal.SIGINT)  # run lands on Ctrl-C
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
            break
        time.sleep(0.1)
    metrics_path = out_dir / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else None
    tail = buf.decode(errors="replace").replace("\r", "\n")[-1500:]
    return StackRun(proc.returncode if proc.returncode is not None else -1, out_dir,
                    time.monotonic() - t0, metrics, tail, flying_after, events)
