"""``safefollow sweep``: the command line of the lock-step sweeps (:mod:`.sweeps`)::

    sweep alpha      [--modes paper,aware,robust] [--alphas 0.5,...,2] [--source mocap]
    sweep latency    [--modes ...] [--sources mocap,gps,uips]
    sweep montecarlo --runs N [--sources gps,mocap,uips] [--modes ...] [--seed S]

Runs go to Dask distributed: an embedded cluster of ``--workers`` processes, or the workers of
the scheduler at ``--scheduler tcp://HOST:PORT`` (:mod:`.pool`).

Each writes ``<kind>.json``, ``<kind>.md``, ``<kind>.html``, PNG plots and one
``runs/<label>/metrics.json`` per run under ``--out`` (default ``out/sweep-<kind>``).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

# run_scenario and PipelineTiming are re-exported: the refactor identity check imports them here.
from schemas.models import LocalisationSource, NominalLaw
from services.lockstep.falsify import TargetFamily
from services.lockstep.pool import SchedulerUnreachableError, scheduler_address
from services.lockstep.scenario import PipelineTiming, run_scenario
from services.lockstep.sweeps import PAPER_TABLE_I_M, sweep_alpha, sweep_latency, sweep_montecarlo
from services.safety_filter.config import FilterConfig
from services.sim import trajectories

__all__ = ["PipelineTiming", "main", "run_scenario"]

log = logging.getLogger(__name__)

MODES: tuple[str, ...] = ("paper", "aware", "robust")
# the order of the sweeps' tables: most precise first
SOURCES: tuple[LocalisationSource, ...] = (
    LocalisationSource.MOCAP, LocalisationSource.GPS, LocalisationSource.UIPS
)


def _csv_floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        msg = f"expected comma-separated numbers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def _csv_choices(choices: Sequence[str]) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        items = [x.strip() for x in text.split(",") if x.strip()]
        bad = [x for x in items if x not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"choose from {','.join(choices)}; got {text!r}")
        return items

    return parse


def _scheduler(text: str) -> str:
    try:
        return scheduler_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="safefollow sweep", description="lock-step sweeps of the follower pipeline"
    )
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    modes = _csv_choices(MODES)
    sources = _csv_choices(SOURCES)

    def common(sp: argparse.ArgumentParser, scenario: str, law: str) -> None:
        sp.add_argument("--out", type=Path, default=None, help="output dir (out/sweep-<kind>)")
        sp.add_argument("--modes", type=modes, default=list(MODES), help="paper,aware,robust")
        sp.add_argument("--scenario", choices=trajectories.SCENARIOS, default=scenario)
        sp.add_argument("--law", choices=tuple(NominalLaw), default=law, help="nominal law")
        sp.add_argument(
            "--d-min",
            type=float,
            default=FilterConfig.model_fields["d_min_m"].default,
            help="d_min (m)",
        )
        sp.add_argument(
            "--track", metavar="FILE.csv", help="fly this t_s,north_m,east_m,down_m track (replay)"
        )
        sp.add_argument("--seed", type=int, default=0)
        sp.add_argument("--duration", type=float, default=None, help="cut scenario (s)")
        sp.add_argument(
            "--workers",
            type=int,
            default=min(2, os.cpu_count() or 1),
            help="processes of the embedded Dask cluster",
        )
        sp.add_argument(
            "--scheduler",
            type=_scheduler,
            default=None,
            metavar="tcp://HOST:PORT",
            help="run on this Dask scheduler's workers instead of an embedded cluster",
        )
        sp.add_argument("--no-progress", action="store_true", help="no progress bar")
        sp.add_argument("-v", "--verbose", action="store_true")

    a = sub.add_parser("alpha", help="mean distance vs α beside the paper's Table I")
    common(a, "forward", "paper")
    a.add_argument("--alphas", type=_csv_floats, default=sorted(PAPER_TABLE_I_M))
    a.add_argument("--source", choices=SOURCES, default="mocap")
    lat = sub.add_parser("latency", help="per source: response time, mean distance (Table II)")
    common(lat, "forward", "paper")
    lat.add_argument("--sources", type=sources, default=list(SOURCES))
    lat.add_argument("--alpha", type=float, default=1.0)
    mc = sub.add_parser("montecarlo", help="erratic targets over seeds × sources × modes")
    common(mc, "erratic", "follow")
    mc.add_argument("--runs", type=int, required=True, help="seeds")
    mc.add_argument("--sources", type=sources, default=list(LocalisationSource))
    mc.add_argument("--alpha", type=float, default=1.0)
    mc.add_argument(
        "--targets",
        type=TargetFamily,
        choices=tuple(TargetFamily),
        default=TargetFamily.THREE_D,
        help="3d: seeded 3-D erratic targets from above and below (default); level: --scenario",
    )
    mc.add_argument("--target-duration", type=float, default=12.0, help="3d target track (s)")
    mc.add_argument(
        "--replay-check",
        action="store_true",
        help="robust: also replay every command through a second core (row check; ~+25%% time)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if getattr(args, "runs", 1) < 1 or args.workers < 1:
        log.error("--runs and --workers must be >= 1")
        return 2
    if args.track is not None:
        args.scenario = "replay"  # a track file is flown as the replay scenario
        try:
            trajectories.read_track_csv(args.track)
        except ValueError as exc:
            print(f"safefollow sweep: --track: {exc}", file=sys.stderr)
            return 2
    if args.out is None:
        args.out = Path("out") / f"sweep-{args.kind}"
    args.out.mkdir(parents=True, exist_ok=True)
    kinds: dict[str, Callable[[argparse.Namespace], int]] = {
        "alpha": sweep_alpha,
        "latency": sweep_latency,
        "montecarlo": sweep_montecarlo,
    }
    try:
        return kinds[args.kind](args)
    except SchedulerUnreachableError as exc:
        print(f"safefollow sweep: --scheduler {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
