"""``safefollow bench <what>``: benchmarks, each against a baseline measured in the same run.

    safefollow bench qp        [--n N] [--repeat R] [--warmup W] [--modes paper,aware,robust]
    safefollow bench codec     [--n N] [--repeat R] [--warmup W]
    safefollow bench hop       [--n N] [--repeat R] [--warmup W] [--interval S]
    safefollow bench e2e       [--rates 50,100,250] [--hop-json out/bench-hop/hop.json]
    safefollow bench scale     [--pairs 1,2,4,8,16,32] [--duration S] [--all]
    safefollow bench soak      --minutes N [--sample S]  (not in CI)
    safefollow bench lockstep  [--scenarios forward,...] [--modes ...] [--repeat R]
    safefollow bench all       (qp, codec, hop, lockstep, e2e in turn; scale separately)

Each prints a Markdown table and writes ``<what>.json`` (and PNGs where there are figures)
under ``--out`` (default ``out/bench-<what>``). Numbers are p50/p99/max over every repetition;
ratios are per repetition against the baseline (median [min–max]) since this is a shared,
noisy machine. See docs/benchmarks.md for the method and the findings.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from services.bench.common import machine, table, write_json

WHATS = ("qp", "codec", "hop", "e2e", "scale", "soak", "lockstep")


def _csv(kind: Callable[[str], Any]) -> Callable[[str], list[Any]]:
    def parse(text: str) -> list[Any]:
        try:
            return [kind(x) for x in text.split(",") if x.strip()]
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="safefollow bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)

    def common(sp: argparse.ArgumentParser, n: int, repeat: int, warmup: int) -> None:
        sp.add_argument("--out", help="output directory (default out/bench-<what>)")
        sp.add_argument("--n", type=int, default=n, help="samples per case per repetition")
        sp.add_argument("--repeat", type=int, default=repeat, help="repetitions")
        sp.add_argument("--warmup", type=int, default=warmup, help="warm-up calls per case")

    sp = sub.add_parser("qp", help="one safety-filter tick: piqp warm/cold vs closed form")
    common(sp, 1000, 5, 200)
    sp.add_argument("--modes", type=_csv(str), default=["paper", "aware", "robust"])
    sp.add_argument("--rows", type=_csv(int), default=[1, 4, 16, 64],
                    help="barrier row counts for the piqp scaling cases")
    sp = sub.add_parser("tick", help="the robust filter's tick on inputs recorded in lock-step")
    sp.add_argument("--out", help="output directory (default out/bench-tick)")
    sp.add_argument("--repeat", type=int, default=3, help="repetitions")
    sp.add_argument("--scenarios", type=_csv(str), default=["forward", "backward", "turns",
                                                            "erratic"])
    sp.add_argument("--sources", type=_csv(str), default=["mocap", "gps", "uips"])
    sp.add_argument("--seed", type=int, default=0)
    sp = sub.add_parser("codec", help="encode+validate+decode per message type vs raw msgpack")
    common(sp, 200, 5, 200)
    sp.add_argument("--batch", type=int, default=20, help="calls per timed sample")
    sp = sub.add_parser("hop", help="one zenoh hop between processes: codec vs raw put")
    common(sp, 1000, 3, 100)
    sp.add_argument("--interval", type=float, default=0.004, help="pause between pings (s)")
    sp = sub.add_parser("e2e", help="sample → tracker → filter → bridge latency, per filter rate")
    sp.add_argument("--out", help="output directory (default out/bench-e2e)")
    sp.add_argument("--rates", type=_csv(float), default=[50.0, 100.0, 250.0])
    sp.add_argument("--hop-json", default="out/bench-hop/hop.json",
                    help="bench hop result to compare with (measured now if missing)")
    sp.add_argument("--timeout", type=float, default=150.0, help="per run (s)")
    sp.add_argument("--triggers", type=_csv(str), default=["measurement", "clock"],
                    help="pipeline triggers to run (measurement: event-driven, the default; clock: "
                         "every stage on its fixed-rate loop, the before)")
    sp = sub.add_parser("scale", help="N follower/target pairs at 50 Hz, CPU per process")
    sp.add_argument("--out", help="output directory (default out/bench-scale)")
    sp.add_argument("--pairs", type=_csv(int), default=[1, 2, 4, 8, 16, 32])
    sp.add_argument("--duration", type=float, default=20.0, help="measured seconds per N")
    sp.add_argument("--all", dest="stop_when_doubled", action="store_false",
                    help="run every N (default: stop after the N where e2e p99 doubles)")
    sp = sub.add_parser("soak", help="one pair flown for N minutes: RSS, missed deadlines, e2e")
    sp.add_argument("--out", help="output directory (default out/bench-soak)")
    sp.add_argument("--minutes", type=float, required=True)
    sp.add_argument("--sample", type=float, default=60.0, help="seconds between samples")
    sp = sub.add_parser("lockstep", help="simulated s per wall s of the lock-step evaluation")
    common(sp, 1, 3, 1)
    sp.add_argument("--scenarios", type=_csv(str), default=["forward", "erratic"])
    sp.add_argument("--modes", type=_csv(str), default=["paper", "aware", "robust"])
    sp.add_argument("--profile", action="store_true", help="also cProfile one run")
    sp = sub.add_parser("all", help="every bench in turn, default settings")
    sp.add_argument("--out", default="out", help="parent directory (default out)")
    return p


def _finish(what: str, out_dir: Path, doc: dict[str, Any], headers: list[str],
            rows: list[list[Any]], wall_s: float, extra: str = "") -> int:
    doc = {"bench": what, "machine": machine(), "wall_s": wall_s, **doc}
    path = write_json(out_dir, what, doc)
    print(f"## bench {what}  (baseline: {doc.get('baseline')})\n")
    print(table(headers, rows))
    if extra:
        print("\n" + extra)
    print(f"\nwrote {path}  ({wall_s:.1f} s)")
    return 0


def run_one(what: str, args: argparse.Namespace) -> int:
    out_dir = Path(args.out or f"out/bench-{what}")
    t0 = time.perf_counter()
    extra = ""
    if what == "qp":
        from services.bench import qp as mod

        doc = mod.run(n=args.n, repeat=args.repeat, warmup=args.warmup,
                      modes=tuple(args.modes), row_counts=tuple(args.rows))
    elif what == "tick":
        from services.bench import tick as mod  # type: ignore[no-redef]

        doc = mod.run(scenarios=args.scenarios, sources=args.sources, repeat=args.repeat,
                      seed=args.seed)
        extra = mod.summary(doc)
    elif what == "codec":
        from services.bench import codec as mod  # type: ignore[no-redef]

        doc = mod.run(n=args.n, repeat=args.repeat, warmup=args.warmup, batch=args.batch)
    elif what == "hop":
        from services.bench import hop as mod  # type: ignore[no-redef]

        doc = mod.run(n=args.n, repeat=args.repeat, warmup=args.warmup,
                      interval_s=args.interval)
    elif what == "e2e":
        from services.bench import e2e as mod  # type: ignore[no-redef]

        doc = mod.run(rates=args.rates, out_dir=out_dir, hop_json=Path(args.hop_json),
                      timeout_s=args.timeout, triggers=args.triggers)
        extra = mod.summary(doc)
    elif what == "scale":
        from services.bench import scale as mod  # type: ignore[no-redef]

        doc = mod.run(pairs=args.pairs, duration_s=args.duration, out_dir=out_dir,
                      stop_when_doubled=args.stop_when_doubled)
        extra = mod.summary(doc)
    elif what == "soak":
        from services.bench import soak as mod  # type: ignore[no-redef]

        doc = mod.run(minutes=args.minutes, sample_s=args.sample, out_dir=out_dir)
        extra = mod.summary(doc)
    elif what == "lockstep":
        from services.bench import lockstep as mod  # type: ignore[no-redef]

        doc = mod.run(scenarios=args.scenarios, modes=args.modes, repeat=args.repeat,
                      warmup=args.warmup, profile=args.profile, out_dir=out_dir)
        extra = mod.summary(doc)
    else:  # pragma: no cover - argparse restricts it
        raise ValueError(what)
    headers, rows = mod.table_rows(doc)
    return _finish(what, out_dir, doc, headers, rows, time.perf_counter() - t0, extra)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.what == "all":
        rc = 0
        for what in ("qp", "tick", "codec", "hop", "lockstep", "e2e"):
            sub_args = _parser().parse_args([what, "--out", str(Path(args.out) / f"bench-{what}")])
            rc |= run_one(what, sub_args)
        return rc
    return run_one(args.what, args)


if __name__ == "__main__":
    sys.exit(main())
