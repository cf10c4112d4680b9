"""Track files: the ``t_s,north_m,east_m,down_m`` CSV the ``replay`` scenario flies, read with
every row validated (the error names file and line) and written at full precision."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

REPLAY_HEADER = ("t_s", "north_m", "east_m", "down_m")


def read_track_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``t_s,north_m,east_m,down_m`` (header required); ValueError names file and line."""
    path = Path(path)
    times: list[float] = []
    rows: list[tuple[float, float, float]] = []
    try:
        f = path.open(newline="")
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read: {exc.strerror or exc}") from None
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != REPLAY_HEADER:
            raise ValueError(f"{path}:1: header must be {','.join(REPLAY_HEADER)}, got {header}")
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue  # blank lines are harmless
            if len(row) != 4:
                raise ValueError(f"{path}:{line}: expected 4 fields, got {len(row)}: {row}")
            try:
                vals = [float(c) for c in row]
            except ValueError:
                raise ValueError(f"{path}:{line}: not a number in {row}") from None
            if not all(math.isfinite(x) for x in vals):
                raise ValueError(f"{path}:{line}: non-finite value in {row}")
            if times and vals[0] <= times[-1]:
                raise ValueError(f"{path}:{line}: time {vals[0]} does not increase")
            times.append(vals[0])
            rows.append((vals[1], vals[2], vals[3]))
    if len(times) < 3:
        raise ValueError(f"{path}: need at least 3 samples, got {len(times)}")
    return np.array(times), np.array(rows)


def write_track_csv(path: str | Path, t_s: np.ndarray, position_ned_m: np.ndarray) -> None:
    """Write a track in the format ``replay`` reads, at full precision (``repr`` of each
    float, so it reads back bit for bit: 4 decimals at 100 Hz gave 30-37 m/s³ of jerk)."""
    t_arr = np.asarray(t_s, dtype=float).reshape(-1)
    p_arr = np.asarray(position_ned_m, dtype=float).reshape(len(t_arr), 3)
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(REPLAY_HEADER)
        for t, p in zip(t_arr, p_arr, strict=True):
            w.writerow([repr(float(t)), repr(float(p[0])), repr(float(p[1])), repr(float(p[2]))])
