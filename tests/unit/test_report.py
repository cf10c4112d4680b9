"""The run report as a person reads it: the verdict first, rounded figures with units, the
paper beside ours, the filter's status plotted with faults and source switches, no raw JSON.
The browser test opens a rendered report in headless Chromium (Debian's chromium +
chromedriver) and reads the verdict from the page."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from services.run.report import (
    PAPER_TABLE_II,
    Closest,
    Event,
    EventKind,
    RunSeries,
    fault_events,
    source_switch_events,
    verdict,
)
from services.run.report_html import render_html, write_html
from services.run.report_plots import make_plots
from services.run.report_tables import figure_groups


def series(distance_m: np.ndarray, events: list[Event] | None = None) -> RunSeries:
    n = distance_m.size
    t = np.linspace(0.0, 20.0, n)
    pt = np.stack([t, np.zeros(n), np.full(n, -10.0)], axis=1)
    pf = pt - np.stack([distance_m, np.zeros(n), np.zeros(n)], axis=1)
    v = np.tile([1.0, 0.0, 0.0], (n, 1))
    t_cmd = np.linspace(0.0, 20.0, 2 * n)
    status = ["unchanged"] * n + ["filtered"] * (n // 2) + ["brake_stale_input"] * (n - n // 2)
    return RunSeries(t, pf, v, t, pt, v, t, distance_m, t_cmd,
                     np.array([s != "unchanged" for s in status], float), status,
                     np.interp(t_cmd, t, distance_m) - 3.0, events or [])


def metrics(min_d: float, inside_s: float, **extra: object) -> dict:
    return {
        "min_distance": min_d, "mean_distance": 3.412345678901234,
        "violation_time_s": inside_s, "max_penetration_m": max(0.0, 3.0 - min_d),
        "scored_duration_s": 20.0, "response_time_s": 0.1123456789,
        "filter_active_fraction": 0.2512345, "qp_solve_us": {"p50": 387.46499998865147,
                                                            "p99": 901.2},
        "e2e_latency_ms": {"p50": 112.3456, "p99": 180.9, "max": 250.1},
        "commands": {"published": 1000, "by_status": {"unchanged": 750, "filtered": 250},
                     "barrier_rows_checked": 990, "barrier_row_violations": 0,
                     "worst_row_violation_mps": -0.0123, "safe_command_max_gap_ms": 61.2,
                     "setpoint_max_gap_ms": 80.0, "stale_blocked_at_bridge": 0,
                     "forwarded_with_stale_inputs": 0},
        "run": {"wall_s": 55.5, "landed": True, "error": None,
                "recorded": {"VehicleState": 4000, "/view/scene": 400},
                "exit_codes": {"sim": 0, "tracker": 0}},
        "config": {"scenario": "backward", "source": "gps", "mode": "robust",
                   "alpha_per_s": 1.0, "d_min_m": 3.0, "law": "follow", "seed": 0,
                   "filter_rate_hz": 50.0, "prefix": "safefollow"},
        **extra,
    }


@pytest.mark.fast
def test_that_a_kept_run_says_so_first_with_the_closest_moment_and_its_time() -> None:
    d = np.concatenate([np.linspace(6.0, 3.4, 50), np.linspace(3.4, 5.0, 50)])
    v = verdict(metrics(3.4, 0.0), series(d))
    assert v.kept is True
    assert v.headline.startswith("KEPT d_min = 3 m: never inside; closest 3.40 m at t = 9.9 s")


@pytest.mark.fast
def test_that_a_broken_run_says_how_long_inside_and_how_deep() -> None:
    d = np.concatenate([np.linspace(5.0, 2.5, 50), np.linspace(2.5, 5.0, 50)])
    v = verdict(metrics(2.5, 0.84), series(d))
    assert v.kept is False
    assert v.headline.startswith("BROKE d_min = 3 m: inside for 0.84 s; closest 2.50 m at t =")
    assert v.headline.endswith("(0.50 m inside)")


@pytest.mark.fast
def test_that_a_close_approach_outside_the_scored_window_breaks_the_verdict() -> None:
    d = np.full(100, 5.0)
    v = verdict(metrics(5.0, 0.0), series(d), Closest(2.59, 30.4, 20.0))
    assert v.kept is False
    assert v.headline.startswith("BROKE d_min = 3 m outside the scored window: 2.59 m at "
                                 "t = 30.4 s (after scoring ended at 20.0 s)")
    assert "while following never inside, closest 5.00 m" in v.headline
    # Inside the window, or not closer than d_min: the scored verdict stands.
    assert verdict(metrics(5.0, 0.0), series(d), Closest(3.5, 30.4, 20.0)).kept is True
    assert verdict(metrics(5.0, 0.0), series(d), Closest(5.0, 3.0, 20.0)).kept is True


@pytest.mark.fast
def test_that_a_run_with_nothing_scored_has_no_verdict() -> None:
    m = metrics(3.0, 0.0)
    m.update(min_distance=None, violation_time_s=None)
    m["run"]["error"] = "timed out"
    v = verdict(m, None)
    assert v.kept is None and "NO VERDICT" in v.headline and "timed out" in v.headline


@pytest.mark.fast
def test_that_the_page_has_the_verdict_first_rounded_figures_with_units_and_no_json() -> None:
    page = render_html("run", ["distance.png"], metrics(3.4, 0.0), series(np.full(100, 3.4)))
    body = page[page.index("<body>"):]
    first = re.sub(r"<[^>]+>", "", body.split("</p>")[0]).strip()
    assert first.startswith("KEPT d_min = 3 m")
    assert "{" not in body and '":' not in body, "raw JSON on the page"
    assert not re.search(r"\d\.\d{5,}", body), "unrounded number on the page"
    for group in ("Safety", "Closeness", "Smoothness", "Latency", "Solver", "Faults", "Run"):
        assert f"<th colspan=\"6\">{group}</th>" in body
    assert "387 / 901" in body and "µs" in body  # QP p50/p99 rounded to the microsecond
    assert "3.41" in body and f"{PAPER_TABLE_II['gps'][2]:.2f}" in body  # λ_mean vs Table II
    assert "0.112" in body and f"{PAPER_TABLE_II['gps'][1]:.3f}" in body  # response time
    assert "25.1" in body  # filter active, %
    assert "recording.mcap" in body and "app.foxglove.dev" in body
    assert "d_min (safety distance)" in body  # the configuration as a table


@pytest.mark.fast
def test_that_faults_and_source_switches_become_marked_events() -> None:
    faults = [{"spec": "dropout:gps@5s+3s", "started_unix": 105.0, "ended_unix": 108.0},
              {"spec": "kill:tracker@9s", "started_unix": 109.0, "ended_unix": None},
              {"spec": "never", "started_unix": None}]
    ev = fault_events(faults, 100.0)
    assert [(e.t_s, e.t_end_s, e.label) for e in ev] == [
        (5.0, 8.0, "dropout:gps@5s+3s"), (9.0, None, "kill:tracker@9s")]
    sw = source_switch_events([(101.0, "gps"), (103.0, "gps"), (104.0, "mocap"),
                               (102.0, "gps")], 100.0)
    assert [(e.kind, e.t_s, e.label) for e in sw] == [(EventKind.SOURCE, 4.0, "gps → mocap")]
    groups = figure_groups(metrics(3.4, 0.0, faults=[{
        "spec": "dropout:gps@5s+3s", "started_unix": 105.0, "min_distance_during": 3.71234,
        "time_to_safe_s": 0.3456, "time_to_resume_s": 1.2}]), None)
    (row,) = groups["Faults"]
    assert row.quantity == "dropout:gps@5s+3s" and "3.71 m" in row.ours and "0.35 s" in row.ours


@pytest.mark.integration  # renders five matplotlib figures: seconds, not milliseconds
def test_that_the_plots_include_the_filter_status_over_time(tmp_path: Path) -> None:
    events = [Event(EventKind.FAULT, 5.0, "dropout:gps@5s+3s", 8.0),
              Event(EventKind.SOURCE, 12.0, "gps → mocap")]
    files = make_plots(series(np.linspace(6, 3.5, 100), events), 3.0, tmp_path, "t")
    assert files == ["trajectory_top.png", "trajectory_3d.png", "velocities.png",
                     "distance.png", "filter_status.png"]
    assert all((tmp_path / f).stat().st_size > 5000 for f in files)


@pytest.mark.integration
def test_that_the_report_renders_in_a_real_browser_with_every_image_and_the_verdict_first(
    tmp_path: Path,
) -> None:
    from tests.support.browser import chromium

    d = np.concatenate([np.linspace(5.0, 2.5, 50), np.linspace(2.5, 5.0, 50)])
    s = series(d, [Event(EventKind.FAULT, 5.0, "kill:tracker@5s")])
    m = metrics(2.5, 0.84)
    write_html(tmp_path, "run", make_plots(s, 3.0, tmp_path, "t"), m, s)
    with chromium() as driver:
        driver.get((tmp_path / "report.html").as_uri())
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.src, i.complete, i.naturalWidth]);")
        first_line = driver.execute_script("return document.body.innerText.split('\\n')[0];")
        shown = driver.find_element("id", "verdict").text
    assert len(images) == 5 and all(ok and w > 100 for _, ok, w in images), images
    assert first_line == shown == verdict(m, s).headline
    assert shown.startswith("BROKE d_min = 3 m: inside for 0.84 s")


@pytest.mark.fast
def test_that_a_second_run_in_the_same_folder_is_shown_beside_the_first(tmp_path: Path) -> None:
    first = metrics(2.5, 0.84)
    write_html(tmp_path, "run", [], first, None)
    page = (tmp_path / "report.html").read_text()
    assert "No previous run in this folder." in page
    second = metrics(3.4, 0.0)
    second["mean_distance"] = 4.25
    write_html(tmp_path, "run", [], second, None)
    page = (tmp_path / "report.html").read_text()
    row = page[page.index("Mean distance λ_mean"):].split("</tr>")[0]
    cells = re.findall(r"<td class='num[^']*'>([^<]*)</td>", row)
    assert cells[:2] == ["4.25", "3.41"]  # ours, then the previous run's
    prev = page[page.index('id="previous"'):].split("</p>")[0]
    assert "Previous run in this folder (backward / gps / robust" in prev
    assert "BROKE d_min = 3 m: inside for 0.84 s" in prev
