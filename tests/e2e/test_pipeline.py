"""End to end: `safefollow run` flies the paper's three scenarios with every service as its own
process (real zenoh, real MAVLink over UDP to the simulated PX4), for each localisation source;
the report and metrics exist, the CBF row holds on every published command (checked from the
recording against the recorded track and telemetry, not from the filter's claim), and the
command streams have no gap above their deadlines."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.support.flights import fly

pytestmark = pytest.mark.e2e

METRIC_FIELDS = (
    "min_distance", "mean_distance", "violation_time_s", "max_penetration_m", "response_time_s",
    "filter_active_fraction", "qp_solve_us", "e2e_latency_ms", "config",
)
REPORT_FILES = ("metrics.json", "report.html", "trajectory_top.png", "trajectory_3d.png",
                "velocities.png", "distance.png", "recording.mcap")
# The bridge streams at 20 Hz (50 ms); PX4 needs > 2 Hz (500 ms). 250 ms = five periods: a
# few missed ticks on a loaded 2-core machine are tolerated, a stall is not.
SETPOINT_GAP_LIMIT_MS = 250
# The filter publishes at 50 Hz and the bridge drops commands older than 300 ms.
SAFE_COMMAND_GAP_LIMIT_MS = 300


def _why_not_zero(out: Path, codes: dict[str, int | None]) -> str:
    """The launcher's events and the log tail of each service that stopped badly (None: it
    ignored SIGTERM and was killed), for the failure message."""
    parts = []
    log = out / "services.log"
    if log.exists():
        parts += [line for line in log.read_text().splitlines() if line.startswith("launcher")]
    for name, code in codes.items():
        if code != 0:
            own = out / "logs" / f"{name}.log"
            tail = own.read_text().splitlines()[-40:] if own.exists() else ["(no log)"]
            parts += [f"--- {name} exited {code}; its log ends:", *tail]
    return "\n".join(parts)


def check_run(out: Path, metrics: dict) -> None:
    for name in REPORT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for field in METRIC_FIELDS:
        assert field in metrics, field
    assert metrics["run"]["error"] is None
    codes = metrics["run"]["exit_codes"]
    assert all(code == 0 for code in codes.values()), f"exit codes {codes}\n{_why_not_zero(out, codes)}"
    cmds = metrics["commands"]
    assert cmds["published"] > 100
    assert cmds["barrier_rows_checked"] > 0.9 * cmds["by_status"].get("unchanged", 0)
    assert cmds["barrier_row_violations"] == 0, cmds
    assert cmds["setpoint_max_gap_ms"] < SETPOINT_GAP_LIMIT_MS, cmds
    assert cmds["safe_command_max_gap_ms"] < SAFE_COMMAND_GAP_LIMIT_MS, cmds
    assert metrics["e2e_latency_ms"]["p50"] is not None and metrics["e2e_latency_ms"]["p50"] > 0
    assert metrics["scored_duration_s"] > 5.0
    with (out / "recording.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
    assert "/safefollow/follower/cmd/safe" in topics and "/safefollow/target/truth" in topics


@pytest.mark.parametrize("source", ["gps", "mocap", "uips"])
@pytest.mark.parametrize("scenario", ["forward", "backward", "turns"])
def test_that_each_paper_scenario_flies_to_completion_with_every_source(
    tmp_path: Path, scenario: str, source: str
) -> None:
    out = tmp_path / f"{scenario}-{source}"
    metrics = fly(out, "--scenario", scenario, "--source", source, "--mode", "aware", "--no-land")
    check_run(out, metrics)
    assert metrics["config"]["scenario"] == scenario and metrics["config"]["source"] == source


@pytest.fixture(scope="module")
def landed_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("landed") / "run"
    return out, fly(out, "--scenario", "forward", "--source", "mocap", "--mode", "aware")


def test_that_the_full_flight_lands_at_the_end(landed_run: tuple[Path, dict]) -> None:
    out, metrics = landed_run
    check_run(out, metrics)
    assert metrics["run"]["landed"] is True


def test_that_the_latency_breakdown_traces_every_stage_of_a_real_run(
    landed_run: tuple[Path, dict],
) -> None:
    # bench e2e's "where the time goes": each command traced back through its track to its pose
    from services.bench.e2e import STAGES, _statuses, stage_breakdown
    from services.localisation.sensing import default_config

    out, metrics = landed_run
    stages = stage_breakdown(out / "recording.mcap")
    matched = stages.pop("matched")
    assert matched["traced"] >= 0.9 * matched["commands"] > 0, matched
    assert list(stages) == list(STAGES), stages
    assert all(0.0 <= v["p50"] <= v["p99"] for v in stages.values()), stages
    # the adapter's latency model (mocap: 5 ms mean) is what the first stage must find
    model_ms = default_config("mocap").latency_mean_s * 1e3
    assert abs(stages[STAGES[0]]["p50"] - model_ms) < 0.5 * model_ms, stages
    # the stages are parts of the bridge's end-to-end figure (medians do not add, but the
    # rest, a hop and the bridge's receive, is over a millisecond)
    assert sum(v["p50"] for v in stages.values()) < metrics["e2e_latency_ms"]["p50"], stages
    bridge = _statuses(out / "recording.mcap")["mavlink-bridge"]
    assert 0 < bridge["cmd_hold_p50_us"] <= bridge["cmd_hold_p99_us"], bridge


def test_that_the_html_report_renders_with_every_image_in_a_real_browser(
    landed_run: tuple[Path, dict],
) -> None:
    """The report of a real flight in headless Chromium: every image loads, the first line is
    the verdict (recomputed here from metrics.json), and there is no raw JSON."""
    from tests.support.browser import chromium

    out, metrics = landed_run
    with chromium() as driver:
        driver.get((out / "report.html").as_uri())
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.src, i.complete, i.naturalWidth]);"
        )
        text = driver.execute_script("return document.body.innerText;")
        shown = driver.find_element("id", "verdict").text
    assert len(images) == 5, images
    assert all(complete and width > 100 for _src, complete, width in images), images
    assert text.split("\n")[0] == shown
    # The verdict recomputed here: the scored window from metrics.json, the whole flight
    # (take-off and landing) from the recorded truth.
    from services.run.recorder import read_recording

    d_min = metrics["config"]["d_min_m"]
    last: dict[str, tuple[float, float, float]] = {}
    whole = float("inf")
    for rec in read_recording(out / "recording.mcap"):
        if rec.key.endswith("/truth"):
            last[rec.message.vehicle] = rec.message.position_ned_m
            if len(last) == 2:
                whole = min(whole, math.dist(last["follower"], last["target"]))
    kept = metrics["violation_time_s"] == 0 and metrics["min_distance"] >= d_min
    # 0.05 m: the view's λ (at each safe command) and truth pairs here are sampled apart.
    if kept and whole < d_min - 0.05:
        assert shown.startswith(f"BROKE d_min = {d_min:g} m outside the scored window"), shown
    elif kept and whole >= d_min + 0.05:
        assert shown.startswith(f"KEPT d_min = {d_min:g} m"), shown
    elif not kept:
        assert shown.startswith(f"BROKE d_min = {d_min:g} m"), shown
    assert f"closest {metrics['min_distance']:.2f} m at t = " in shown
    assert "{" not in text and '":' not in text, "raw JSON on the page"


def test_that_an_external_autopilot_is_flown_unchanged_with_the_sim_target_only(
    tmp_path: Path,
) -> None:
    """`safefollow run --autopilot`: the bridge flies a second, separate PX4 emulation process
    (as it would PX4 SITL); the sim flies only the target and takes the follower's true state
    from HIL_STATE_QUATERNION, as PX4's SIH sends it on its display port."""
    import socket

    from services.run.recorder import read_recording
    from tests.support import ServiceProcess, free_port

    onboard_port, local_port, hil_port = (free_port(socket.SOCK_DGRAM) for _ in range(3))
    with ServiceProcess(
        ["--local-port", str(local_port), "--remote-port", str(onboard_port),
         "--hil-state-port", str(hil_port)],
        tmp_path / "px4.log", module="services.sim.px4_standalone",
    ):
        out = tmp_path / "external"
        metrics = fly(out, "--scenario", "forward", "--source", "mocap", "--no-land",
                      "--autopilot", f"udp:0.0.0.0:{onboard_port}",
                      "--autopilot-state", f"udpin:127.0.0.1:{hil_port}")
    check_run(out, metrics)
    follower_truth = [r.message for r in read_recording(out / "recording.mcap")
                      if r.key == "safefollow/follower/truth"]
    assert follower_truth and all(m.source.value == "sim" for m in follower_truth[-50:])
    assert min(m.position_ned_m[2] for m in follower_truth) < -8.0  # it took off and flew
