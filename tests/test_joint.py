"""The multi-task joint upper bound (`sc_jax.joint`): its data, training, evaluation and report."""

import dataclasses
import json

import pytest

from sc_jax import joint, oracle


def test_joint_defaults_are_the_demo_preset():
    """`python -m sc_jax.joint` without options trains as a `train.py demo` stage trains, on
    that run's base and demonstrations, and evaluates as many episodes as the run."""
    import train

    demo = train.presets()["demo"][1]
    c = joint.JointConfig()
    assert c.skills == demo.stream and c.base == demo.pretrain.out and c.demos == demo.data.root
    assert (c.train_episodes, c.real_train_episodes) == (demo.data.sim_episodes,
                                                         demo.data.real_episodes)
    assert (c.epochs, c.lr, c.batch_size, c.ema, c.shift, c.shard) == (
        demo.train.epochs, demo.train.lr, demo.train.batch_size, demo.train.ema,
        demo.train.shift, demo.train.shard)
    assert (c.episodes, c.replan_every, c.text_cache) == (demo.episodes, demo.replan_every,
                                                          demo.text_cache)
    # …and its oracle is the run's per-skill oracle (`oracle.config_for`, what
    # `evaluate.py --compare --oracle` checks a run against).
    want = oracle.config_for(demo.data, demo.train, base=demo.pretrain.out)
    got = joint.oracle_config(c)
    for s in ("S1", "S13"):
        assert oracle.train_key(got, s, 0) == oracle.train_key(want, s, 0)
        assert oracle.train_episodes(got, s) == oracle.train_episodes(want, s)


def _eval(skill, seed, base_id, joint_p=None, oracle_p=None, expert_p=1.0, n=200,
          episodes=200, split="test"):
    rate = lambda p: {"success": p, "n": n, "ci95": [0.0, 1.0]}  # noqa: E731
    out = {"skill": skill, "config": {"base": base_id, "episodes": episodes, "replan_every": 1,
                                      "split": split, "seed": seed}}
    if joint_p is not None:
        out["joint"] = rate(joint_p)
    if oracle_p is not None:
        out |= {"oracle": rate(oracle_p), "expert": rate(expert_p)}
    return out


def test_report_sets_joint_beside_the_matching_oracle(tmp_path):
    """Hand-made caches: two seeds of S1, one of S2 and S17; an oracle that matches for S1 and
    one trained with other epochs for S2. The means and the notes, by hand."""
    cfg = joint.JointConfig(skills=("S1", "S2"), out=str(tmp_path / "joint"),
                            oracle=str(tmp_path / "oracle"), report=str(tmp_path / "j.md"),
                            seeds=(0, 1), base="b")
    oc = joint.oracle_config(cfg)

    def put_joint(skill, seed, p):
        d = joint.seed_dir(cfg.out, seed) / skill
        d.mkdir(parents=True)
        (d / "eval.json").write_text(json.dumps(_eval(skill, seed, "id", joint_p=p)))

    def put_oracle(skill, seed, p, expert, **train_changes):
        d = oracle.skill_dir(cfg.oracle, seed, skill)
        (d / "adapter").mkdir(parents=True)
        (d / "eval.json").write_text(json.dumps(_eval(skill, seed, "id", oracle_p=p,
                                                      expert_p=expert)))
        key = {**oracle.train_key(oc, skill, seed), **train_changes}
        (d / "adapter" / "config.json").write_text(json.dumps(
            {"config": {"data": {"episodes": oracle.train_episodes(oc, skill)}, "train": key}}))

    put_joint("S1", 0, 0.40)
    put_joint("S1", 1, 0.30)
    put_joint("S2", 0, 0.10)
    put_joint("S17", 0, 0.0)
    put_oracle("S1", 0, 0.50, 1.0)
    put_oracle("S1", 1, 0.70, 0.9)
    put_oracle("S2", 0, 0.20, 1.0, epochs=cfg.epochs + 1)
    # Another base's evaluation is not read.
    d = joint.seed_dir(cfg.out, 1) / "S2"
    d.mkdir(parents=True)
    (d / "eval.json").write_text(json.dumps(_eval("S2", 1, "other", joint_p=0.9)))

    s = joint.summarize(cfg, "id")
    s1, s2 = s["per_skill"]["S1"], s["per_skill"]["S2"]
    assert s1["joint"] == pytest.approx(0.35) and s1["joint_by_seed"] == [0.40, 0.30]
    assert s1["episodes"] == 400 and s1["oracle"] == pytest.approx(0.60)
    assert s1["expert"] == pytest.approx(0.95)
    assert s2["joint_by_seed"] == [0.10] and s2["oracle"] is None
    assert s["notes"] == {"S2": "oracle trained otherwise (epochs)"}
    assert not s["per_skill"]["S17"]["trained"] and s["trained"] == ["S1", "S2"]
    assert s["joint_mean"] == pytest.approx((0.35 + 0.10) / 2)  # S17 is not trained
    # Seed 0 has both trained skills: (0.40 + 0.10) / 2; seed 1 has no S2 on this base.
    assert s["joint_by_seed"] == {0: pytest.approx(0.25)}
    assert s["paired"] == ["S1"] and s["paired_oracle"] == pytest.approx(0.60)
    # The pooled Wilson interval of 140 successes in 400 (textbook formula, by hand):
    # p = .35, z = 1.96: centre (.35 + 1.96²/800) / (1 + 1.96²/400) = .35143, half-width
    # 1.96 √(.35·.65/400 + 1.96²/640000) / 1.009604 = .04654: .30489 to .39797.
    assert s1["ci95"][0] == pytest.approx(0.30489, abs=1e-4)
    assert s1["ci95"][1] == pytest.approx(0.39797, abs=1e-4)
    text = joint.write_report(cfg, "id")
    assert "| S1 | open-drawer | franka | yes | 400 | 35.0 | 40.0 / 30.0 | 30.5–39.8 | 60.0 | " \
           "-25.0 | 95.0 |" in text
    assert "joint 35.0, oracle 60.0, joint/oracle = 0.58" in text
    assert "joint 22.5 (per seed: seed 0: 25.0)." in text
    assert "S2: oracle trained otherwise (epochs)" in text
    # An oracle evaluated on other episodes (another count) does not match either.
    (oracle.skill_dir(cfg.oracle, 0, "S1") / "eval.json").write_text(
        json.dumps(_eval("S1", 0, "id", oracle_p=0.5, episodes=100)))
    assert joint.oracle_row(cfg, "id", "S1", 0) == (
        None, "oracle evaluated otherwise (episodes)")
    assert joint.oracle_row(cfg, "id", "S3", 0) == (None, "no oracle")


def test_joint_trains_on_both_skills_and_evaluates_on_the_oracle_episodes(
        tmp_path, monkeypatch, tiny_base):
    """End to end on a tiny random base and two skills of two embodiments: the joint set is
    the two skills' samples with one instruction table; the evaluation is a rollout of the one
    adapter on the oracle's episodes, made here from the library's parts; a rerun is served
    from the caches and another epoch count retrains."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tasks
    from sc_jax import agent, pretrain, training
    from sc_jax import text as text_lib
    from tasks import dataset, generate, runner

    pre = tiny_base(tmp_path / "base")
    params, pc, _ = pretrain.load_base(pre.out)
    for s in ("S13", "S1"):
        generate.generate_skill(s, 16, out=str(tmp_path / "demos"), batch=16, progress=False)
    cfg = joint.JointConfig(
        skills=("S13", "S1"), base=pre.out, demos=str(tmp_path / "demos"),
        out=str(tmp_path / "joint"), report=str(tmp_path / "joint.md"), train_episodes=12,
        real_train_episodes=10, epochs=2, batch_size=64, episodes=8,
        text_cache=str(tmp_path / "text_cache.npz"), progress=False)
    j = joint.Joint(cfg)
    demos = j.demos()
    assert [d.num_episodes for d in demos] == [10, 12]  # S13 is UR5: real_train_episodes
    data = j.training_set(demos)
    # Row by row, the joint set is each skill's own sample set, S13's then S1's, and every
    # row's instruction embedding is the one its own skill's set gives it.
    enc = text_lib.TextEncoder(cache_path=cfg.text_cache)
    own = [training.host_samples([d], enc, pc.chunk) for d in demos]
    n = [o["proprio"].shape[0] for o in own]
    assert int(data.count) == sum(n)
    got_emb = np.asarray(data.embeddings)[np.asarray(data.instruction)[: sum(n)]]
    want_emb = np.concatenate([o["embeddings"][o["instruction"]] for o in own])
    np.testing.assert_array_equal(got_emb, want_emb)
    np.testing.assert_array_equal(np.asarray(data.actions)[: sum(n)],
                                  np.concatenate([o["actions"] for o in own]))
    slots = data.objects.shape[1]
    np.testing.assert_array_equal(np.asarray(data.objects)[: sum(n)],
                                  np.concatenate([o["objects"][:, :slots] for o in own]))
    assert np.asarray(data.weight)[sum(n):].sum() == 0  # the padding does not train

    row = j.evaluate("S13", seed=0)
    adapters, record = j.adapter(seed=0)  # the one it evaluated with
    assert record == row["config"]["adapter"] and record["samples"] == sum(n)
    assert record["samples_by_skill"] == {"S13": n[0], "S1": n[1]}
    assert len(record["epoch_nll"]) == 2 and np.isfinite(record["final"]["nll"])
    assert max(float(jnp.max(jnp.abs(a.B))) for a in jax.tree.leaves(
        adapters, is_leaf=lambda x: hasattr(x, "B"))) > 0  # trained off B's zero init

    env = tasks.make("S13")
    key = oracle.episode_key(0, "S13")
    episodes = runner.sample_episodes(env, key, 8, "test")
    ctx = agent.instruction_context(enc, "ur5")(episodes)
    res = runner.rollout(agent.make_agent(pc, 1), env, key, 8, episodes=episodes,
                         params=agent.agent_params(params, adapters), context=ctx)
    assert row["joint"]["n"] == 8
    assert row["joint"]["success"] == float(np.mean(res.success))
    assert row["joint"]["mean_length"] == float(np.mean(res.length))

    def no_rollout(*a, **k):
        raise AssertionError("a cached evaluation ran a rollout")

    with monkeypatch.context() as mp:
        mp.setattr(runner, "rollout", no_rollout)
        assert joint.Joint(cfg).evaluate("S13", seed=0) == json.loads(json.dumps(row))
    other = joint.Joint(dataclasses.replace(cfg, epochs=3))
    assert len(other.adapter(seed=0)[1]["epoch_nll"]) == 3  # retrained, not served
    # Another rank: its own adapter shape, the base policy's scale s = α / r kept.
    wide = joint.Joint(dataclasses.replace(cfg, rank=16, out=str(tmp_path / "joint16")))
    assert wide.policy.lora_rank == 16 and wide.policy.lora_scale == pc.lora_scale
    assert all(a.A.shape[0] == 16 for a in jax.tree.leaves(
        wide.adapter(seed=0)[0], is_leaf=lambda x: hasattr(x, "B")))
    # Without the skill's demonstrations: a clear error that names the command to make them.
    with pytest.raises(dataset.DatasetError, match="python -m tasks.generate --skill S2"):
        joint.Joint(dataclasses.replace(cfg, skills=("S2",))).demos()


def test_cli_refuses_an_unknown_skill_and_a_missing_base(capsys, tmp_path):
    assert joint.main(["--skills", "S99"]) == 2
    assert "S99" in capsys.readouterr().err
    assert joint.main(["--base", str(tmp_path / "none"), "--out", str(tmp_path / "j")]) == 2
    assert "no pretrained base" in capsys.readouterr().err
