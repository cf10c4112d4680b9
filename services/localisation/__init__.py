"""Localisation: models of the position sources (gps, mocap, uips) the tracker listens to.

The core (:mod:`services.localisation.sensing`) is pure: a seeded, deterministic sensing model
per source (rate, latency with jitter, white noise plus a Gauss–Markov bias, bursty dropouts,
range limit, fix loss) and a delay line that releases measurements at their delivery time.
Time is always passed in; the zenoh shell and the lock-step evaluator drive it.
"""
