"""The dataflow contract: typed topics, every node's declaration, the compose file, the shells.

The declarations (services/<name>/dataflow.py, schemas/dataflow.py) are checked against each
other, against deploy/compose.yaml's ``x-inputs``/``x-outputs``, and against the publish and
subscribe calls the shells actually make (read from their source by ``ast``).
"""

from __future__ import annotations

import ast
import functools
import itertools
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
import zenoh

from schemas.codec import PayloadError, PayloadErrorKind, encode
from schemas.dataflow import (
    CLI_DATAFLOW,
    CLI_NODE,
    DECLARATION_MODULES,
    EVERYTHING,
    ServiceDataflow,
    load,
    render_into,
)
from schemas.keys import Keys
from schemas.models import Message, SafeCommand, VelocityCommand
from schemas.topics import (
    ALL_SPECS,
    SAFE_COMMAND,
    SPECS_BY_KEYS_METHOD,
    SPECS_BY_NAME,
    SPECS_BY_TOPICS_METHOD,
    TOPICS,
    TopicSpec,
)
from services.runtime import RuntimeSettings, ServiceRuntime

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "deploy" / "compose.yaml"
ARCHITECTURE = REPO / "docs" / "architecture.md"

NODES = load()
BY_NAME = {n.service: n for n in NODES}


def sample_key(spec: TopicSpec[Message]) -> str:
    """One concrete key of the family, every parameter an ordinary name."""
    return spec.at(Keys(), *("x" for _ in spec.params)).key


def intersects(a: str, b: str) -> bool:
    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


# ---- topics ------------------------------------------------------------------------------


def test_that_no_two_topic_families_share_a_key() -> None:
    for a, b in itertools.permutations(ALL_SPECS, 2):
        assert not intersects(sample_key(a), b.pattern()), (a.name, b.name)


def test_that_a_topic_builds_the_key_of_its_family_and_carries_its_model() -> None:
    topic = TOPICS.safe_command("follower")
    assert topic.key == Keys().cmd_safe("follower")
    assert topic.model is SafeCommand
    assert topic.spec is SAFE_COMMAND
    assert intersects(topic.key, SAFE_COMMAND.pattern())
    with pytest.raises(TypeError, match="takes"):
        SAFE_COMMAND.at(Keys(), "follower", "extra")


def _velocity_command() -> VelocityCommand:
    return VelocityCommand(
        stamp=1.0,
        follower="follower",
        velocity_ned_mps=(1.0, 0.0, 0.0),
        law="follow",
        input_stamp=1.0,
    )


def test_that_a_topic_refuses_to_encode_or_decode_another_model() -> None:
    topic = TOPICS.safe_command("follower")
    with pytest.raises(TypeError, match="SafeCommand, got VelocityCommand"):
        topic.encode(_velocity_command())  # type: ignore[arg-type]
    with pytest.raises(PayloadError) as err:
        topic.decode(encode(_velocity_command()))
    assert err.value.kind is PayloadErrorKind.WRONG_SCHEMA


def test_that_the_runtime_refuses_a_message_or_model_that_is_not_the_topics() -> None:
    rt = ServiceRuntime("contract-test", RuntimeSettings(), install_signals=False)
    topic = rt.topics.safe_command("follower")
    with pytest.raises(TypeError, match="SafeCommand, got VelocityCommand"):
        rt.publish(topic, _velocity_command())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="carries SafeCommand, not VelocityCommand"):
        rt.mailbox(topic, VelocityCommand)  # type: ignore[call-overload]
    with pytest.raises(TypeError, match="carries SafeCommand"):
        rt.publisher(topic, VelocityCommand)  # type: ignore[call-overload]
    with pytest.raises(TypeError, match="needs its model"):
        rt.mailbox(topic.key)  # type: ignore[call-overload]


# ---- the declarations ----------------------------------------------------------------------


def test_that_every_input_has_a_producer_of_the_same_model() -> None:
    for node in NODES:
        for spec in node.input_specs():
            if spec is EVERYTHING:
                continue
            found = []
            for producer in NODES:
                for out in producer.output_specs():
                    if intersects(sample_key(out), spec.pattern()):
                        assert out.model is spec.model, (node.service, spec.name, out.name)
                        found.append(producer.service)
            assert found, f"{node.service} subscribes {spec.name!r}, which nobody publishes"


def test_that_every_service_package_declares_its_node() -> None:
    assert [n.service for n in NODES] == [*DECLARATION_MODULES, CLI_NODE]
    for node in NODES[:-1]:
        assert node.package.startswith("services."), node
        assert (REPO / node.package.replace(".", "/") / "dataflow.py").is_file()
    # Every service shell belongs to a declared node (the runtime is every service's, not one).
    declared = {n.package for n in NODES[:-1]} | {"services.runtime"}
    shells = {f"services.{p.parent.name}" for p in (REPO / "services").glob("*/service.py")}
    assert shells <= declared, f"shells without a dataflow declaration: {shells - declared}"


# ---- the compose file ----------------------------------------------------------------------


def compose_services() -> dict[str, dict]:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def code_node_of(service: dict) -> ServiceDataflow:
    """The node a compose service runs, by its command (``safefollow service NAME``)."""
    command = service["command"]
    assert command[0] == "safefollow", command
    name = command[2] if command[1] == "service" else command[1]
    assert name in BY_NAME, f"compose runs {name!r}, which declares no dataflow"
    return BY_NAME[name]


def producer_refs(value: object) -> list[str]:
    return [value] if isinstance(value, str) else list(value)  # type: ignore[arg-type]


def test_that_the_compose_file_declares_what_the_code_declares() -> None:
    services = compose_services()
    for name, service in services.items():
        node = code_node_of(service)
        inputs = {p.spec.name for p in node.inputs}
        outputs = {p.spec.name for p in node.outputs}
        assert set(service["x-inputs"]) == inputs, name
        assert set(service["x-outputs"]) == outputs, name
    run = {code_node_of(s).service for s in services.values()}
    assert run == set(DECLARATION_MODULES), "a declared node that compose never starts"


def test_that_every_compose_input_names_all_its_producers_and_only_real_ones() -> None:
    services = compose_services()
    outputs = {n: set(s["x-outputs"]) for n, s in services.items()}
    outputs[CLI_NODE] = {p.spec.name for p in CLI_DATAFLOW.outputs}
    for name, service in services.items():
        for topic, refs in service["x-inputs"].items():
            if topic == EVERYTHING.name:
                assert refs == "any", name
                continue
            assert topic in SPECS_BY_NAME, f"{name}: unknown topic {topic!r}"
            listed = set()
            for ref in producer_refs(refs):
                producer, _, produced = ref.partition("/")
                assert produced == topic, f"{name}: {topic} fed by {ref}"
                assert topic in outputs.get(producer, set()), f"{name}: {ref} is not produced"
                listed.add(producer)
            every = {p for p, outs in outputs.items() if topic in outs}
            assert listed == every, f"{name}.{topic}: producers {listed} != {every}"


# ---- the shells ----------------------------------------------------------------------------

OUT_CALLS = frozenset({"publisher", "publish", "put", "get"})
IN_CALLS = frozenset({"subscribe", "mailbox", "inbox", "queryable", "declare_subscriber"})
MODEL_CALLS = frozenset({"publisher", "subscribe", "mailbox", "inbox"})
KEY_RECEIVERS = frozenset({"keys", "_keys"})
TOPIC_RECEIVERS = frozenset({"topics", "TOPICS", "_topics"})


@dataclass(frozen=True)
class Use:
    where: str
    spec: TopicSpec[Message]
    direction: str  # "out", "in", or "ref" (a key built for something else: a query reply)
    model: str | None  # the model named next to the key (the older call form), if any


def _receiver(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Call):  # settings.keys().truth(...)
        return _receiver(node.func)
    return None


def _spec_of(node: ast.expr) -> TopicSpec[Message] | None:
    """The topic family a ``keys.<method>(...)`` or ``topics.<method>(...)`` call builds."""
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
        return None
    receiver, method = _receiver(node.func.value), node.func.attr
    if receiver in KEY_RECEIVERS:
        if method == "everything":
            return EVERYTHING
        return SPECS_BY_KEYS_METHOD.get(method)
    if receiver in TOPIC_RECEIVERS:
        return SPECS_BY_TOPICS_METHOD.get(method)
    return None


def _own_nodes(scope: ast.AST) -> list[ast.AST]:
    """The nodes of one function (or module) body, not those of functions defined inside it."""
    out, todo = [], list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        out.append(node)
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            todo.extend(ast.iter_child_nodes(node))
    return out


def _variables(nodes: list[ast.AST]) -> dict[str, ast.Call]:
    """Names bound exactly once in this scope, to a key or topic builder call."""
    bound: dict[str, list[ast.expr]] = {}
    for node in nodes:
        if isinstance(node, ast.Assign):
            for target in node.targets:
                if isinstance(target, ast.Name):
                    bound.setdefault(target.id, []).append(node.value)
    return {
        name: values[0]
        for name, values in bound.items()
        if len(values) == 1 and _spec_of(values[0]) is not None
    }


def scan(source: str, where: str) -> list[Use]:
    """Every key or topic a module builds, and how it uses it (per function scope)."""
    tree = ast.parse(source)
    scopes = [tree, *(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef))]
    uses: list[Use] = []
    claimed: set[int] = set()
    builders: list[ast.Call] = []
    for scope in scopes:
        nodes = _own_nodes(scope)
        variables = _variables(nodes)
        for node in nodes:
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
                continue
            if _spec_of(node) is not None:
                builders.append(node)
            if node.func.attr not in OUT_CALLS | IN_CALLS or not node.args:
                continue
            first = node.args[0]
            if isinstance(first, ast.Name) and first.id in variables:
                first = variables[first.id]
            spec = _spec_of(first)
            if spec is None:
                continue
            claimed.add(id(first))
            direction = "out" if node.func.attr in OUT_CALLS else "in"
            model = None
            second = node.args[1] if len(node.args) > 1 else None
            # The older form names the model second (a class); the topic form, a callback.
            if (
                node.func.attr in MODEL_CALLS
                and isinstance(second, ast.Name)
                and second.id[0].isupper()
            ):
                model = second.id
            uses.append(Use(f"{where}:{node.lineno}", spec, direction, model))
    for node in builders:
        if id(node) not in claimed:
            uses.append(Use(f"{where}:{node.lineno}", _spec_of(node), "ref", None))  # type: ignore[arg-type]
    return sorted(uses, key=lambda u: int(u.where.rpartition(":")[2]))


def problems(node: ServiceDataflow, uses: list[Use]) -> list[str]:
    ins, outs = node.input_specs(), node.output_specs()
    found = []
    for use in uses:
        if use.model not in (None, use.spec.model.__name__) and use.spec is not EVERYTHING:
            found.append(f"{use.where}: {use.spec.name} with {use.model}")
        if use.direction == "out" and use.spec not in outs:
            found.append(f"{use.where}: publishes undeclared {use.spec.name}")
        elif use.direction == "in" and use.spec not in ins:
            found.append(f"{use.where}: subscribes undeclared {use.spec.name}")
        elif use.direction == "ref" and use.spec not in (*ins, *outs) and EVERYTHING not in ins:
            found.append(f"{use.where}: uses undeclared {use.spec.name}")
    return found


@functools.cache
def _scan_file(path: Path) -> tuple[Use, ...]:
    return tuple(scan(path.read_text(), str(path.relative_to(REPO))))


def sources_of(paths: list[Path]) -> list[Use]:
    """Every use in these files (each parsed once per test session)."""
    return [use for path in paths for use in _scan_file(path)]


def test_that_each_shell_publishes_and_subscribes_only_declared_topics() -> None:
    for node in NODES[:-1]:
        folder = REPO / node.package.replace(".", "/")
        paths = [p for p in sorted(folder.rglob("*.py")) if p.name != "dataflow.py"]
        uses = sources_of(paths)
        assert problems(node, uses) == [], node.service
        if node.inputs or node.outputs:
            assert any(u.direction in ("in", "out") for u in uses), f"{node.service}: no calls"


def test_that_no_service_shell_names_a_model_beside_a_key() -> None:
    """Shells build their publishers and subscriptions from Topics, so the model cannot be
    named wrong (``rt.mailbox(rt.topics.track(f, t))``, not ``rt.mailbox(key, TrackState)``)."""
    for node in NODES[:-1]:
        folder = REPO / node.package.replace(".", "/")
        paths = [p for p in sorted(folder.rglob("*.py")) if p.name != "dataflow.py"]
        untyped = [f"{u.where}: {u.spec.name} with {u.model}" for u in sources_of(paths) if u.model]
        assert untyped == [], f"{node.service}: use rt.topics.<topic>(...) instead"


def test_that_the_operator_side_uses_only_what_the_cli_node_declares() -> None:
    node_packages = {REPO / n.package.replace(".", "/") for n in NODES[:-1]}
    skip = node_packages | {REPO / "services" / "runtime"}
    paths = [
        p
        for p in sorted([*(REPO / "services").rglob("*.py"), *(REPO / "tools").rglob("*.py")])
        if not any(p.is_relative_to(s) for s in skip)
    ]
    uses = sources_of(paths)
    assert any(u.direction == "out" for u in uses)
    assert problems(CLI_DATAFLOW, uses) == []


def test_that_the_shell_scan_catches_an_undeclared_topic_and_a_wrong_model() -> None:
    node = BY_NAME["safety-filter"]
    source = (
        "def main(rt, keys, cfg):\n"
        "    out = rt.publisher(keys.cmd_safe(cfg.follower), VelocityCommand)\n"
        "    rt.publish(rt.topics.operator(cfg.follower), msg)\n"
        "    key = keys.truth(cfg.target)\n"
        "    rt.mailbox(key, VehicleState)\n"
    )
    found = problems(node, scan(source, "fake.py"))
    assert found == [
        "fake.py:2: cmd/safe with VelocityCommand",
        "fake.py:3: publishes undeclared operator",
        "fake.py:5: subscribes undeclared truth",
    ]


# ---- the document --------------------------------------------------------------------------


def test_that_the_architecture_document_shows_the_declared_dataflow() -> None:
    text = ARCHITECTURE.read_text()
    assert render_into(text, NODES) == text, (
        "docs/architecture.md is stale: python -m schemas.dataflow --write docs/architecture.md"
    )
    assert "```mermaid" in text
