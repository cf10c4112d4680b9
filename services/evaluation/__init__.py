"""Evaluation: scoring runs and sweeps from the truth (pure functions)."""
