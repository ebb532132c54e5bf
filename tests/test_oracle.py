"""The oracle's multi-seed report: per-skill means, pooled intervals, per-seed stream means."""

import json
import math

import pytest

from sc_jax import oracle


def _eval(skill: str, role: str, seed: int, base_id: str, expert: float, base: float,
          orc: float, n: int = 200, samples: int = 1000, seconds: float = 10.0) -> dict:
    rate = lambda p: {"success": p, "n": n, "ci95": [0.0, 1.0]}  # noqa: E731
    return {"skill": skill, "name": skill.lower(), "embodiment": "franka", "role": role,
            "config": {"base": base_id, "seed": seed,
                       "adapter": {"samples": samples, "seconds": seconds}},
            "expert": rate(expert), "base": rate(base), "oracle": rate(orc)}


def _write(root, seed, skill, record):
    d = oracle.skill_dir(root, seed, skill)
    d.mkdir(parents=True)
    (d / "eval.json").write_text(json.dumps(record))


def _wilson(k, n, z=1.959963984540054):
    # Hand-written from the textbook formula (Wilson 1927), independent of sc_jax.metrics.
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def test_summary_pools_seeds_and_averages_stream_skills(tmp_path):
    out = tmp_path / "oracle"
    # S1, S2 (stream) under seeds 0 and 1; S17 (open world) under seed 0 only; S3 under
    # seed 0 only, so seed 1 misses a stream skill and gets no stream mean; another base's
    # evaluation is ignored.
    _write(out, 0, "S1", _eval("S1", "train", 0, "b", 1.0, 0.0, 0.50, seconds=10.0))
    _write(out, 1, "S1", _eval("S1", "train", 1, "b", 0.99, 0.02, 0.70, seconds=30.0))
    _write(out, 0, "S2", _eval("S2", "train", 0, "b", 1.0, 0.0, 0.10))
    _write(out, 1, "S2", _eval("S2", "train", 1, "b", 1.0, 0.0, 0.20))
    _write(out, 0, "S17", _eval("S17", "test", 0, "b", 1.0, 0.0, 0.90))
    _write(out, 2, "S1", _eval("S1", "train", 2, "other-base", 1.0, 0.0, 0.0))
    cfg = oracle.OracleConfig(out=str(out), seeds=(0, 1, 2), report=str(tmp_path / "r.md"))
    summ = oracle.summarize(oracle.collect(cfg, "b"), cfg.seeds)

    s1 = summ["per_skill"]["S1"]
    assert s1["seeds"] == [0, 1]
    assert s1["oracle"] == pytest.approx(0.60)
    assert s1["expert"] == pytest.approx(0.995)
    assert s1["base"] == pytest.approx(0.01)
    assert s1["episodes"] == 400
    lo, hi = _wilson(100 + 140, 400)
    assert s1["ci95"] == (pytest.approx(lo), pytest.approx(hi))
    assert s1["train_seconds"] == pytest.approx(20.0)  # median of 10 and 30

    assert summ["stream_skills"] == ["S1", "S2"]
    assert summ["stream"]["oracle"] == pytest.approx((0.60 + 0.15) / 2)
    assert summ["stream_by_seed"] == {0: pytest.approx(0.30), 1: pytest.approx(0.45)}
    assert summ["stream_sd"] == pytest.approx(abs(0.45 - 0.30) / math.sqrt(2))
    assert "S17" in summ["per_skill"] and "S17" not in summ["stream_skills"]

    # A stream skill that seed 1 lacks removes seed 1's stream mean (no partial means).
    _write(out, 0, "S3", _eval("S3", "train", 0, "b", 1.0, 0.0, 0.30))
    summ = oracle.summarize(oracle.collect(cfg, "b"), cfg.seeds)
    assert summ["stream_by_seed"] == {0: pytest.approx((0.50 + 0.10 + 0.30) / 3)}
    assert summ["stream_sd"] is None

    text = oracle.write_report(cfg, "b")
    assert "| S1 | " in text and "50.0 / 70.0" in text and "| S17 | " in text
    assert (tmp_path / "r.md").read_text() == text


def test_ur5_skills_take_their_own_data_size():
    cfg = oracle.OracleConfig(train_episodes=100, real_train_episodes=50)
    assert oracle.train_episodes(cfg, "S1") == 100
    assert oracle.train_episodes(cfg, "S13") == 50
    assert oracle.train_episodes(cfg, "S18") == 50
    assert oracle.train_episodes(oracle.OracleConfig(train_episodes=80), "S13") == 80
