"""Sweeps and the falsifier on Dask distributed with real processes: the same results whatever
the worker count or cluster, and a worker killed (SIGKILL) mid-sweep on a real scheduler loses
no run."""

from __future__ import annotations

import contextlib
import json
import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from services.lockstep import falsify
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


@contextmanager
def _dask_cluster(tmp_path: Path, workers: int) -> Iterator[tuple[str, Any, list[ServiceProcess]]]:
    """A real ``dask scheduler`` on a free loopback port and ``workers`` ``dask worker``
    processes; yields (address, a client of it, the processes); every process killed after."""
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[ServiceProcess] = []
    client = None
    try:
        procs.append(ServiceProcess(
            ["--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            tmp_path / "scheduler.log", module="distributed.cli.dask_scheduler"))
        for k in range(workers):
            # --no-nanny: the worker is this process, so SIGKILL really loses it (a nanny
            # would restart it).
            procs.append(ServiceProcess(
                [address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"w{k}"],
                tmp_path / f"w{k}.log", module="distributed.cli.dask_worker"))
        client = Client(address, timeout=60)
        client.wait_for_workers(workers, timeout=60)
        yield address, client, procs
    finally:
        if client is not None:
            client.close()
        for p in reversed(procs):
            _kill_group(p)


def test_that_a_worker_killed_mid_sweep_loses_no_run(tmp_path: Path) -> None:
    sweep = ["montecarlo", "--runs", "8", "--sources", "mocap", "--modes", "aware",
             "--duration", "6", "--no-progress"]
    assert sweep_main([*sweep, "--workers", "2", "--out", str(tmp_path / "reference")]) == 0
    reference = _sweep_runs(tmp_path / "reference")
    assert len(reference) == 8 and all(err is None for _, err, _ in reference)

    def _cluster_state(dask_scheduler: Any) -> dict[str, Any]:
        """Run on the scheduler (nested: pickled by value, so the scheduler needs no tests
        package): results held, and the tasks each worker is processing."""
        return {
            "memory": sum(ts.state == "memory" for ts in dask_scheduler.tasks.values()),
            "processing": {
                addr: [str(ts.key) for ts in ws.processing]
                for addr, ws in dask_scheduler.workers.items()
            },
        }

    with _dask_cluster(tmp_path, 2) as (address, client, procs):
        pids = client.run(os.getpid)  # worker address -> pid
        assert sorted(pids.values()) == sorted(p.pid for p in procs[1:])
        cli = ServiceProcess(["sweep", *sweep, "--scheduler", address,
                              "--out", str(tmp_path / "cluster")], tmp_path / "sweep.log")
        procs.append(cli)  # killed with the cluster if the test fails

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
        survivors = list(client.scheduler_info()["workers"])
        assert len(survivors) == 1 and victim not in survivors  # the survivor did the rest
        runs = _sweep_runs(tmp_path / "cluster")
        assert runs == reference, f"in flight on the killed worker: {in_flight}"


def test_that_the_falsifier_on_a_scheduler_finds_what_the_embedded_cluster_finds(
    tmp_path: Path,
) -> None:
    spec = falsify.EvalSpec("paper", "mocap", 3.0, 2.0, 0, falsify.Bounds())
    kw: dict[str, Any] = {"seed": 4, "popsize": 3, "progress": False}
    embedded = falsify.falsify(spec, 6, workers=2, **kw)
    with _dask_cluster(tmp_path, 2) as (address, _client, _procs):
        remote = falsify.falsify(spec, 6, scheduler=address, **kw)
    assert remote["evaluations"] == embedded["evaluations"] == 6
    assert remote["history_best_m"] == embedded["history_best_m"]
    assert remote["best"]["theta"] == embedded["best"]["theta"]
    assert remote["best"]["objective"] == embedded["best"]["objective"] < 100.0


@pytest.mark.fast
def test_that_a_scheduler_address_must_be_tcp_host_port() -> None:
    from services.lockstep.pool import scheduler_address

    assert scheduler_address("tcp://10.0.0.7:8786") == "tcp://10.0.0.7:8786"
    for bad in ("10.0.0.7:8786", "tcp://10.0.0.7", "tcp://:8786", "http://h:1", "tcp://h:99999"):
        with pytest.raises(ValueError):
            scheduler_address(bad)
    with pytest.raises(SystemExit) as exc:
        sweep_main(["montecarlo", "--runs", "1", "--scheduler", "localhost:8786"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        falsify.main(["--scheduler", "tcp://localhost"])
    assert exc.value.code == 2
