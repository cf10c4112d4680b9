"""``bench scale``: N follower/target pairs on one machine at 50 Hz.

For each N: one router, one ``sim --pairs N`` (N emulated PX4s, separate system ids and UDP
ports), one mocap localisation adapter for all 2N vehicles, and per pair a tracker, a safety
filter and a bridge (3N + 3 processes). After every bridge is following, for ``duration_s``:
CPU per process (utime + stime from /proc), the filters' missed ticks, and each bridge's
end-to-end latency p50/p99 (its own measurement, localisation sample true → setpoint sent).
Baseline: N = 1 in the same run; the figure of merit is the N at which e2e p99 doubles.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from schemas import BridgePhase, Keys, ServiceStatus, decode
from services.runtime.config import ZenohSettings
from services.runtime.service import build_zenoh_config

REPO = Path(__file__).resolve().parents[2]
CLK_TCK = os.sysconf("SC_CLK_TCK")
# Bringing N bridges to FOLLOW takes take-off time (10 m at 1.5 m/s) plus start-up.
FOLLOW_DEADLINE_S = 90.0


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _names(i: int) -> tuple[str, str]:
    return ("follower", "target") if i == 0 else (f"follower-{i + 1}", f"target-{i + 1}")


class PairStack:
    """N follower/target pairs as processes (see the module docstring), with the newest
    ServiceStatus of every service. A context manager: every process is stopped on exit."""

    def __init__(self, n: int, log_dir: Path) -> None:
        self.n = n
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._statuses: dict[tuple[str, str], ServiceStatus] = {}
        self._lock = threading.Lock()
        self._session: Any = None
        self._sub: Any = None

    def __enter__(self) -> PairStack:
        n = self.n
        zport = _free_port()
        base_bridge = _free_port(socket.SOCK_DGRAM)
        sim_port = _free_port(socket.SOCK_DGRAM)
        endpoint = f"tcp/127.0.0.1:{zport}"
        connect = ["--connect", endpoint]
        vehicles = ",".join(v for i in range(n) for v in _names(i))
        specs: list[tuple[str, list[str]]] = [
            ("router", ["service", "router", "--listen", endpoint]),
            ("sim", ["service", "sim", "--scenario", "erratic", "--pairs", str(n),
                     "--mavlink-local-port", str(sim_port),
                     "--mavlink-remote", f"127.0.0.1:{base_bridge}", *connect]),
            ("localisation", ["service", "localisation", "--source", "mocap", "--vehicles",
                              vehicles, *connect]),
        ]
        for i in range(n):
            f, t = _names(i)
            specs += [
                (f"tracker-{i}", ["service", "tracker", "--source", "mocap", "--follower", f,
                                  "--target", t, *connect]),
                (f"filter-{i}", ["service", "safety-filter", "--mode", "robust", "--follower",
                                 f, "--target", t, *connect]),
                (f"bridge-{i}", ["service", "mavlink-bridge", "--follower", f, "--autopilot",
                                 f"udpin:127.0.0.1:{base_bridge + i}", *connect]),
            ]
        self.log_dir.mkdir(parents=True, exist_ok=True)
        try:
            for name, args in specs:
                log = (self.log_dir / f"{name}.log").open("wb")
                self.procs[name] = subprocess.Popen(
                    [sys.executable, "-m", "services.cli", *args], stdout=log,
                    stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
                if name == "router":
                    time.sleep(0.5)
            self._session = zenoh.open(build_zenoh_config(ZenohSettings(connect=(endpoint,))))
            self._sub = self._session.declare_subscriber(Keys().status("*", "*"),
                                                         self._on_status)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), ServiceStatus)
        except Exception:
            return
        with self._lock:
            self._statuses[(st.service, str(sample.key_expr).split("/")[1])] = st

    def statuses(self) -> dict[tuple[str, str], ServiceStatus]:
        with self._lock:
            return dict(self._statuses)

    def wait_following(self, timeout_s: float = FOLLOW_DEADLINE_S) -> int:
        """Wait until every bridge follows (or the timeout); how many do."""
        deadline = time.monotonic() + timeout_s
        following = 0
        while time.monotonic() < deadline:
            following = sum(1 for (svc, _), st in self.statuses().items()
                            if svc == "mavlink-bridge" and st.bridge_phase is BridgePhase.FOLLOW)
            if following == self.n:
                break
            time.sleep(0.5)
        return following

    def __exit__(self, *_exc: object) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        if self._sub is not None:
            self._sub.undeclare()
        if self._session is not None:
            self._session.close()


def run_pairs(n: int, duration_s: float, log_dir: Path) -> dict[str, Any]:
    with PairStack(n, log_dir) as stack:
        following = stack.wait_following()
        procs = stack.procs
        cpu0 = {name: _cpu_s(p.pid) for name, p in procs.items()}
        missed0 = {scope: st.counters.get("ticks.missed", 0)
                   for (svc, scope), st in stack.statuses().items() if svc == "safety-filter"}
        t0 = time.monotonic()
        time.sleep(duration_s)
        wall = time.monotonic() - t0
        cpu = {name: (_cpu_s(p.pid) - cpu0[name]) / wall for name, p in procs.items()}
        time.sleep(1.2)  # one more status period
        snap = stack.statuses()
    bridges = [st for (svc, _), st in snap.items() if svc == "mavlink-bridge"]
    p99 = [st.counters.get("e2e_latency_p99_us", 0) / 1000 for st in bridges]
    p50 = [st.counters.get("e2e_latency_p50_us", 0) / 1000 for st in bridges]
    missed = sum(st.counters.get("ticks.missed", 0) - missed0.get(scope, 0)
                 for (svc, scope), st in snap.items() if svc == "safety-filter")
    per_pair_cpu = sum(v for k, v in cpu.items() if k.split("-")[0] in
                       ("tracker", "filter", "bridge")) / n
    return {
        "pairs": n, "processes": len(procs), "following": following,
        "cpu_total_cores": sum(cpu.values()), "cpu_per_pair_cores": per_pair_cpu,
        "cpu_shared_cores": {k: v for k, v in cpu.items() if k in ("router", "sim",
                                                                    "localisation")},
        "e2e_p50_ms_max": max(p50, default=0.0), "e2e_p99_ms_max": max(p99, default=0.0),
        "filter_missed_ticks": missed, "measured_s": wall,
    }


def run(*, pairs: list[int], duration_s: float, out_dir: Path,
        stop_when_doubled: bool = True) -> dict[str, Any]:
    """Each N in turn; with ``stop_when_doubled``, none after the first N whose e2e p99 is
    twice the first N's (the issue's "up to 32, or where p99 doubles")."""
    results: list[dict[str, Any]] = []
    for n in pairs:
        r = run_pairs(n, duration_s, out_dir / f"logs-{n}")
        base = results[0]["e2e_p99_ms_max"] if results else r["e2e_p99_ms_max"]
        r["p99_ratio_to_first"] = r["e2e_p99_ms_max"] / base if base else float("nan")
        results.append(r)
        print(f"bench scale: N={n}: e2e p99 {r['e2e_p99_ms_max']:.1f} ms "
              f"(x{r['p99_ratio_to_first']:.2f}), {r['cpu_per_pair_cores']:.2f} cores/pair",
              file=sys.stderr, flush=True)
        if stop_when_doubled and r["p99_ratio_to_first"] >= 2.0:
            break
    doubled = next((r["pairs"] for r in results if r["p99_ratio_to_first"] >= 2.0), None)
    _plot(results, out_dir)
    return {"baseline": f"N = {pairs[0]} in the same run", "results": results,
            "pairs_asked": pairs, "stop_when_doubled": stop_when_doubled,
            "p99_doubles_at_n": doubled, "duration_s": duration_s}


def _plot(results: list[dict[str, Any]], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    n = [r["pairs"] for r in results]
    ax.plot(n, [r["e2e_p50_ms_max"] for r in results], "o-", label="e2e p50 (worst pair)")
    ax.plot(n, [r["e2e_p99_ms_max"] for r in results], "s-", label="e2e p99 (worst pair)")
    ax.set_xlabel("follower/target pairs")
    ax.set_ylabel("latency (ms)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "scale_latency_vs_pairs.png", dpi=110)
    plt.close(fig)


def summary(doc: dict[str, Any]) -> str:
    n = doc.get("p99_doubles_at_n")
    return (f"e2e p99 doubles at N = {n}" if n else "e2e p99 did not double over the Ns run")


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["pairs", "procs", "following", "CPU total (cores)", "CPU/pair (cores)",
               "e2e p50 ms (worst)", "e2e p99 ms (worst)", "p99 ×N=first", "missed ticks"]
    rows = [[r["pairs"], r["processes"], r["following"], f"{r['cpu_total_cores']:.2f}",
             f"{r['cpu_per_pair_cores']:.3f}", f"{r['e2e_p50_ms_max']:.1f}",
             f"{r['e2e_p99_ms_max']:.1f}", f"{r['p99_ratio_to_first']:.2f}",
             r["filter_missed_ticks"]] for r in doc["results"]]
    return headers, rows
