"""Native multi-process launch from ``deploy/compose.yaml`` (the one list of what runs).

:func:`load_stack` reads the compose file with variable interpolation (``${VAR:-default}``),
and :class:`Launcher` starts each service as a local process in dependency order, waits until
its liveliness token is up before starting the services that depend on it, merges their logs
with a ``name |`` prefix, restarts per the compose ``restart`` policy, and stops everything with
SIGTERM (SIGKILL after the grace period) in reverse order.

Locally the zenoh and MAVLink addresses become loopback ones: the launcher sets
``ZENOH_HOST=127.0.0.1``, ``LISTEN_HOST=127.0.0.1``, ``ROUTER_LISTEN_HOST=127.0.0.1`` and
``MAVLINK_BRIDGE_HOST=127.0.0.1`` for interpolation, unless the caller sets them.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml
import zenoh

from schemas.keys import Keys
from services.runtime.config import ConfigError
from services.runtime.zenoh_config import build_zenoh_config, loopback_peer

REPO = Path(__file__).resolve().parents[2]
DEFAULT_COMPOSE = REPO / "deploy" / "compose.yaml"
# A service that has not shown its liveliness token by then is reported as failed to start.
START_DEADLINE_S = 30.0
RESTART_BACKOFF_S = 0.5
MAX_RESTARTS = 5

LOCAL_DEFAULTS = {
    "ZENOH_HOST": "127.0.0.1",
    "LISTEN_HOST": "127.0.0.1",
    "ROUTER_LISTEN_HOST": "127.0.0.1",
    "MAVLINK_BRIDGE_HOST": "127.0.0.1",
    "VIEW_HOST": "127.0.0.1",
}

def stack_environment(variables: Mapping[str, str]) -> dict[str, str]:
    """The variables a compose file is read with: the caller's environment (compose's own
    rule, so ``D_MIN=6 safefollow up`` works) under the ones the command sets."""
    return {**os.environ, **variables}


_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}|\$\$")


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose-style ``${VAR}``, ``${VAR:-default}`` and ``$$`` in every string of ``value``."""
    if isinstance(value, str):

        def sub(m: re.Match[str]) -> str:
            if m.group(0) == "$$":
                return "$"
            name, default = m.group(1), m.group(2)
            got = env.get(name)
            return got if got not in (None, "") else (default or "")

        return _VAR.sub(sub, value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


@dataclass
class ServiceSpec:
    name: str
    command: list[str]
    environment: dict[str, str]
    depends_on: list[str]
    restart: str  # no | on-failure | always | unless-stopped
    alive_name: str | None  # the liveliness service name it declares
    stop_grace_s: float = 3.0


def _duration_s(text: str | int | float | None, default: float) -> float:
    if text is None:
        return default
    if isinstance(text, int | float):
        return float(text)
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", str(text).strip())
    if not m:
        raise ConfigError(f"compose duration {text!r} not understood")
    scale = {"ms": 0.001, "s": 1.0, "m": 60.0, None: 1.0}[m.group(2)]
    return float(m.group(1)) * scale


def load_stack(path: Path, env: Mapping[str, str]) -> list[ServiceSpec]:
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"compose file {str(path)!r}: {exc}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("services"), dict):
        raise ConfigError(f"compose file {str(path)!r} has no 'services' mapping")
    full_env = {**LOCAL_DEFAULTS, **env}
    # Compose profiles as docker compose reads them: a service with profiles runs only when
    # one is active (COMPOSE_PROFILES), so optional services (the view) are off by default.
    active = set(filter(None, full_env.get("COMPOSE_PROFILES",
                                           os.environ.get("COMPOSE_PROFILES", "")).split(",")))
    specs = []
    for name, svc in raw["services"].items():
        if isinstance(svc, dict) and svc.get("profiles") and not active & set(svc["profiles"]):
            continue
        svc = interpolate(svc, full_env)
        command = svc.get("command")
        if not isinstance(command, list) or not command:
            raise ConfigError(f"compose service {name!r}: 'command' must be a non-empty list")
        environment = svc.get("environment") or {}
        if isinstance(environment, list):
            environment = dict(item.split("=", 1) for item in environment)
        depends = svc.get("depends_on") or []
        if isinstance(depends, dict):
            depends = list(depends)
        specs.append(
            ServiceSpec(
                name=name,
                command=[str(c) for c in command],
                environment={str(k): str(v) for k, v in environment.items()},
                depends_on=list(depends),
                restart=str(svc.get("restart", "no")),
                alive_name=svc.get("x-safefollow-alive"),
                stop_grace_s=_duration_s(svc.get("stop_grace_period"), 3.0),
            )
        )
    return topological(specs)


def topological(specs: list[ServiceSpec]) -> list[ServiceSpec]:
    by_name = {s.name: s for s in specs}
    order: list[ServiceSpec] = []
    state: dict[str, int] = {}

    def visit(name: str, trail: tuple[str, ...]) -> None:
        if name not in by_name:
            raise ConfigError(f"service {trail[-1]!r} depends on unknown service {name!r}")
        if state.get(name) == 1:
            raise ConfigError(f"dependency cycle: {' -> '.join((*trail, name))}")
        if state.get(name) == 2:
            return
        state[name] = 1
        for dep in by_name[name].depends_on:
            visit(dep, (*trail, name))
        state[name] = 2
        order.append(by_name[name])

    for s in specs:
        visit(s.name, (s.name,))
    return order


@dataclass
class Running:
    spec: ServiceSpec
    proc: subprocess.Popen[bytes]
    restarts: int = 0
    started_mono: float = field(default_factory=time.monotonic)
    pump: threading.Thread | None = None


class Launcher:
    """Start, watch, restart and stop a stack of local processes."""

    def __init__(
        self,
        specs: list[ServiceSpec],
        *,
        zenoh_endpoint: str,
        prefix: str = "safefollow",
        log_sink: IO[str] | None = None,
        log_dir: Path | None = None,
        only: set[str] | None = None,
        on_event: Callable[[str], None] | None = None,
        extra_env: Mapping[str, str] | None = None,
    ) -> None:
        self.extra_env = dict(extra_env or {})
        self.specs = [s for s in specs if only is None or s.name in only]
        self.keys = Keys(prefix)
        self.endpoint = zenoh_endpoint
        self.log_sink = log_sink if log_sink is not None else sys.stdout
        self.log_dir = log_dir
        self.running: dict[str, Running] = {}
        self.stopping = threading.Event()
        self._alive: dict[str, set[str]] = {}
        self._alive_lock = threading.Lock()
        self._alive_changed = threading.Condition(self._alive_lock)
        self._sink_lock = threading.Lock()
        self.on_event = on_event or (lambda _msg: None)
        self.events: list[tuple[float, str]] = []
        self._session: zenoh.Session | None = None
        self._watcher: threading.Thread | None = None

    # ---- liveliness -------------------------------------------------------------------------

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            service, instance = self.keys.parse_alive(str(sample.key_expr))
        except ValueError:
            return
        with self._alive_changed:
            instances = self._alive.setdefault(service, set())
            if sample.kind == zenoh.SampleKind.PUT:
                instances.add(instance)
            else:
                instances.discard(instance)
            self._alive_changed.notify_all()

    def alive(self, service: str) -> bool:
        with self._alive_lock:
            return bool(self._alive.get(service))

    def wait_alive(self, service: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._alive_changed:
            while not self._alive.get(service):
                left = deadline - time.monotonic()
                if left <= 0 or self.stopping.is_set():
                    return False
                self._alive_changed.wait(min(left, 0.2))
        return True

    # ---- processes --------------------------------------------------------------------------

    def _log(self, line: str) -> None:
        with self._sink_lock:
            self.log_sink.write(line if line.endswith("\n") else line + "\n")
            self.log_sink.flush()

    def event(self, text: str) -> None:
        self.events.append((time.time(), text))
        self._log(f"launcher | {text}")
        self.on_event(text)

    def _pump(self, name: str, stream: IO[bytes], file: IO[bytes] | None) -> None:
        width = max(len(s.name) for s in self.specs)
        for raw in iter(stream.readline, b""):
            if file is not None:
                file.write(raw)
                file.flush()
            self._log(f"{name:<{width}} | {raw.decode(errors='replace').rstrip()}")
        stream.close()

    def _spawn(self, spec: ServiceSpec, restarts: int = 0) -> Running:
        command = list(spec.command)
        if command[0] == "safefollow":  # run our CLI with this interpreter, no PATH needed
            command = [sys.executable, "-m", "services.cli", *command[1:]]
        env = {**os.environ, **spec.environment, **self.extra_env, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            cwd=REPO,
            start_new_session=True,
        )
        file = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            file = (self.log_dir / f"{spec.name}.log").open("ab")
        assert proc.stdout is not None
        pump = threading.Thread(target=self._pump, args=(spec.name, proc.stdout, file), daemon=True)
        pump.start()
        return Running(spec, proc, restarts=restarts, pump=pump)

    def start(self) -> None:
        """Start every service in dependency order, each once its dependencies are alive."""
        # A peer: it must open before the router it is about to start (a client could not).
        self._session = zenoh.open(build_zenoh_config(loopback_peer(self.endpoint)))
        self._alive_sub = self._session.liveliness().declare_subscriber(
            self.keys.alive("*", "*"), self._on_alive, history=True
        )
        for spec in self.specs:
            for dep in spec.depends_on:
                dep_spec = next((s for s in self.specs if s.name == dep), None)
                if dep_spec is None or dep_spec.alive_name is None:
                    continue
                if not self.wait_alive(dep_spec.alive_name, START_DEADLINE_S):
                    raise RuntimeError(
                        f"{dep!r} (needed by {spec.name!r}) not alive after {START_DEADLINE_S} s"
                    )
            self.running[spec.name] = self._spawn(spec)
            self.event(f"started {spec.name} (pid {self.running[spec.name].proc.pid})")
        for spec in self.specs:
            if spec.alive_name and not self.wait_alive(spec.alive_name, START_DEADLINE_S):
                raise RuntimeError(f"{spec.name!r} not alive after {START_DEADLINE_S} s")
        self._watcher = threading.Thread(target=self._watch, name="launcher-watch", daemon=True)
        self._watcher.start()

    def _watch(self) -> None:
        while not self.stopping.wait(0.1):
            for name, run in list(self.running.items()):
                rc = run.proc.poll()
                if rc is None or self.stopping.is_set():
                    continue
                policy = run.spec.restart
                restart = policy in {"always", "unless-stopped"} or (
                    policy == "on-failure" and rc != 0
                )
                if restart and run.restarts < MAX_RESTARTS:
                    self.event(f"{name} exited with {rc}; restarting ({policy})")
                    time.sleep(RESTART_BACKOFF_S)
                    if not self.stopping.is_set():
                        self.running[name] = self._spawn(run.spec, run.restarts + 1)
                        self.event(f"restarted {name} (pid {self.running[name].proc.pid})")
                else:
                    self.event(f"{name} exited with {rc}; not restarted ({policy})")
                    del self.running[name]

    def pid(self, name: str) -> int | None:
        run = self.running.get(name)
        return run.proc.pid if run is not None and run.proc.poll() is None else None

    def signal(self, name: str, signum: int) -> bool:
        pid = self.pid(name)
        if pid is None:
            return False
        os.kill(pid, signum)
        return True

    def stop(self) -> dict[str, int | None]:
        """SIGTERM in reverse order of start, SIGKILL after each service's grace period."""
        self.stopping.set()
        codes: dict[str, int | None] = {}
        for spec in reversed(self.specs):
            run = self.running.get(spec.name)
            if run is None:
                continue
            if run.proc.poll() is None:
                try:
                    os.kill(run.proc.pid, signal.SIGCONT)  # a frozen process cannot exit
                    run.proc.terminate()
                    codes[spec.name] = run.proc.wait(spec.stop_grace_s)
                except subprocess.TimeoutExpired:
                    self.event(f"{spec.name} ignored SIGTERM for {spec.stop_grace_s} s: SIGKILL")
                    run.proc.kill()
                    run.proc.wait(5)
                    codes[spec.name] = None
                except ProcessLookupError:
                    codes[spec.name] = run.proc.poll()
            else:
                codes[spec.name] = run.proc.returncode
            if run.pump is not None:
                run.pump.join(timeout=1.0)
        if self._session is not None:
            self._alive_sub.undeclare()
            self._session.close()
            self._session = None
        return codes
