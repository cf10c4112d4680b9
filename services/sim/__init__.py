"""Simulation core: target trajectories and the follower's PX4-like multicopter model (no I/O)."""
