"""Small operator tools: ``safefollow echo`` (decoded messages) and ``safefollow alive``."""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from schemas import SourceSelection, encode
from schemas.codec import PayloadError, decode, decode_any
from schemas.keys import InvalidKeyError, check_chunk
from services.runtime import RuntimeSettings, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.service import build_zenoh_config


def _settings(args: object) -> RuntimeSettings:
    from pydantic import BaseModel, ConfigDict

    class _Cfg(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        runtime: RuntimeSettings = RuntimeSettings()

    return load_config(
        _Cfg, getattr(args, "config", None), overrides=runtime_overrides(args)
    ).runtime  # type: ignore[arg-type]


def echo_main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow echo", "print decoded messages as JSON lines")
    parser.add_argument("key", nargs="?", help="key expression (default <prefix>/**)")
    parser.add_argument("--count", type=int, default=0, help="exit after N messages")
    parser.add_argument("--timeout", type=float, default=0.0, help="exit after S seconds")
    args = parser.parse_args(list(argv))
    settings = _settings(args)
    key = args.key or settings.keys().everything()
    done = threading.Event()
    seen = 0
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal seen
        try:
            msg = decode_any(sample.payload.to_bytes())
            line = {
                "key": str(sample.key_expr),
                "schema": msg.schema_id(),
                **msg.model_dump(mode="json"),
            }
        except PayloadError as exc:
            line = {"key": str(sample.key_expr), "error": str(exc)}
        with lock:
            print(json.dumps(line), flush=True)
            seen += 1
            if args.count and seen >= args.count:
                done.set()

    deadline = time.monotonic() + args.timeout if args.timeout > 0 else None
    with zenoh.open(build_zenoh_config(settings.zenoh)) as session:
        sub = session.declare_subscriber(key, on_sample)
        try:
            while not done.wait(0.1):
                if deadline is not None and time.monotonic() > deadline:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    return 0 if (not args.count or seen >= args.count) else 1


def alive_main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow alive", "list live service instances")
    parser.add_argument("--wait", type=float, default=1.0, help="seconds to wait for replies")
    parser.add_argument("--expect", metavar="SERVICE",
                        help="exit 1 unless this service is alive (for health checks)")
    args = parser.parse_args(list(argv))
    settings = _settings(args)
    keys = settings.keys()
    with zenoh.open(build_zenoh_config(settings.zenoh)) as session:
        time.sleep(min(args.wait, 0.5))  # let the session meet its peers before asking
        found = []
        for reply in session.liveliness().get(keys.alive("*", "*"), timeout=args.wait):
            if reply.ok is not None:
                found.append(keys.parse_alive(str(reply.ok.key_expr)))
    for service, instance in sorted(found):
        print(f"{service}\t{instance}")
    if not found:
        print("no live services", file=sys.stderr)
    if args.expect and args.expect not in {service for service, _ in found}:
        print(f"safefollow alive: {args.expect!r} is not alive", file=sys.stderr)
        return 1
    return 0


def source_main(argv: Sequence[str]) -> int:
    parser = service_parser(
        "safefollow source", "get or set the localisation source a follower's tracker uses"
    )
    parser.add_argument("action", choices=["get", "set"])
    parser.add_argument("follower")
    parser.add_argument("source", nargs="?")
    parser.add_argument("--timeout", type=float, default=3.0)
    args = parser.parse_args(list(argv))
    if args.action == "set" and not args.source:
        parser.error("'set' needs a source name")
    settings = _settings(args)
    keys = settings.keys()
    try:  # a bad name is a usage error (one line, exit 2), not a traceback
        key = keys.config_localisation(args.follower)
        if args.source:
            check_chunk(args.source, "source")
    except InvalidKeyError as exc:
        parser.error(str(exc))
    payload = None
    if args.action == "set":
        payload = encode(
            SourceSelection(
                stamp=time.time(),
                follower=args.follower,
                source=args.source,
                requested_by="safefollow source set",
            )
        )
    with zenoh.open(build_zenoh_config(settings.zenoh)) as session:
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:
            replies = list(session.get(key, payload=payload, timeout=min(1.0, args.timeout)))
            for reply in replies:
                if reply.ok is not None:
                    try:
                        sel = decode(reply.ok.payload.to_bytes(), SourceSelection)
                    except PayloadError as exc:
                        print(f"safefollow source: bad reply: {exc}", file=sys.stderr)
                        return 1
                    print(f"{sel.follower}\t{sel.source}")
                    return 0
                print(
                    f"safefollow source: {reply.err.payload.to_bytes().decode(errors='replace')}",
                    file=sys.stderr,
                )
                return 1
            time.sleep(0.2)  # no tracker answered yet: it may still be joining
    print(f"safefollow source: no tracker answered on {key}", file=sys.stderr)
    return 1


def _openssl(*args: str) -> None:
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        raise RuntimeError("openssl is not installed (Debian: apt-get install openssl)")
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def make_tls_set(directory: Path, names: Sequence[str], days: int = 365) -> None:
    """A CA and one certificate per name (CN = name, SAN localhost/127.0.0.1 + name) for zenoh
    (mutual) TLS; private keys mode 600."""
    import os

    directory.mkdir(parents=True, exist_ok=True)
    ca_key, ca_pem = directory / "ca.key", directory / "ca.pem"
    if not ca_pem.exists():
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                 "-nodes", "-keyout", str(ca_key), "-out", str(ca_pem), "-days", str(days),
                 "-subj", "/CN=safefollow-ca")
        os.chmod(ca_key, 0o600)
    for name in names:
        key, csr, pem = (directory / f"{name}.{ext}" for ext in ("key", "csr", "pem"))
        ext = directory / f"{name}.ext"
        ext.write_text(f"subjectAltName=DNS:localhost,DNS:{name},IP:127.0.0.1\n")
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        os.chmod(key, 0o600)
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key),
                 "-CAcreateserial", "-out", str(pem), "-days", str(days), "-extfile", str(ext))
        csr.unlink()
        ext.unlink()


def keys_main(argv: Sequence[str]) -> int:
    """``safefollow keys init DIR [--tls NAME ...]``: key material for one deployment."""
    from services.runtime.args import _Parser
    from services.runtime.auth import write_key

    parser = _Parser(prog="safefollow keys", description="make keys for a deployment")
    parser.add_argument("action", choices=["init"])
    parser.add_argument("directory")
    parser.add_argument("--tls", nargs="*", metavar="NAME",
                        help="also a CA and a certificate per NAME for zenoh mutual TLS")
    args = parser.parse_args(list(argv))
    directory = Path(args.directory)
    path = directory / "command.key"
    try:
        write_key(path)
    except FileExistsError:
        print(f"safefollow keys: {path} exists; not overwritten", file=sys.stderr)
        return 2
    print(f"wrote {path} (mode 600). Give it to the safety filter and the bridge only:\n"
          f"  SAFEFOLLOW__RUNTIME__COMMAND_KEY_FILE={path.resolve()}")
    if args.tls is not None:
        try:
            make_tls_set(directory / "tls", args.tls or ["router", "vehicle", "ground"])
        except (RuntimeError, OSError) as exc:
            print(f"safefollow keys: {exc}", file=sys.stderr)
            return 1
        print(f"wrote a CA and certificates under {directory / 'tls'} (see docs/safety.md)")
    return 0
