"""The bridge's model of the autopilot's clock, fed synthetic PX4 clocks: a slow or fast
rate, link jitter with delayed bursts, a reboot and a jump."""

from __future__ import annotations

import random

import pytest

from services.mavlink_bridge.clock import BootClock, ClockConfig

pytestmark = pytest.mark.fast

T0_UNIX = 1_700_000_000.0
RATE_HZ = 30.0  # LOCAL_POSITION_NED on PX4's onboard link


def feed(clock: BootClock, rate: float, seconds: float, *, boot0_s: float = 5.0,
         wall0_s: float = T0_UNIX, seed: int = 1, burst_every_s: float = 0.0):
    """Samples of an autopilot whose clock runs at ``rate`` autopilot-seconds per wall
    second, heard over a link with 1-15 ms latency and, every ``burst_every_s``, a 0.4 s stall
    that delays everything in it. Yields (true_unix_of_measurement, mapped_stamp, received)."""
    rng = random.Random(seed)
    n = int(seconds * RATE_HZ)
    for i in range(n):
        wall_true = wall0_s + i / RATE_HZ
        boot_s = boot0_s + (wall_true - wall0_s) * rate
        latency = 0.001 + rng.random() * 0.014
        if burst_every_s and (wall_true - wall0_s) % burst_every_s < 0.4:
            latency += 0.4 - (wall_true - wall0_s) % burst_every_s
        received = wall_true + latency
        stamp = clock.to_unix(round(boot_s * 1000), received)
        yield wall_true, stamp, received


@pytest.mark.parametrize("rate", [0.95, 0.981, 1.0, 1.05])
def test_that_stamps_stay_true_when_the_autopilot_clock_runs_slow_or_fast(rate: float) -> None:
    clock = BootClock()
    errors = [(stamp - true, true - T0_UNIX) for true, stamp, _ in feed(clock, rate, 120.0)]
    late = [abs(e) for e, t in errors if t > 10.0]
    # A fixed offset would be 0.05 * 120 s = 6 s off by the end at rate 0.95.
    assert max(late) < 0.03, f"rate {rate}: worst stamp error {max(late) * 1000:.1f} ms"
    assert clock.rate == pytest.approx(1.0 / rate, rel=2e-3)
    assert clock.counters["clock.late_samples"] == 0
    assert clock.counters["clock.rate_out_of_bounds"] == 0


def test_that_a_stamp_is_never_later_than_its_arrival() -> None:
    clock = BootClock()
    assert all(stamp <= received for _, stamp, received in feed(clock, 1.05, 60.0, seed=3))


def test_that_delayed_bursts_neither_tilt_the_rate_nor_age_the_stamps() -> None:
    clock = BootClock()
    samples = list(feed(clock, 0.985, 120.0, seed=7, burst_every_s=7.0))
    worst = max(abs(stamp - true) for true, stamp, _ in samples[int(20 * RATE_HZ):])
    assert worst < 0.03
    assert clock.skew == pytest.approx(1 / 0.985 - 1, abs=1e-3)
    # The delayed samples are reported as late (they are), not hidden.
    assert clock.counters["clock.late_samples"] > 0


def test_that_a_reboot_restarts_the_model_and_is_counted() -> None:
    clock = BootClock()
    list(feed(clock, 0.98, 40.0, boot0_s=100.0))
    # PX4 restarted: boot time back near zero, 40 s of wall time later.
    after = list(feed(clock, 1.03, 60.0, boot0_s=2.0, wall0_s=T0_UNIX + 41.0, seed=2))
    assert clock.counters["clock.reboots"] == 1
    worst = max(abs(stamp - true) for true, stamp, _ in after[int(10 * RATE_HZ):])
    assert worst < 0.03
    assert clock.rate == pytest.approx(1 / 1.03, rel=2e-3)


def test_that_a_jump_of_the_boot_clock_restarts_the_model_and_is_counted() -> None:
    clock = BootClock()
    list(feed(clock, 1.0, 20.0))
    after = list(feed(clock, 1.0, 20.0, boot0_s=500.0, wall0_s=T0_UNIX + 20.0))
    assert clock.counters["clock.jumps"] == 1
    assert max(abs(stamp - true) for true, stamp, _ in after) < 0.03


def test_that_an_implausible_rate_is_clamped_and_reported() -> None:
    clock = BootClock(ClockConfig(max_skew=0.02))
    list(feed(clock, 0.9, 30.0))
    assert clock.counters["clock.rate_out_of_bounds"] > 0
    assert clock.skew == pytest.approx(0.02)
    assert clock.status()["clock.skew_ppm"] == 20000


def test_that_the_old_smallest_offset_rule_would_have_failed_this_test() -> None:
    """The rule this model replaced (keep the smallest offset ever seen) ages stamps by 1.9 %
    of the elapsed time: the same harness measures that, so the harness can fail."""
    smallest = None
    worst = 0.0
    for true, _stamp, received in feed(BootClock(), 0.981, 60.0):
        boot_s = 5.0 + (true - T0_UNIX) * 0.981
        offset = received - boot_s
        smallest = offset if smallest is None else min(smallest, offset)
        worst = max(worst, abs(boot_s + smallest - true))
    assert worst > 1.0
