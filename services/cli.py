"""``safefollow``: the one entry point to every service, tool and evaluation.

Subcommands import their modules lazily so ``safefollow --help`` stays fast and a broken
optional part cannot stop the others. Bad arguments and bad configs end with one clear line on
stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence
from importlib import metadata

from services.runtime.config import ConfigError

EXIT_USAGE = 2

# service name -> "module:function" taking (argv) and returning an exit code.
SERVICES: dict[str, str] = {
    "router": "services.router.service:main",
    "sim": "services.sim.service:main",
    "localisation": "services.localisation.service:main",
    "tracker": "services.tracker.service:main",
    "safety-filter": "services.safety_filter.service:main",
    "mavlink-bridge": "services.mavlink_bridge.service:main",
}

# other subcommands -> ("module:function", help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo-lockstep": (
        "services.lockstep.demo:main",
        "tiny lock-step loop (single integrator) of the paper's three scenarios",
    ),
    "run": ("services.run.flight:run_main", "fly a scenario with every service as a process"),
    "up": ("services.run.flight:up_main", "start the stack (deploy/compose.yaml) as processes"),
    "sweep": ("services.lockstep.sweep:main", "lock-step evaluation: alpha, latency, montecarlo"),
    "falsify": (
        "services.lockstep.falsify:main",
        "CMA-ES adversary: the target track that brings the follower closest",
    ),
    "consistency": (
        "services.evaluation.consistency:main",
        "NEES of the tracker's covariance against the truth, per source",
    ),
    "standoff": (
        "services.evaluation.standoff_floor:main",
        "the robust filter's stand-off floor at rest, and what each assumption costs",
    ),
    "keys": ("services.tools_cli:keys_main", "make a command-signing key for a deployment"),
    "fault": ("services.run.faults:fault_main", "inject a fault into a running stack"),
    "bench": ("services.bench.cli:main", "benchmarks: qp, codec, hop, e2e, scale, lockstep"),
    "source": ("services.tools_cli:source_main", "get or set a follower's localisation source"),
    "echo": ("services.tools_cli:echo_main", "print decoded messages under a key expression"),
    "alive": ("services.tools_cli:alive_main", "list live service instances (liveliness)"),
    "view": ("services.view.service:main", "serve the running stack to Foxglove (read-only)"),
}


def version() -> str:
    try:
        return metadata.version("safefollow")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _resolve(target: str) -> Callable[[list[str]], int]:
    module_name, _, func = target.partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, func)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="safefollow",
        description="Safe drone following: zenoh services, CBF-QP safety filter, MAVLink bridge.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("version", help="print the version")
    service = sub.add_parser("service", help="run one service process", add_help=False)
    service.add_argument("name", choices=sorted(SERVICES), help="service to run")
    for name, (_target, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not args or args[0] in {"-h", "--help"}:
        parser.print_help()
        return 0
    command, rest = args[0], args[1:]
    try:
        if command == "version":
            print(f"safefollow {version()}")
            return 0
        if command == "service":
            if not rest or rest[0] in {"-h", "--help"}:
                print("usage: safefollow service {" + ",".join(sorted(SERVICES)) + "} [options]")
                return 0 if rest else EXIT_USAGE
            name = rest[0]
            if name not in SERVICES:
                choices = ", ".join(sorted(SERVICES))
                print(f"safefollow: unknown service {name!r} (choose: {choices})", file=sys.stderr)
                return EXIT_USAGE
            code = _resolve(SERVICES[name])(rest[1:])
            # The service has closed its session; skip interpreter teardown (module
            # finalisation took 0.2-1.9 s on a loaded machine, against the 1 s stop budget).
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        if command in COMMANDS:
            return _resolve(COMMANDS[command][0])(rest)
        print(f"safefollow: unknown command {command!r}; see 'safefollow --help'", file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as exc:
        print(f"safefollow {command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("services."):
            print(
                f"safefollow {command}: not available in this build ({exc.name})", file=sys.stderr
            )
            return EXIT_USAGE
        raise


if __name__ == "__main__":
    sys.exit(main())
