"""Tracker: estimates where each vehicle is *now* from late, noisy, lossy position samples.

Pure cores, time passed in:

- :mod:`services.tracker.kalman` — a constant-velocity Kalman filter per vehicle that takes each
  sample at its own stamp (late and out-of-order samples are replayed from a checkpoint),
  gates outliers, predicts to any query time, and switches localisation source without a jump.
- :mod:`services.tracker.nominal` — the nominal following law (the paper's ``u = k·r``, or a
  stand-off follower with target-velocity feed-forward and PX4-like speed limits).
"""
