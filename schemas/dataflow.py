"""The dataflow: what every process subscribes and publishes, declared once in code.

Each service package declares its node in ``services/<name>/dataflow.py`` as a
:class:`ServiceDataflow` (inputs and outputs are :class:`~schemas.topics.TopicSpec` families,
each with the rate or trigger it runs at), the way a dora dataflow declares a node. The compose
file repeats the same declaration as ``x-inputs`` / ``x-outputs`` (``input: producer/output``)
and ``tests/unit/test_dataflow.py`` checks that both agree, that every input has a producer of
the same model, and that each shell's actual publish/subscribe calls use only declared topics.

The diagram and the key table of docs/architecture.md are generated from these declarations::

    python -m schemas.dataflow --write docs/architecture.md   # rewrite the generated blocks
    python -m schemas.dataflow --mermaid                      # print the diagram
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from schemas.keys import Keys
from schemas.models import Message
from schemas.topics import (
    ALL_SPECS,
    FAULT,
    OPERATOR,
    SOURCE_SELECTION,
    STATUS,
    TELEMETRY,
    TRUTH,
    TopicSpec,
)

# A subscription to every key under the prefix (recorders, the live view): any model.
EVERYTHING: TopicSpec[Any] = TopicSpec(
    name="everything",
    model=Message,
    build=Keys.everything,
    params=(),
    doc="every key under the prefix",
)

# The operator's command line is a node too (it is no compose service): its name in the
# compose file's ``x-inputs``.
CLI_NODE = "cli"

# Where each node's declaration lives (module path). The compose file names the same nodes by
# their command (``safefollow service <name>`` or ``safefollow view``).
DECLARATION_MODULES: dict[str, str] = {
    "router": "services.router.dataflow",
    "sim": "services.sim.dataflow",
    "localisation": "services.localisation.dataflow",
    "tracker": "services.tracker.dataflow",
    "safety-filter": "services.safety_filter.dataflow",
    "mavlink-bridge": "services.mavlink_bridge.dataflow",
    "view": "services.view.dataflow",
}


@dataclass(frozen=True)
class Port:
    """One input or output of a node: a topic family and when it flows."""

    spec: TopicSpec[Any]
    when: str = ""  # rate or trigger, for docs/architecture.md
    note: str = ""


@dataclass(frozen=True)
class ServiceDataflow:
    """A node of the dataflow: what one process subscribes and publishes on zenoh.

    ``runtime``: the process runs a :class:`~services.runtime.ServiceRuntime`, which adds the
    implied ports of every service (``status`` out, ``fault`` in). ``links``: what it talks
    besides zenoh (MAVLink), for the diagram.
    """

    service: str
    summary: str
    inputs: tuple[Port, ...] = ()
    outputs: tuple[Port, ...] = ()
    links: tuple[str, ...] = ()
    runtime: bool = True
    package: str = field(default="", compare=False)  # services.<pkg>, filled by load()

    def input_specs(self, *, implied: bool = True) -> tuple[TopicSpec[Any], ...]:
        extra = (FAULT,) if (implied and self.runtime) else ()
        return tuple(p.spec for p in self.inputs) + extra

    def output_specs(self, *, implied: bool = True) -> tuple[TopicSpec[Any], ...]:
        extra = (STATUS,) if (implied and self.runtime) else ()
        return tuple(p.spec for p in self.outputs) + extra


# The operator's command line (``safefollow run``, ``fault``, ``source``, ``echo``): it records
# everything, requests landing and source switches, and injects faults.
CLI_DATAFLOW = ServiceDataflow(
    service=CLI_NODE,
    summary="operator's command line: safefollow run / fault / source / echo",
    inputs=(
        Port(TRUTH, "every sample", "safefollow run scores the flight from the truth"),
        Port(TELEMETRY, "every sample", "safefollow run waits for take-off and landing"),
        Port(STATUS, "every sample", "safefollow run records what each service reports"),
        Port(EVERYTHING, "every sample", "safefollow run records all keys into the MCAP"),
    ),
    outputs=(
        Port(OPERATOR, "on request", "safefollow run lands through the bridge"),
        Port(SOURCE_SELECTION, "on request", "safefollow source set (a query)"),
        Port(FAULT, "on request", "safefollow fault / run --fault"),
    ),
    runtime=False,
)


def load() -> tuple[ServiceDataflow, ...]:
    """Every service node's declaration (imported from its package), then the CLI node."""
    nodes = []
    for name, module_name in DECLARATION_MODULES.items():
        module = importlib.import_module(module_name)
        node = module.DATAFLOW
        if not isinstance(node, ServiceDataflow) or node.service != name:
            raise TypeError(f"{module_name}.DATAFLOW must be the ServiceDataflow of {name!r}")
        package = module_name.rsplit(".", 1)[0]
        nodes.append(
            ServiceDataflow(
                node.service,
                node.summary,
                node.inputs,
                node.outputs,
                node.links,
                node.runtime,
                package,
            )
        )
    return (*nodes, CLI_DATAFLOW)


def producers(nodes: Iterable[ServiceDataflow], spec: TopicSpec[Any]) -> list[str]:
    return [n.service for n in nodes if spec in n.output_specs()]


# ---- generated documentation -------------------------------------------------------------


def _node_id(name: str) -> str:
    return name.replace("-", "_")


def mermaid(nodes: Sequence[ServiceDataflow]) -> str:
    """The dataflow as a mermaid flowchart: one edge per (producer, topic, consumer).

    The implied runtime ports (``status`` to the CLI, ``fault`` from it) are one edge each
    from/to a "every service" box, so the diagram shows the data path, not 20 status arrows.
    """
    lines = ["```mermaid", "flowchart LR"]
    for n in nodes:
        label = n.service if n.service != CLI_NODE else "safefollow CLI"
        shape = f'{_node_id(n.service)}["{label}"]'
        if n.service == CLI_NODE:
            shape = f'{_node_id(n.service)}(["{label}"])'
        lines.append(f"    {shape}")
    if any("MAVLink" in link for n in nodes for link in n.links):
        lines.append('    autopilot[["autopilot: PX4 (SITL, hardware) or the emulation in sim"]]')
    lines.append('    every_service[/"every service (runtime)"/]')
    for producer in nodes:
        for spec in producer.output_specs(implied=False):
            for consumer in nodes:
                if consumer is producer:
                    continue
                inputs = consumer.input_specs(implied=False)
                if spec in inputs:
                    label = f"{spec.name}: {spec.model.__name__}"
                    lines.append(
                        f'    {_node_id(producer.service)} -- "{label}" --> '
                        f"{_node_id(consumer.service)}"
                    )
    for n in nodes:
        for link in n.links:
            if "MAVLink" in link:
                lines.append(f'    {_node_id(n.service)} -. "{link}" .-> autopilot')
    for n in nodes:  # read-only subscribers of every key (the CLI's edges are drawn above)
        if EVERYTHING in n.input_specs(implied=False) and n.service != CLI_NODE:
            lines.append(f'    every_service -. "every key, read-only" .-> {_node_id(n.service)}')
    lines.append(f'    every_service -- "status: ServiceStatus" --> {_node_id(CLI_NODE)}')
    lines.append(f'    {_node_id(CLI_NODE)} -- "fault: FaultCommand" --> every_service')
    lines.append("```")
    return "\n".join(lines)


def key_table(nodes: Sequence[ServiceDataflow]) -> str:
    """Markdown table: key, model, producers, consumers (in node order), what it is."""
    rows = [
        "| key | model | published by | subscribed by | what |",
        "|---|---|---|---|---|",
    ]
    for spec in ALL_SPECS:
        prod = [n.service for n in nodes if spec in n.output_specs()]
        cons = [
            n.service
            for n in nodes
            if spec in n.input_specs() or EVERYTHING in n.input_specs(implied=False)
        ]
        if spec is STATUS:  # the runtime's implied port
            prod = ["every service"]
        if spec is FAULT:
            cons = ["every service", *(c for c in cons if not _has_runtime(nodes, c))]
        rows.append(
            f"| `{spec.template()}` | `{spec.model.__name__}` | {', '.join(prod) or '(none yet)'} "
            f"| {', '.join(cons) or '(none)'} | {spec.doc} |"
        )
    return "\n".join(rows)


def _has_runtime(nodes: Sequence[ServiceDataflow], name: str) -> bool:
    return any(n.service == name and n.runtime for n in nodes)


def port_table(nodes: Sequence[ServiceDataflow]) -> str:
    """Markdown table: per node, each port with its rate or trigger."""
    rows = ["| process | in / out | topic | rate or trigger | note |", "|---|---|---|---|---|"]
    for n in nodes:
        for direction, ports in (("in", n.inputs), ("out", n.outputs)):
            for p in ports:
                rows.append(
                    f"| `{n.service}` | {direction} | `{p.spec.name}` | {p.when} | {p.note} |"
                )
        for link in n.links:
            rows.append(f"| `{n.service}` | link | {link} | | |")
    return "\n".join(rows)


BLOCKS = {"diagram": mermaid, "keys": key_table, "ports": port_table}


def _markers(block: str) -> tuple[str, str]:
    return (
        f"<!-- generated:{block} (python -m schemas.dataflow --write docs/architecture.md) -->",
        f"<!-- end generated:{block} -->",
    )


def render_into(text: str, nodes: Sequence[ServiceDataflow]) -> str:
    """``text`` with every generated block between its markers replaced by a fresh one."""
    for block, render in BLOCKS.items():
        begin, end = _markers(block)
        if begin not in text or end not in text:
            raise ValueError(f"document has no generated {block!r} block ({begin})")
        head, _, rest = text.partition(begin)
        _, _, tail = rest.partition(end)
        text = f"{head}{begin}\n{render(nodes)}\n{end}{tail}"
    return text


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m schemas.dataflow", description=__doc__)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--mermaid", action="store_true", help="print the diagram")
    group.add_argument("--keys", action="store_true", help="print the key table")
    group.add_argument("--write", metavar="DOC", type=Path, help="rewrite DOC's blocks")
    group.add_argument("--check", metavar="DOC", type=Path, help="fail if DOC's are stale")
    args = parser.parse_args(argv)
    nodes = load()
    if args.mermaid:
        print(mermaid(nodes))
    elif args.keys:
        print(key_table(nodes))
    else:
        path: Path = args.write or args.check
        old = path.read_text()
        new = render_into(old, nodes)
        if args.check:
            if new != old:
                print(f"{path}: generated blocks are stale; run --write", file=sys.stderr)
                return 1
            return 0
        path.write_text(new)
    return 0


if __name__ == "__main__":
    # Run the imported module's main: the declarations are instances of *its* classes.
    from schemas.dataflow import main as _main

    raise SystemExit(_main())
