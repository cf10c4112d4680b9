"""Running many lock-step runs on Dask distributed: a :class:`Job` per run, one task per job,
results in job order. One broken run is reported in its :class:`JobResult`, never ends the
sweep.

The engine (:func:`engine`) is an embedded ``LocalCluster`` of ``workers`` single-threaded
processes, or, with ``scheduler="tcp://HOST:PORT"``, a client of a running Dask scheduler (a
cluster of many machines; every worker must import the same ``safefollow``). Each task's key
is its label plus a digest of the job, so the same job is the same task, and results are
gathered in submission order: deterministic whatever the worker count or completion order.
A worker that dies mid-run loses nothing: the scheduler reruns its tasks on the others.
"""

from __future__ import annotations

import hashlib
import logging
import pickle
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)

RETRIES = 2  # a task that raised is retried this often (a lost worker's task is rescheduled)
CONNECT_TIMEOUT_S = 30.0  # an external scheduler must answer, and have a worker, within this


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


def _config(job: Job) -> dict[str, Any]:
    return {"scenario": job.scenario, **dict(job.kwargs)}


def _run_job(job: Job) -> JobResult:
    from services.lockstep.scenario import run_scenario  # lazy: worker start-up stays light

    try:
        r = run_scenario(job.scenario, **job.kwargs)
    except RuntimeError as exc:
        # The trajectory refused to build: it could not keep its own stated bounds.
        return JobResult(
            job.label,
            _config(job),
            {"target_out_of_bounds": True, "target_bounds_broken": ["trajectory_refused"]},
            error=f"trajectory: {exc}",
        )
    except Exception as exc:  # one broken run must not end the sweep; it is reported
        log.exception("run %s failed", job.label)
        return JobResult(job.label, _config(job), None, error=f"{type(exc).__name__}: {exc}")
    trace = None
    if job.keep_trace:
        step = max(1, len(r.t_s) // 1500)
        trace = (r.t_s[::step], r.distance_m[::step])
    return JobResult(job.label, r.config, r.metrics, None, trace)


def task_key(prefix: str, payload: Any) -> str:
    """A deterministic Dask key: ``prefix`` and a digest of what the task computes (two
    sweeps on one scheduler that share a label but not a configuration never share a key)."""
    digest = hashlib.sha256(pickle.dumps(payload, protocol=4)).hexdigest()[:16]
    return f"safefollow-{prefix}-{digest}"


class SchedulerUnreachableError(ConnectionError):
    """``--scheduler`` did not answer, or had no worker, within ``CONNECT_TIMEOUT_S``."""


def scheduler_address(text: str) -> str:
    """``--scheduler``: a Dask scheduler's address, ``tcp://HOST:PORT`` (or ``tls://``)."""
    scheme, sep, rest = text.partition("://")
    host, colon, port = rest.rpartition(":")
    if not sep or scheme not in ("tcp", "tls") or not colon or not host or not port.isdigit():
        raise ValueError(f"expected tcp://HOST:PORT, got {text!r}")
    if not 0 < int(port) < 65536:
        raise ValueError(f"port out of range in {text!r}")
    return text


@contextmanager
def engine(workers: int = 1, scheduler: str | None = None) -> Iterator[Client]:
    """A Dask client: of an embedded cluster of ``workers`` processes (one thread each), or
    of the running scheduler at ``scheduler`` (``tcp://HOST:PORT``; ``workers`` unused)."""
    from distributed import Client, LocalCluster

    # The scheduler and nannies of an embedded cluster log to this process at INFO, through
    # whatever handler the command line installed: only their errors are ours to show.
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        if scheduler is not None:
            with _client_of(scheduler) as client:
                yield client
            return
        if workers < 1:
            raise ValueError("workers must be >= 1")
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            # The scheduler serves its health routes over HTTP even without a dashboard: on a
            # free loopback port, not on 8787 (which may be another cluster's).
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
            silence_logs=logging.ERROR,
        )
        try:
            client = Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()
    finally:
        quiet.setLevel(level)


@contextmanager
def _client_of(scheduler: str) -> Iterator[Client]:
    from distributed import Client

    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except OSError as exc:
        raise SchedulerUnreachableError(f"{scheduler}: {exc}") from exc
    try:
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        except TimeoutError as exc:
            msg = f"{scheduler}: no worker within {CONNECT_TIMEOUT_S:g} s"
            raise SchedulerUnreachableError(msg) from exc
        yield client
    finally:
        client.close()


def map_ordered(
    client: Client,
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    keys: Sequence[str],
    on_error: Callable[[int, BaseException], Any],
    on_done: Callable[[], None] | None = None,
) -> list[Any]:
    """``fn`` of every item as one task (key ``keys[k]``); results in item order. A task that
    failed for good (raised ``RETRIES + 1`` times, or lost its worker too often) gives
    ``on_error(k, exc)``; ``on_done`` after each task, in completion order."""
    from distributed import as_completed

    # One task per distinct key: a job listed twice is run once and reported twice.
    firsts = {key: item for key, item in zip(keys, items, strict=True)}
    futures = [client.submit(fn, item, key=key, retries=RETRIES) for key, item in firsts.items()]
    where: dict[str, list[int]] = {}
    for k, key in enumerate(keys):
        where.setdefault(key, []).append(k)
    results: list[Any] = [None] * len(items)
    try:
        for fut in as_completed(futures):
            for k in where[fut.key]:
                try:
                    results[k] = fut.result()
                except Exception as exc:  # reported for that task; the rest of the batch goes on
                    results[k] = on_error(k, exc)
                if on_done is not None:
                    on_done()
    finally:
        client.cancel(futures)  # releases them (and stops any left after an interrupt)
    return results


def run_jobs(
    jobs: Sequence[Job], workers: int = 1, progress: bool = True, scheduler: str | None = None
) -> list[JobResult]:
    """Run jobs on :func:`engine` (``workers`` embedded processes, or ``scheduler``); results
    in job order, deterministic."""
    from tqdm import tqdm

    if not jobs:
        return []
    keys = [task_key(f"run-{job.label}", job) for job in jobs]

    def failed(k: int, exc: BaseException) -> JobResult:
        log.error("run %s failed on the cluster: %s", jobs[k].label, exc)
        error = f"{type(exc).__name__}: {exc}"
        return JobResult(jobs[k].label, _config(jobs[k]), None, error=error)

    bar = tqdm(total=len(jobs), desc="sweep", unit="run", file=sys.stderr, disable=not progress)
    try:
        with engine(workers, scheduler) as client:
            return map_ordered(client, _run_job, jobs, keys, failed, lambda: bar.update(1))
    finally:
        bar.close()
