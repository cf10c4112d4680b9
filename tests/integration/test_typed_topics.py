"""Typed topics over real zenoh: two service runtimes in this process, one rendezvous router.

A message published through a ``Topic`` arrives decoded as that topic's model through
``mailbox(topic)``, ``inbox(topic)`` and ``subscribe(topic, ...)``, and the older
``(key, model)`` form interoperates with it (both are the same key and encoding on the wire).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from schemas.models import FaultCommand, TrackState, VehicleState
from services.runtime import RuntimeSettings, ServiceRuntime, ZenohSettings

# Peers meet through the router; the first samples can precede route set-up, so publish until
# received, within this deadline.
DELIVERY_DEADLINE_S = 10.0


def _settings(endpoint: str, instance: str) -> RuntimeSettings:
    return RuntimeSettings(
        instance=instance,
        zenoh=ZenohSettings(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)),
    )


def _state(stamp: float) -> VehicleState:
    return VehicleState(
        stamp=stamp,
        vehicle="follower",
        source="autopilot",
        position_ned_m=(1.0, 2.0, -10.0),
        velocity_ned_mps=(0.5, 0.0, 0.0),
    )


def _publish_until(send: Callable[[], None], received: Callable[[], object]) -> None:
    deadline = time.monotonic() + DELIVERY_DEADLINE_S
    while time.monotonic() < deadline:
        send()
        if received():
            return
        time.sleep(0.05)
    pytest.fail("nothing arrived through the topic")


def test_that_a_topic_carries_its_model_between_two_runtimes(zenoh_endpoint: str) -> None:
    with (
        ServiceRuntime("topic-pub", _settings(zenoh_endpoint, "a"), install_signals=False) as pub,
        ServiceRuntime("topic-sub", _settings(zenoh_endpoint, "b"), install_signals=False) as sub,
    ):
        topic = sub.topics.telemetry("follower")
        box = sub.mailbox(topic)
        inbox = sub.inbox(topic, maxlen=16)
        seen: list[tuple[VehicleState, str]] = []
        sub.subscribe(topic, lambda m, k: seen.append((m, k)))
        old_form = sub.mailbox(sub.keys.telemetry("follower"), VehicleState)

        _publish_until(
            lambda: pub.publish(pub.topics.telemetry("follower"), _state(time.time())),
            lambda: box.get() is not None and seen and old_form.get() is not None,
        )
        got = box.get()
        assert isinstance(got, VehicleState) and got.position_ned_m == (1.0, 2.0, -10.0)
        assert all(isinstance(m, VehicleState) and k == topic.key for m, k in seen)
        assert all(isinstance(m, VehicleState) for m in inbox.drain())
        assert old_form.get() is not None
        assert sub.counters().get("rx.VehicleState.rejected", 0) == 0


def test_that_a_subscriber_of_another_model_rejects_the_sample(zenoh_endpoint: str) -> None:
    with (
        ServiceRuntime("topic-pub", _settings(zenoh_endpoint, "a"), install_signals=False) as pub,
        ServiceRuntime("topic-sub", _settings(zenoh_endpoint, "b"), install_signals=False) as sub,
    ):
        # A subscriber that (wrongly) reads the telemetry key as a TrackState: only the older
        # untyped form can even be written so; the codec refuses every sample and counts it.
        wrong = sub.mailbox(sub.keys.telemetry("follower"), TrackState)
        _publish_until(
            lambda: pub.publish(pub.topics.telemetry("follower"), _state(time.time())),
            lambda: sub.counters().get("rx.TrackState.rejected", 0) > 0,
        )
        assert wrong.get() is None
        assert sub.counters().get("rejected.wrong_schema", 0) > 0
        with pytest.raises(TypeError, match="SafeCommand"):
            pub.publish(pub.topics.safe_command("follower"), _state(time.time()))  # type: ignore[arg-type]


def test_that_every_runtime_takes_fault_commands_on_its_fault_topic(zenoh_endpoint: str) -> None:
    with (
        ServiceRuntime("topic-pub", _settings(zenoh_endpoint, "a"), install_signals=False) as pub,
        ServiceRuntime("topic-sub", _settings(zenoh_endpoint, "b"), install_signals=False) as sub,
    ):
        fault = FaultCommand(
            stamp=time.time(),
            service="topic-sub",
            kind="drop",
            key_expr=sub.keys.telemetry("follower"),
            duration_s=0.2,
        )
        _publish_until(
            lambda: pub.publish(pub.topics.fault("topic-sub"), fault),
            lambda: sub.counters().get("faults.drop", 0) > 0,
        )
        assert pub.counters().get("faults.drop", 0) == 0  # addressed to the other service only
