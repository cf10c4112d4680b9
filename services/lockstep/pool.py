"""Running many lock-step runs: a :class:`Job` per run, in worker processes, results in job
order. One broken run is reported in its :class:`JobResult`, never ends the sweep."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

import numpy as np

from services.lockstep.scenario import run_scenario

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Job:
    """One run of a sweep: a label and the keyword arguments of :func:`run_scenario`."""

    label: str
    scenario: str
    kwargs: dict[str, Any]
    keep_trace: bool = False


@dataclass
class JobResult:
    label: str
    config: dict[str, Any]
    metrics: dict[str, Any] | None
    error: str | None = None
    trace: tuple[np.ndarray, np.ndarray] | None = None


def _run_job(job: Job) -> JobResult:
    try:
        r = run_scenario(job.scenario, **job.kwargs)
    except RuntimeError as exc:
        # The trajectory refused to build: it could not keep its own stated bounds.
        cfg = {"scenario": job.scenario, **{k: v for k, v in job.kwargs.items()}}
        return JobResult(
            job.label,
            cfg,
            {"target_out_of_bounds": True, "target_bounds_broken": ["trajectory_refused"]},
            error=f"trajectory: {exc}",
        )
    except Exception as exc:  # one broken run must not end the sweep; it is reported
        log.exception("run %s failed", job.label)
        cfg = {"scenario": job.scenario, **{k: v for k, v in job.kwargs.items()}}
        return JobResult(job.label, cfg, None, error=f"{type(exc).__name__}: {exc}")
    trace = None
    if job.keep_trace:
        step = max(1, len(r.t_s) // 1500)
        trace = (r.t_s[::step], r.distance_m[::step])
    return JobResult(job.label, r.config, r.metrics, None, trace)


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: bool = True) -> list[JobResult]:
    """Run jobs (in ``workers`` processes if > 1); results in job order, deterministic."""
    from tqdm import tqdm

    results: list[JobResult | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="sweep", unit="run", file=sys.stderr, disable=not progress)
    try:
        if workers <= 1 or len(jobs) <= 1:
            for k, job in enumerate(jobs):
                results[k] = _run_job(job)
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("forkserver")) as pool:
                futures = {pool.submit(_run_job, job): k for k, job in enumerate(jobs)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(1)
    finally:
        bar.close()
    return [r for r in results if r is not None]

