"""Sweeps on Dask distributed with real processes: the same results whatever the worker count,
and a worker killed (SIGKILL) mid-sweep on a real scheduler loses no run."""

from __future__ import annotations

import contextlib
import json
import os
import signal
from pathlib import Path
from typing import Any

import pytest

from services.lockstep.falsify import random_track
from services.lockstep.pool import Job, JobResult, _run_job, run_jobs
from services.lockstep.sweep import main as sweep_main
from tests.support import ServiceProcess, free_port, wait_for

pytestmark = pytest.mark.timeout(240)

# Measured by the clock, not by the simulation: these differ from run to run.
TIMING_KEYS = frozenset({"wall_s", "sim_per_wall", "sim_per_cpu", "qp_solve_us"})


def _deterministic(metrics: dict[str, Any] | None) -> dict[str, Any] | None:
    if metrics is None:
        return None
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


def _outcome(results: list[JobResult]) -> list[tuple[str, str | None, Any]]:
    return [(r.label, r.error, _deterministic(r.metrics)) for r in results]


def test_that_one_and_two_workers_give_the_same_results_in_job_order() -> None:
    jobs = [
        Job(f"forward-alpha{a:g}", "forward", {"mode": "aware", "alpha": a, "duration_s": 2.0})
        for a in (0.5, 1.0)
    ] + [
        Job(f"seed{s}-3d", "replay",
            {"mode": "robust", "source": "gps", "seed": s, "duration_s": 2.0,
             "trajectory": random_track(s, duration_s=4.0)})
        for s in (1, 2, 3)
    ]
    one = run_jobs(jobs, workers=1, progress=False)
    two = run_jobs(jobs, workers=2, progress=False)
    assert [r.label for r in two] == [j.label for j in jobs]
    assert all(r.error is None and r.metrics for r in two), [r.error for r in two]
    assert _outcome(one) == _outcome(two)
    # ...and what a direct call in this process computes: the engine changes nothing.
    assert _outcome([_run_job(j) for j in jobs]) == _outcome(two)
    assert len({r.metrics["min_distance"] for r in two}) > 1  # the runs really differ


def _kill_group(proc: ServiceProcess) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.close()


def _sweep_runs(out: Path) -> list[tuple[str, str | None, Any]]:
    data = json.loads((out / "montecarlo.json").read_text())
    return [(r["label"], r["error"], _deterministic(r["metrics"])) for r in data["runs"]]


def test_that_a_worker_killed_mid_sweep_loses_no_run(tmp_path: Path) -> None:
    from distributed import Client

    sweep = ["montecarlo", "--runs", "8", "--sources", "mocap", "--modes", "aware",
             "--duration", "6", "--no-progress"]
    assert sweep_main([*sweep, "--workers", "2", "--out", str(tmp_path / "reference")]) == 0
    reference = _sweep_runs(tmp_path / "reference")
    assert len(reference) == 8 and all(err is None for _, err, _ in reference)

    def _cluster_state(dask_scheduler: Any) -> dict[str, Any]:
        """Run on the scheduler (nested: pickled by value, so the scheduler needs no tests package):
        results held, and the tasks each worker is processing."""
        return {
            "memory": sum(ts.state == "memory" for ts in dask_scheduler.tasks.values()),
            "processing": {
                addr: [str(ts.key) for ts in ws.processing]
                for addr, ws in dask_scheduler.workers.items()
            },
        }

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[ServiceProcess] = []
    client = None
    try:
        procs.append(ServiceProcess(
            ["--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            tmp_path / "scheduler.log", module="distributed.cli.dask_scheduler"))
        for name in ("w1", "w2"):
            # --no-nanny: the worker is this process, so SIGKILL really loses it (a nanny
            # would restart it).
            procs.append(ServiceProcess(
                [address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", name],
                tmp_path / f"{name}.log", module="distributed.cli.dask_worker"))
        client = Client(address, timeout=60)
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)  # worker address -> pid
        assert sorted(pids.values()) == sorted(p.pid for p in procs[1:])

        cli = ServiceProcess(["sweep", *sweep, "--scheduler", address,
                              "--out", str(tmp_path / "cluster")], tmp_path / "sweep.log")
        procs.append(cli)

        def busy_worker() -> tuple[str, list[str]] | None:
            assert cli.proc.poll() is None, f"sweep ended before a kill:\n{cli.log_text()}"
            state = client.run_on_scheduler(_cluster_state)
            if state["memory"] < 1:
                return None  # no result back yet
            for addr, keys in state["processing"].items():
                if keys:
                    return addr, keys
            return None

        victim, in_flight = wait_for(busy_worker, 120.0, "a result back and a worker busy")
        os.kill(pids[victim], signal.SIGKILL)
        killed = next(p for p in procs if p.pid == pids[victim])
        assert killed.proc.wait(10) == -signal.SIGKILL

        assert cli.proc.wait(150) == 0, cli.log_text()
        assert list(client.scheduler_info()["workers"]) != [victim]
        assert len(client.scheduler_info()["workers"]) == 1  # the survivor did the rest
        runs = _sweep_runs(tmp_path / "cluster")
        assert runs == reference, f"in flight on the killed worker: {in_flight}"
    finally:
        if client is not None:
            client.close()
        for p in reversed(procs):
            _kill_group(p)
