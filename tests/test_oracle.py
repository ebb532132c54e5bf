"""The oracle's multi-seed report: per-skill means, pooled intervals, per-seed stream means."""

import dataclasses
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
    # The header says whether the LoRAs are the last iterate or an EMA of the weights.
    assert "rank 8, the last iterate)" in text
    ema = oracle.write_report(dataclasses.replace(cfg, ema=0.99), "b")
    assert "rank 8, the EMA of the weights at decay 0.99)" in ema
    # …and whether each epoch ran on one host device (the `demo` preset's) or split over them.
    one = oracle.write_report(dataclasses.replace(cfg, ema=0.99, shard=False), "b")
    assert "decay 0.99, each epoch on one host device)" in one


def test_ur5_skills_take_their_own_data_size():
    cfg = oracle.OracleConfig(train_episodes=100, real_train_episodes=50)
    assert oracle.train_episodes(cfg, "S1") == 100
    assert oracle.train_episodes(cfg, "S13") == 50
    assert oracle.train_episodes(cfg, "S18") == 50
    assert oracle.train_episodes(oracle.OracleConfig(train_episodes=80), "S13") == 80
    cfg = oracle.OracleConfig(epochs=8, real_epochs=60)
    assert [oracle.train_epochs(cfg, s) for s in ("S1", "S12", "S13", "S18")] == [8, 8, 60, 60]
    assert oracle.train_epochs(oracle.OracleConfig(epochs=8), "S13") == 8


def test_config_for_takes_the_run_data_size_and_optimisation():
    import train
    from sc_jax.training import TrainConfig

    data = train.DataConfig(root="d/x", sim_episodes=70, real_episodes=30)
    opt = TrainConfig(lr=3e-4, epochs=5, batch_size=16)
    cfg = oracle.config_for(data, opt, base="b", progress=False)
    assert (cfg.demos, cfg.train_episodes, cfg.real_train_episodes) == ("d/x", 70, 30)
    assert (cfg.epochs, cfg.lr, cfg.batch_size) == (5, 3e-4, 16)
    assert (cfg.base, cfg.progress, cfg.rank) == ("b", False, oracle.OracleConfig().rank)
    assert oracle.config_for(data, opt, demos="other").demos == "other"  # an override wins
    assert [oracle.train_episodes(cfg, s) for s in ("S1", "S13")] == [70, 30]
    # The run's weight EMA goes with it (default 0: the last iterate, SPEC §7).
    assert cfg.ema == 0.0
    assert oracle.config_for(data, dataclasses.replace(opt, ema=0.99)).ema == 0.99
    # …and its minibatch sharding (the `demo` preset trains on one device).
    assert cfg.shard is True
    assert oracle.config_for(data, dataclasses.replace(opt, shard=False)).shard is False


def test_train_key_writes_the_optional_fields_only_when_set():
    """The cached LoRAs' training record: "ema", "shift" and "shard" only when set (the oracles
    cached before those fields keep their key), read back at their defaults when absent."""
    cfg = oracle.OracleConfig(epochs=7, real_epochs=3, lr=2e-3, batch_size=16)
    assert oracle.train_key(cfg, "S2", 4) == {"epochs": 7, "lr": 2e-3, "batch_size": 16,
                                              "rank": 8, "seed": 4}
    assert oracle.train_key(cfg, "S14", 0)["epochs"] == 3
    key = oracle.train_key(dataclasses.replace(cfg, ema=0.99, shift=0.03), "S2", 4)
    assert (key["ema"], key["shift"]) == (0.99, 0.03)
    assert oracle.read_train_key({"epochs": 7}) == {"epochs": 7, "ema": 0.0, "shift": 0.0,
                                                    "shard": True}
    assert oracle.read_train_key(key) == {**key, "shard": True}
    one = oracle.train_key(dataclasses.replace(cfg, shard=False), "S2", 4)
    assert one == {"epochs": 7, "lr": 2e-3, "batch_size": 16, "rank": 8, "seed": 4,
                   "shard": False}
    assert oracle.read_train_key(one)["shard"] is False


def test_training_mismatch_lists_the_fields_trained_otherwise():
    """The one check `evaluate.py --compare --oracle` and `sc_jax.joint` pair an oracle with:
    each differing field as (stored, wanted), in `keys`' order; a missing field is None; an
    oracle cached before the optional fields counts them at their defaults."""
    cfg = oracle.OracleConfig(train_episodes=70, real_train_episodes=30, epochs=7, real_epochs=3,
                              lr=2e-3, batch_size=16)
    stored = {"data": {"episodes": 30}, "train": {"epochs": 3, "lr": 2e-3, "batch_size": 16,
                                                  "rank": 8, "seed": 1}}
    assert oracle.training_mismatch(cfg, "S14", 1, stored) == []  # the UR5 sizes
    assert oracle.training_mismatch(cfg, "S2", 1, stored) == [("episodes", 30, 70),
                                                              ("epochs", 3, 7)]
    assert oracle.training_mismatch(cfg, "S14", 2, stored) == [("seed", 1, 2)]
    assert oracle.training_mismatch(cfg, "S14", 2, stored, ("episodes", "lr")) == []
    ema = dataclasses.replace(cfg, ema=0.99)
    assert oracle.training_mismatch(ema, "S14", 1, stored) == [("ema", 0.0, 0.99)]
    # …and one cached before the `demo` preset's one-device epochs was trained sharded.
    one = dataclasses.replace(cfg, shard=False)
    assert oracle.training_mismatch(one, "S14", 1, stored) == [("shard", True, False)]
    assert oracle.training_mismatch(cfg, "S14", 1, {"data": {}, "train": {"epochs": 3}}) == [
        ("episodes", None, 30), ("lr", None, 2e-3), ("batch_size", None, 16), ("rank", None, 8),
        ("seed", None, 1)]


def test_oracle_trains_evaluates_on_its_episodes_and_caches(tmp_path, monkeypatch, tiny_base):
    """End to end on a tiny random base: train S13's LoRA, evaluate expert / base / oracle, and
    check the rows against rollouts made here from the library's parts (the episodes of
    `episode_key`, the agent, the instruction context), then that a rerun is served from the
    cache without a rollout."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tasks
    from sc_jax import agent, pretrain
    from sc_jax import text as text_lib
    from tasks import generate, runner

    pre = tiny_base(tmp_path / "base")
    params, pc, _ = pretrain.load_base(pre.out)
    generate.generate_skill("S13", 16, out=str(tmp_path / "demos"), batch=16, progress=False)
    cfg = oracle.OracleConfig(
        base=pre.out, demos=str(tmp_path / "demos"), out=str(tmp_path / "oracle"),
        report=str(tmp_path / "oracle.md"), train_episodes=16, epochs=2, real_epochs=3,
        batch_size=64, episodes=8, text_cache=str(tmp_path / "text_cache.npz"), progress=False)
    orc = oracle.Oracle(cfg)
    # One sample-set shape for the skills that have demonstrations (S1 has none here).
    from sc_jax.methods import base
    from tasks import dataset

    demos = dataset.load(cfg.demos, "S13")
    assert orc.share_shapes(["S13", "S1"]) == base.stream_shapes([demos])
    assert orc.training_set(demos, 0)[0].capacity == orc.shapes["capacity"]
    row = orc.evaluate("S13", seed=0)
    adapters, record = orc.adapter("S13", seed=0)  # served from its checkpoint now
    assert record == row["config"]["adapter"] and record["samples"] > 0
    assert len(record["epoch_seconds"]) == 3  # S13 is a UR5 skill: `real_epochs`
    assert np.isfinite(record["final"]["nll"])
    # The training curve: one mean NLL per epoch, the last one the final summary's.
    assert len(record["epoch_nll"]) == 3 and record["epoch_nll"][-1] == record["final"]["nll"]
    # Training moved B off its zero init (SPEC §2: B starts at 0).
    assert max(float(jnp.max(jnp.abs(a.B))) for a in jax.tree.leaves(
        adapters, is_leaf=lambda x: hasattr(x, "B"))) > 0

    env = tasks.make("S13")
    key = oracle.episode_key(0, "S13")
    episodes = runner.sample_episodes(env, key, 8, "test")
    ctx = agent.instruction_context(text_lib.TextEncoder(cache_path=cfg.text_cache), "ur5")(
        episodes)
    policy = agent.make_agent(pc, cfg.replan_every)
    for name, ad in (("oracle", adapters), ("base", jax.tree.map(jnp.zeros_like, adapters))):
        res = runner.rollout(policy, env, key, 8, episodes=episodes,
                             params=agent.agent_params(params, ad), context=ctx)
        assert row[name]["n"] == 8
        assert row[name]["success"] == float(np.mean(res.success)), name
        assert row[name]["mean_length"] == float(np.mean(res.length)), name

    def expert_on(k):
        eps = runner.sample_episodes(env, k, 8, "test")
        return runner.rollout(runner.scripted_policy(env), env, k, 8, episodes=eps,
                              context={"variation": jnp.asarray(eps.variation),
                                       "mode": jnp.full((8,), runner.EXPERT, jnp.int32)})

    expert = expert_on(key)
    assert row["expert"]["success"] == float(np.mean(expert.success))
    # The episode lengths identify the episodes: other episodes of the same skill differ.
    assert row["expert"]["mean_length"] == float(np.mean(expert.length))
    assert float(np.mean(expert_on(jax.random.key(99)).length)) != row["expert"]["mean_length"]

    def no_rollout(*a, **k):
        raise AssertionError("a cached evaluation ran a rollout")

    monkeypatch.setattr(runner, "rollout", no_rollout)
    assert oracle.Oracle(cfg).evaluate("S13", seed=0) == json.loads(json.dumps(row))
    # The base is known by its weights: the same weights saved again by another run (another
    # config.json: its pretraining times differ) serve the same cache; other weights do not.
    import dataclasses

    from sc_jax import checkpoint, knowledge

    again = tmp_path / "base_again"
    checkpoint.save(again, {"params": params}, kind=pretrain.KIND,
                    config={"policy": dataclasses.asdict(pc), "pretrain": dataclasses.asdict(pre),
                            "record": {"seconds": 12.3}})
    same = oracle.Oracle(dataclasses.replace(cfg, base=str(again)))
    assert same.base_id == orc.base_id == knowledge.tree_hash(params)[:16]
    assert same.evaluate("S13", seed=0) == json.loads(json.dumps(row))
    other = tmp_path / "base_other"
    checkpoint.save(other, {"params": jax.tree.map(lambda x: x + 1.0, params)},
                    kind=pretrain.KIND, config={"policy": dataclasses.asdict(pc),
                                                "pretrain": dataclasses.asdict(pre)})
    assert oracle.Oracle(dataclasses.replace(cfg, base=str(other))).base_id != orc.base_id
