"""A sender's clock (unknown epoch, since boot) mapped to Unix time: pure, time is passed in."""

from __future__ import annotations

import math

TIME_BACKSTEP_RESET_S = 0.5  # sender time going back more than this: reboot, re-estimate


class SenderClock:
    """Maps one sender's clock (unknown epoch) to Unix time.

    ``offset = min(received - sent)`` over the messages seen: the latency floor, so a stamp is
    never later than its reception. The floor may creep up by ``drift_ppm`` of elapsed time (a
    sender clock running slow makes ``received - sent`` grow, which a plain minimum would never
    follow). The estimate restarts when the sender's time steps back by more than
    ``TIME_BACKSTEP_RESET_S`` (reboot, wrap) or ``received - sent`` exceeds the floor by more
    than ``reset_s`` (a clock step, or a link delay so long the stamp would mislead anyway).
    """

    def __init__(self, drift_ppm: float = 100.0, reset_s: float = 2.0) -> None:
        self.drift_per_s = drift_ppm * 1e-6
        self.reset_s = reset_s
        self.offset_s: float | None = None
        self.resets = 0
        self._last_sent_s = -math.inf
        self._last_received_s = 0.0

    def to_unix(self, sent_s: float, received_unix_s: float) -> float:
        candidate = received_unix_s - sent_s
        if self.offset_s is None:
            self.offset_s = candidate
        else:
            elapsed_s = max(0.0, received_unix_s - self._last_received_s)
            floor_s = self.offset_s + elapsed_s * self.drift_per_s
            if sent_s < self._last_sent_s - TIME_BACKSTEP_RESET_S or (
                candidate > floor_s + self.reset_s
            ):
                self.resets += 1
                self.offset_s = candidate
                self._last_sent_s = -math.inf
            else:
                self.offset_s = min(floor_s, candidate)
        self._last_sent_s = max(self._last_sent_s, sent_s)
        self._last_received_s = received_unix_s
        return sent_s + self.offset_s
