"""Smoke tests of ``safefollow bench``: tiny runs, JSON shape and positive numbers (no timing)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from services.bench.cli import main
from services.bench.codec import examples_for_all

STAT_KEYS = ("n", "p50", "p99", "max", "mean")


def _positive(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def _check_stats(case: dict) -> None:
    for k in STAT_KEYS:
        assert k in case, (case["name"], k)
        assert _positive(case[k]), (case["name"], k, case[k])
    assert case["p50"] <= case["p99"] <= case["max"]
    assert _positive(case["ratio_p50"])


def test_qp_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "qp"
    rc = main(["qp", "--n", "5", "--repeat", "2", "--warmup", "2", "--modes", "paper,robust",
               "--rows", "1,4", "--out", str(out)])
    assert rc == 0
    assert "closed_form" in capsys.readouterr().out
    doc = json.loads((out / "qp.json").read_text())
    assert doc["bench"] == "qp"
    assert doc["baseline"] == "closed_form"
    assert {"nproc", "python", "packages"} <= set(doc["machine"])
    names = {c["name"] for c in doc["cases"]}
    for expected in ("closed_form", "warm/paper/lim", "cold/paper/lim", "warm/robust/1",
                     "warm/robust/4", "piqp_only/warm/4"):
        assert expected in names
    for case in doc["cases"]:
        _check_stats(case)
        assert case["n"] == 10
        if case["path"] in ("warm", "cold"):
            # the geometry keeps the target row active: the filter acts every tick (robust's
            # backup certificate may find the bench's closing geometry uncertifiable and flee)
            assert sum(case["statuses"].values()) == 10, case
            allowed = {"filtered", "retreat_infeasible"} if case["mode"] == "robust" else {
                "filtered"}
            assert set(case["statuses"]) <= allowed, case
            assert _positive(case["solver_us_p50"])
    base = next(c for c in doc["cases"] if c["name"] == "closed_form")
    assert base["ratio_p50"] == pytest.approx(1.0)


def test_codec_smoke(tmp_path: Path) -> None:
    out = tmp_path / "codec"
    rc = main(["codec", "--n", "3", "--repeat", "2", "--warmup", "2", "--batch", "2",
               "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "codec.json").read_text())
    assert doc["bench"] == "codec"
    assert doc["missing_examples"] == []
    from schemas import ALL_MESSAGES

    assert [c["name"] for c in doc["cases"]] == [m.SCHEMA_NAME for m in ALL_MESSAGES]
    for case in doc["cases"]:
        _check_stats(case)
        assert _positive(case["msgs_per_s"])
        assert _positive(case["raw"]["msgs_per_s"])
        assert _positive(case["bytes"])
        for part in ("encode", "decode"):
            assert _positive(case[part]["p50"])


def test_examples_cover_every_message() -> None:
    from schemas import ALL_MESSAGES, decode, encode

    examples, missing = examples_for_all()
    assert missing == []
    assert set(examples) == set(ALL_MESSAGES)
    for model, msg in examples.items():
        assert decode(encode(msg), model) == msg


def test_bad_argument_is_a_usage_error() -> None:
    with pytest.raises(SystemExit) as exc:
        main(["nope"])
    assert exc.value.code == 2


def test_tick_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One recorded lock-step flight replayed twice: the same decisions both times."""
    out = tmp_path / "tick"
    rc = main(["tick", "--scenarios", "forward", "--sources", "mocap", "--repeat", "2",
               "--out", str(out)])
    assert rc == 0
    assert "outputs_sha256" in capsys.readouterr().out
    doc = json.loads((out / "tick.json").read_text())
    assert doc["bench"] == "tick"
    assert doc["deterministic"] and len(doc["outputs_sha256"]) == 1
    cases = {c["name"]: c for c in doc["cases"]}
    assert set(cases) == {"mocap", "all"}
    for case in cases.values():
        _check_stats(case)
    ticks = cases["all"]["ticks_per_rep"]
    assert ticks > 500  # a 120 Hz track over the forward flight
    assert sum(doc["statuses"].values()) == 2 * ticks
    assert len(doc["cpu_per_tick_us"]) == 2 and all(_positive(x) for x in doc["cpu_per_tick_us"])
