"""The stream end to end (issue 6): a two-skill toy run of train.py, resume, routing, ablations.

The toy run uses a randomly initialised tiny base (pretraining is not what is tested here) and
16 scripted demonstrations per skill; success rates are whatever they are — the tests check
the mechanics: every stage recorded, knowledge bases saved and reloadable, results written,
a resumed stream identical to an uninterrupted one, and the ablation flags doing what they say.
"""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_subspace import _np_weights  # the NumPy Eq. 11 reference

import tasks
import train as train_mod
from sc_jax import knowledge, pretrain, runtime, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax import text as text_lib
from sc_jax.methods import base
from sc_jax.methods.skillscrafter import SkillsCrafter, SkillsCrafterConfig
from sc_jax.text import TextEncoder
from tasks import dataset
from tasks import obs as obs_lib

STREAM = ("S13", "S1")


@pytest.fixture(scope="module")
def toy(tmp_path_factory, tiny_base):
    """A tiny random base, the toy run config and the uninterrupted run (both methods)."""
    root = tmp_path_factory.mktemp("stream")
    pre = tiny_base(root / "base")
    cfg = dataclasses.replace(
        train_mod.presets()["tiny"][1], run=str(root / "full"), pretrain=pre,
        data=train_mod.DataConfig(root=str(root / "demos"), sim_episodes=16, real_episodes=16,
                                  batch=16),
        # The weight EMA on, as in the `demo` preset: the stream, its resume and its knowledge
        # base run through `training.with_ema` / `ema_params`.
        train=dataclasses.replace(train_mod.TrainConfig(), epochs=2, batch_size=64, ema=0.9),
        # As many evaluation episodes as the demonstrations' batch: the evaluations run the MJX
        # programs that generated the demonstrations (as the `demo` preset's 200 and 200).
        episodes=16, open_world_every=0, success_matrix=True, eval_skills=STREAM,
        text_cache=str(root / "text_cache.npz"), progress=False, workers=1, method_processes=1)
    real = base.evaluate

    def recorded(env, method, key, num_episodes, **kw):
        res, ctx = real(env, method, key, num_episodes, **kw)
        EVALUATIONS.append({"method": method.name, "skill": env.skill_id,
                            "upto": kw.get("upto"), "key": np.asarray(jax.random.key_data(key)),
                            "weights": np.asarray(ctx.get("weights", ())),  # Seq-FT: none
                            "success": res.success,
                            "length": res.length})
        return res, ctx

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(base, "evaluate", recorded)
        assert train_mod.train(cfg) == 0
    return cfg, root


EVALUATIONS: list[dict] = []  # every `base.evaluate` call of the toy run, in order


def _kb_arrays(directory: Path) -> dict:
    """Every array of the newest version of a knowledge base, by file and name."""
    from safetensors.numpy import load_file

    d = directory / (directory / knowledge.LATEST).read_text().strip()
    files = sorted(d.glob("skill_*.safetensors"))
    assert files
    return {f"{f.name}/{k}": v for f in files for k, v in load_file(str(f)).items()}


def test_toy_stream_runs_end_to_end(toy):
    cfg, _ = toy
    run = Path(cfg.run)
    progress = json.loads((run / "progress.json").read_text())
    results = json.loads((run / "results.json").read_text())
    assert set(results) == {"skillscrafter", "seqft"}
    for name in ("skillscrafter", "seqft"):
        stages = progress["methods"][name]["stages"]
        assert [s["skill"] for s in stages] == list(STREAM)
        for s in stages:
            assert 0.0 <= s["sr_gt"] <= 1.0
            assert np.isfinite(s["train"]["loss"])
        assert list(stages[1]["matrix_row"]) == list(STREAM)  # the success matrix
        assert knowledge.versions(run / name / "kb") == [s["kb_version"] for s in stages]
        summary = results[name]["summary"]
        assert set(summary["per_skill"]) == set(STREAM)
        for s in STREAM:
            assert results[name]["final"][s]["episodes"] == cfg.episodes
        assert "transfer" in results[name]
    # Two skills of different embodiments: the embodiment mask routes every held-out phrasing.
    assert results["skillscrafter"]["routing_accuracy"] == 1.0
    assert (run / "routing_skillscrafter.png").stat().st_size > 0
    assert "| skillscrafter |" in (run / "results.md").read_text()
    events = [json.loads(line)["event"] for line in open(run / "log.jsonl")]
    assert events.count("stage") == 4 and events[-1] == "done"
    # INA ran at stage 2 and its weights are on the simplex over the one earlier skill.
    # (What INA initialises is checked in test_no_ina_leaves_A_at_random_init.)
    kb = run / "skillscrafter" / "kb"
    skills = json.loads((kb / knowledge.versions(kb)[-1] / "manifest.json").read_text())["skills"]
    assert [s["skill_id"] for s in skills] == list(STREAM)
    assert skills[0]["meta"]["ina_weights"] is None  # skill 1: random A
    ina = skills[1]["meta"]["ina_weights"]
    assert len(ina) == 1 and abs(ina[0] - 1.0) < 1e-6
    assert np.isfinite(progress["methods"]["skillscrafter"]["stages"][1]["train"]["nll"])
    # The stored configuration rebuilds the config the run was started with (what evaluate.py
    # and benchmarks/stage_variants.py load).
    loaded, stored = train_mod.load_run(run)
    assert loaded == cfg and stored == progress
    with pytest.raises(FileNotFoundError, match="no progress.json"):
        train_mod.load_run(run / "missing")


def test_mixtures_of_lora_experts_run_the_stream_and_its_closed_loop(toy):
    """HydraLoRA (`methods.mole`) and BranchLoRA (`methods.branchlora`) through train.py on the
    toy run's base and demonstrations: routed adapters (BranchLoRA's router picked per episode
    by its task selector) in training, in the MJX rollouts of SR_gt and the final evaluation,
    and in the knowledge base (their arithmetic: tests/test_mole.py, tests/test_branchlora.py)."""
    cfg, root = toy
    sub = dataclasses.replace(cfg, run=str(root / "mole"), methods=("hydralora", "branchlora"),
                              success_matrix=False)
    assert train_mod.train(sub) == 0
    run = Path(sub.run)
    progress = json.loads((run / "progress.json").read_text())
    results = json.loads((run / "results.json").read_text())
    for name in sub.methods:
        stages = progress["methods"][name]["stages"]
        assert [s["skill"] for s in stages] == list(STREAM)
        assert all(np.isfinite(s["train"]["nll"]) and 0.0 <= s["sr_gt"] <= 1.0 for s in stages)
        kb = run / name / "kb"
        assert knowledge.versions(kb) == [s["kb_version"] for s in stages]
        assert set(results[name]["final"]) == set(STREAM)
        # The final evaluation of the last skill is its last stage's SR_gt (one measurement)
        final = results[name]["final"][STREAM[-1]]
        assert final["from_stage"] == len(STREAM) - 1
        assert final["successes"] == round(stages[-1]["sr_gt"] * sub.episodes)
    kb = run / "hydralora" / "kb"
    manifest = json.loads((kb / knowledge.versions(kb)[-1] / "manifest.json").read_text())
    assert manifest["config"]["mole"] == {"experts": [16, 16], "top_k": 0, "shared_a": True}
    # Two skills of two robots: each episode's instruction selects its own skill's router
    for t, s in enumerate(STREAM):
        assert results["branchlora"]["final"][s]["top_skill"] == [t] * sub.episodes
        assert results["branchlora"]["final"][s]["weights_mean"][:2] == [t == 0, t == 1]
    assert results["branchlora"]["routing_accuracy"] == 1.0


def test_the_final_evaluation_reuses_the_last_stage_which_is_the_same_measurement(toy):
    """After the last stage nothing changes, so its skill's SR_gt and final ASR are one
    measurement: the same episodes (`evaluation.episode_key`), the same routing weights and the
    same per-episode outcomes. (Earlier sessions drew SR_gt from another key and without the
    top floor, which made FR swing on measurement noise.) train.py therefore takes the last
    stage's entry into the final evaluation instead of running it again; a fresh evaluation of
    the saved knowledge base must give that entry."""
    import evaluate
    from sc_jax.text import TextEncoder

    cfg, _ = toy
    run = Path(cfg.run)
    last, first = STREAM[-1], STREAM[0]
    results = json.loads((run / "results.json").read_text())
    params, pc = train_mod.ensure_base(cfg, lambda *a, **k: None)
    for name in ("skillscrafter", "seqft"):
        calls = [c for c in EVALUATIONS if c["method"] == name]
        # The last skill ran for its SR_gt and the success matrix's last row only; the first
        # skill also in the final evaluation (its key, no `upto`).
        assert [c["upto"] for c in calls if c["skill"] == last] == [len(STREAM), None]
        assert [c["upto"] for c in calls if c["skill"] == first] == [1, None, None, None]
        final = results[name]["final"]
        assert final[last]["from_stage"] == len(STREAM) - 1 and "from_stage" not in final[first]
        sr_gt = [c for c in calls if c["skill"] == last and c["upto"] == len(STREAM)][0]
        assert final[last]["successes"] == int(sr_gt["success"].sum())
        method = train_mod.make_method(name, cfg, params, pc,
                                       TextEncoder(cache_path=cfg.text_cache))
        method.load(run / name / "kb")
        fresh = evaluate.final_record(run, name, method, pc, episodes=cfg.episodes,
                                      seed=cfg.seed, skills=(last,),
                                      replan_every=cfg.replan_every, progress=False,
                                      store=False)["final"][last]
        for field in ("successes", "mean_length", "nan", "weights_mean", "top_skill"):
            assert fresh[field] == final[last][field], f"{name} {field}"
        if name == "skillscrafter":
            np.testing.assert_array_equal(np.asarray(fresh["weights_mean"]),
                                          sr_gt["weights"].mean(0))
    # Stage entries are reused only for the knowledge base they measured, by the same code.
    assert train_mod.last_stage_entries(cfg, run, "seqft") is not None
    assert train_mod.last_stage_entries(dataclasses.replace(cfg, stream=STREAM + ("S2",)),
                                        run, "seqft") is None


def test_evaluate_with_top_routing_writes_aside(toy, monkeypatch):
    import evaluate

    cfg, _ = toy
    run = Path(cfg.run)
    before = (run / "results.json").read_bytes()
    made = []
    real = train_mod.make_method

    def spy(name, c, *args):
        made.append((name, c.skillscrafter))
        return real(name, c, *args)

    monkeypatch.setattr(train_mod, "make_method", spy)
    out = evaluate.evaluate_run(run, episodes=cfg.episodes, skills=("S1",), routing="top",
                                progress=False)
    assert set(out) == {"skillscrafter"} and [m[0] for m in made] == ["skillscrafter"]
    # The spy is the check that TOP is used: in this toy run the embodiment mask leaves one
    # candidate per skill, so every rule gives one-hot weights and the results cannot differ.
    assert made[0][1].top and not cfg.skillscrafter.top  # only the inference rule changed
    saved = json.loads((run / "eval_top" / "results.json").read_text())
    assert saved["skillscrafter"]["final"]["S1"]["episodes"] == cfg.episodes
    made.clear()
    evaluate.evaluate_run(run, episodes=cfg.episodes, skills=("S1",), embed="bare", progress=False)
    assert [(m[0], m[1].embed, m[1].top) for m in made] == [("skillscrafter", "bare", False)]
    assert cfg.skillscrafter.embed != "bare"
    assert (run / "eval_embed_bare" / "results.json").exists()
    assert (run / "results.json").read_bytes() == before
    with pytest.raises(ValueError, match="routing"):
        evaluate.evaluate_run(run, episodes=cfg.episodes, skills=("S1",), routing="nearest")
    with pytest.raises(ValueError, match="embed"):
        evaluate.evaluate_run(run, episodes=cfg.episodes, skills=("S1",), embed="clip")


def test_evaluate_route_prints_the_routing_and_refuses_bad_input(toy, capsys):
    import evaluate

    cfg, _ = toy
    run = Path(cfg.run)
    before = (run / "results.json").read_bytes()
    assert evaluate.main([str(run), "--route", "open the top drawer", "grab the yellow doll",
                          "--embodiment", "franka"]) == 0
    out = capsys.readouterr().out
    assert "Routing over the 2 learned skills" in out
    assert '### "open the top drawer"' in out and '### "grab the yellow doll"' in out
    # The toy run learned S13 (UR5) and S1 (Franka): a Franka robot routes to S1 alone, and
    # the UR5 doll skill matches its instruction better, which the mask is said to forbid.
    assert "the gates of S1 (open-drawer)" in out
    assert "S13 (grab-dolls, ur5) matches it better" in out
    assert (run / "results.json").read_bytes() == before  # nothing evaluated or written
    assert evaluate.main([str(run), "--route", " ", "--embodiment", "ur5"]) == 2
    assert "has no words" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        evaluate.main([str(run), "--route", "open the drawer"])
    assert exc.value.code == 2 and "--route needs --embodiment" in capsys.readouterr().err


def test_two_processes_give_the_numbers_of_one(toy):
    """`method_processes=2` (Seq-FT's stream and final evaluation in a spawned process) and
    `workers=2` (the demonstrations generated by two processes) reproduce the
    in-turn run: every stage record but wall time and memory maps, every final result, every
    knowledge-base array."""
    cfg, root = toy
    par = dataclasses.replace(cfg, run=str(root / "parallel"), workers=2, method_processes=2,
                              data=dataclasses.replace(
        cfg.data, root=str(root / "demos_parallel")))  # the two skills' demos in two processes
    assert train_mod.train(par) == 0
    for sid in STREAM:
        da, db = (dataset.load(r, sid) for r in (cfg.data.root, par.data.root))
        assert da.instruction == db.instruction
        for k in ("proprio", "objects", "mask", "action", "episode_length", "variation"):
            np.testing.assert_array_equal(getattr(da, k), getattr(db, k), err_msg=f"{sid} {k}")
    a = json.loads((Path(cfg.run) / "progress.json").read_text())
    b = json.loads((Path(par.run) / "progress.json").read_text())
    assert set(b["methods"]) == set(cfg.methods)
    drop = {"seconds", "train_seconds", "maps", "compile"}  # wall and compile time, maps
    for name in cfg.methods:
        sa, sb = a["methods"][name]["stages"], b["methods"][name]["stages"]
        assert len(sa) == len(sb) == len(STREAM)
        for x, y in zip(sa, sb, strict=True):
            x, y = ({k: v for k, v in r.items() if k not in drop} for r in (x, y))
            x["train"].pop("seconds", None)
            y["train"].pop("seconds", None)
            # The last stage's entries for the final evaluation: the same but for their time.
            ex, ey = (r.pop("final_entries", {}).get("entries") for r in (x, y))
            assert (ex is None) == (ey is None) == (x["stage"] != len(STREAM) - 1)
            if ex is not None:
                assert ex.keys() == ey.keys()
                for sid in ex:
                    ex[sid].pop("seconds"), ey[sid].pop("seconds")
                    ex[sid].pop("compile"), ey[sid].pop("compile")
                assert ex == ey, name
            assert x == y, name
        fa = _kb_arrays(Path(cfg.run) / name / "kb")
        fb = _kb_arrays(Path(par.run) / name / "kb")
        assert fa.keys() == fb.keys()
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=f"{name} {k}")
    ra = json.loads((Path(cfg.run) / "results.json").read_text())
    rb = json.loads((Path(par.run) / "results.json").read_text())
    for name in cfg.methods:
        for sid, r in ra[name]["final"].items():
            timing = ("seconds", "compile")
            assert {k: v for k, v in r.items() if k not in timing} == \
                {k: v for k, v in rb[name]["final"][sid].items() if k not in timing}
    # Each method's final evaluation was stored by the process that learned it, and the report
    # reused it (evaluate.final_record) rather than evaluating again.
    for name in cfg.methods:
        stored = json.loads((Path(par.run) / name / "final_eval.json").read_text())
        assert stored["final"] == rb[name]["final"]
        # With what it was computed on: the report carries the evaluating process's record.
        assert rb[name]["provenance"] == stored["provenance"]
        assert stored["provenance"]["machine"] == runtime.machine()
        assert stored["provenance"]["code"] == runtime.code_version()


def test_a_failing_second_process_is_reported_and_keeps_saved_work(toy, monkeypatch, capsys):
    cfg, root = toy
    # "broken" is a method only in this process: the spawned one fails to make it.
    monkeypatch.setattr(train_mod, "METHODS", (*train_mod.METHODS, "broken"))
    bad = dataclasses.replace(cfg, run=str(root / "bad_worker"), method_processes=2,
                              stream=("S13",),
                              methods=("skillscrafter", "broken"), final_eval=False)
    assert train_mod.train(bad) == 1
    assert "broken (exit code 1)" in capsys.readouterr().err
    progress = json.loads((Path(bad.run) / "progress.json").read_text())
    assert [s["skill"] for s in progress["methods"]["skillscrafter"]["stages"]] == ["S13"]


def test_unknown_method_fails_before_any_work(toy, capsys):
    cfg, root = toy
    assert train_mod.train(dataclasses.replace(cfg, run=str(root / "typo"),
                                               methods=("skillscrafter", "seqtf"))) == 2
    assert "unknown method 'seqtf'" in capsys.readouterr().err
    assert not (root / "typo").exists()


def test_demonstrations_are_reused_only_if_made_as_configured():
    data = train_mod.DataConfig(seed=0, action_noise=0.0)
    assert data.batch == 200
    meta = {"seed": 0, "batch": 200}
    assert train_mod.demos_unfit(meta, 100, 100, data) is None
    assert train_mod.demos_unfit(meta, 100, 50, data) is None  # more than needed is fine
    assert "has 40 episodes" in train_mod.demos_unfit(meta, 40, 100, data)
    assert "seed 1" in train_mod.demos_unfit(meta, 100, 100, dataclasses.replace(data, seed=1))
    noisy = dataclasses.replace(data, action_noise=0.2)
    # Written before the action-noise option: the expert's own trajectories (σ = 0).
    assert "action noise 0.0, batch 200), need 100 (seed 0, action noise 0.2, batch 200)" in \
        train_mod.demos_unfit(meta, 100, 100, noisy)
    assert train_mod.demos_unfit({"seed": 0, "action_noise": 0.2, "batch": 200}, 100, 100,
                                 noisy) is None
    # Written before the batch was recorded: batches of 256, the default until then.
    assert "batch 256), need 100" in train_mod.demos_unfit({"seed": 0}, 100, 100, data)
    assert train_mod.demos_unfit({"seed": 0}, 100, 100,
                                 dataclasses.replace(data, batch=256)) is None
    # The presets' hashes: the action-noise option at its default left those of earlier runs
    # as they were (ec33468); the generation batch's new default (256 → 200, 2026-12-19)
    # changes the demonstrations' rounding, so the `demo` and `paper` hashes changed (`tiny`
    # sets its own batch): a run made before is not resumed on other data. `demo`'s changed
    # again with its S17/S18 probes after stages 8 and 16 only (29624ab), and with its weight
    # EMA (0.99), and with its 20 epochs per stage (2eaa6f2), and with its stage epochs on one
    # device (6cfcfef); `--train.shard` gives back the hash of the 20-epoch runs before that,
    # with `--train.epochs 10` too that of the EMA runs made before, with `--train.ema 0` that
    # of the runs before those.
    presets = train_mod.presets()
    assert {k: train_mod.stream_hash(v[1]) for k, v in presets.items()} == {
        "demo": "13bb065b63f92ece", "paper": "8d2f4db32aa1323f", "tiny": "b248f1ca69fcba70"}
    demo_train = presets["demo"][1].train

    def demo_with(**train):
        return dataclasses.replace(presets["demo"][1],
                                   train=dataclasses.replace(demo_train, **train))

    assert train_mod.stream_hash(demo_with(shard=True)) == "72d2456a8296a54a"
    assert train_mod.stream_hash(demo_with(shard=True, epochs=10)) == "5951ce4f07435e67"
    assert train_mod.stream_hash(demo_with(shard=True, epochs=10, ema=0.0)) == "c491a8d7970f2536"
    # A later field off its default enters the hash, and is the one change named.
    demo = presets["demo"][1]
    noisy = dataclasses.replace(demo, data=dataclasses.replace(demo.data, action_noise=0.2))
    assert train_mod.stream_hash(noisy) != train_mod.stream_hash(demo)
    assert train_mod.config_changes(train_mod.config_dict(demo), train_mod.config_dict(noisy)) \
        == ["data.action_noise 0.0 → 0.2"]
    # So does O-LoRA's λ1 (a section added later: at its default the hashes above hold).
    from sc_jax.methods.olora import OLoRAConfig

    weak = dataclasses.replace(demo, olora=OLoRAConfig(lam1=0.05))
    assert train_mod.stream_hash(weak) != train_mod.stream_hash(demo)
    assert train_mod.config_changes(train_mod.config_dict(demo), train_mod.config_dict(weak)) \
        == ["olora.lam1 0.5 → 0.05"]
    assert "olora" not in train_mod.hashed_config(train_mod.config_dict(demo))


def test_a_methods_stage_keys_do_not_depend_on_the_other_methods_run():
    """`--methods seqft` learns Seq-FT as the run of both methods does; the presets' keys are
    the seed folded with the method's place in their methods list, then with the stage."""
    demo = train_mod.presets()["demo"][1]
    assert demo.methods == ("skillscrafter", "seqft")
    data = lambda k: jax.random.key_data(k).tolist()  # noqa: E731
    for seed in (0, 3):
        cfg = dataclasses.replace(demo, seed=seed)
        for i, name in enumerate(demo.methods):
            for t in (0, 5):
                want = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), i), t)
                assert data(train_mod.stage_key(cfg, name, t)) == data(want)
        for only in (("seqft",), ("seqft", "skillscrafter")):
            sub = dataclasses.replace(cfg, methods=only)
            assert data(train_mod.stage_key(sub, "seqft", 5)) == \
                data(train_mod.stage_key(cfg, "seqft", 5))
    # A method added later takes the next place: the earlier methods' keys do not move.
    assert train_mod.METHODS[:2] == ("skillscrafter", "seqft")
    assert data(train_mod.stage_key(demo, "ewc", 2)) == data(jax.random.fold_in(
        jax.random.fold_in(jax.random.key(0), train_mod.METHODS.index("ewc")), 2))
    with pytest.raises(ValueError, match="unknown method 'no-such-method'"):
        train_mod.stage_key(demo, "no-such-method", 0)


def test_resuming_another_configuration_says_what_differs(tmp_path, capsys):
    """A run started with the last iterate (made before the `demo` preset's EMA) is refused by
    `--resume` under the preset, before any work, and the error names the changed fields."""
    demo = train_mod.presets()["demo"][1]
    old = dataclasses.replace(demo, run=str(tmp_path / "run"), seed=4,
                              train=dataclasses.replace(demo.train, ema=0.0))
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "progress.json").write_text(json.dumps(
        {"stream_hash": train_mod.stream_hash(old), "config": train_mod.config_dict(old),
         "methods": {}}))
    new = dataclasses.replace(demo, run=old.run, seed=4, resume=True, workers=3)
    assert train_mod.train(new) == 2
    err = capsys.readouterr().err
    assert "was started with another configuration" in err
    assert "its run → this command: train.ema 0.0 → 0.99)" in err  # not workers: not hashed
    d_old, d_new = train_mod.config_dict(old), train_mod.config_dict(new)
    assert train_mod.config_changes(d_old, d_new) == ["train.ema 0.0 → 0.99"]
    assert train_mod.config_changes(d_old, d_old) == []
    # A config stored before a later field existed counts it at its default.
    del d_old["data"]["action_noise"]
    noisy = dataclasses.replace(old, data=dataclasses.replace(old.data, action_noise=0.2))
    assert train_mod.config_changes(d_old, train_mod.config_dict(noisy)) == [
        "data.action_noise 0.0 → 0.2"]


def test_existing_run_needs_resume_or_overwrite(toy):
    cfg, _ = toy
    assert train_mod.train(cfg) == 2  # refuses to clobber


def test_resumed_stream_equals_uninterrupted(toy, monkeypatch):
    cfg, root = toy
    cfg2 = dataclasses.replace(cfg, run=str(root / "resumed"), methods=("skillscrafter",),
                               final_eval=False)
    real_learn = SkillsCrafter.learn

    def crash_at_second(self, stage, data, key):
        if stage == 1:
            raise KeyboardInterrupt("killed")
        return real_learn(self, stage, data, key)

    monkeypatch.setattr(SkillsCrafter, "learn", crash_at_second)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(cfg2)
    progress = json.loads((Path(cfg2.run) / "progress.json").read_text())
    assert len(progress["methods"]["skillscrafter"]["stages"]) == 1
    monkeypatch.setattr(SkillsCrafter, "learn", real_learn)
    assert train_mod.train(dataclasses.replace(cfg2, resume=True)) == 0

    full = json.loads((Path(cfg.run) / "progress.json").read_text())["methods"]["skillscrafter"]
    resumed = json.loads((Path(cfg2.run) / "progress.json").read_text())["methods"][
        "skillscrafter"]
    for a, b in zip(full["stages"], resumed["stages"], strict=True):
        assert a["sr_gt"] == b["sr_gt"] and a["matrix_row"] == b["matrix_row"]
        drop = {"seconds"}  # wall time is the only thing allowed to differ
        assert {k: v for k, v in a["train"].items() if k not in drop} == \
            {k: v for k, v in b["train"].items() if k not in drop}
    fa = _kb_arrays(Path(cfg.run) / "skillscrafter" / "kb")
    fb = _kb_arrays(Path(cfg2.run) / "skillscrafter" / "kb")
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


# ----- SkSA routing with the real encoder ----------------------------------------------------
@pytest.fixture(scope="module")
def encoder():
    """The real encoder, its cache holding every phrasing of every skill, bare and in the SPEC §1
    template (what the tests below encode). The encoder runs fixed-size batches (`sc_jax.text`:
    a text's embedding does not depend on its batch), so each of the tests' small calls, one per
    skill, would cost a full batch: routing 16 skills' phrasings took 101 s so (CI, 2026-12-22),
    and 14 s with the cache, which takes 18 s to fill."""
    enc = TextEncoder()
    texts = []
    for info in tasks.SKILLS:
        env = tasks.make(info.skill_id)
        phrasings = [p for v in env.variations for p in v.phrasings]
        texts += phrasings + [text_lib.prompt(env.embodiment.name, p) for p in phrasings]
    enc.encode(texts)
    return enc


def _routing_method(cfg: SkillsCrafterConfig, encoder) -> SkillsCrafter:
    pc = policy_lib.PRESETS["tiny"]
    params = policy_lib.init_params(jax.random.key(0), pc)
    m = SkillsCrafter(cfg, pc, params, train_mod.TrainConfig(), encoder)
    zero = base.zero_adapters(pc)
    for sid in train_mod.STREAM:
        env = tasks.make(sid)
        phr = [p for v in env.variations for p in v.train]
        v = m.subspace_of(m.route_embeddings(env.embodiment.name, phr))
        m.kb.add(knowledge.SkillEntry(sid, env.name, env.embodiment.name, zero,
                                      base.constant_gates(pc), v, phr, {}))
    return m


@pytest.mark.parametrize("embed", ["bare+embodiment", "template"])
def test_learned_skill_gets_largest_weight(encoder, embed):
    m = _routing_method(SkillsCrafterConfig(embed=embed), encoder)
    for t, sid in enumerate(train_mod.STREAM):
        env = tasks.make(sid)
        held_out = [p for v in env.variations for p in v.test]
        w = m.weights(m.route_embeddings(env.embodiment.name, held_out), env.embodiment.name)
        np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
        assert (w.argmax(1) == t).all(), f"{sid}: {held_out} routed to {w.argmax(1)}"


@pytest.mark.parametrize("rule", ["paper", "official"])
def test_weights_flag_applies_its_rule(encoder, rule):
    """`SkillsCrafterConfig.weights` routes by the rule it names (NumPy, SPEC §3 Eq. 9–11)."""
    m = _routing_method(SkillsCrafterConfig(weights=rule), encoder)
    env = tasks.make("S17")  # never learned: the weights are spread, so the rules differ
    q = m.route_embeddings("franka", [p for v in env.variations for p in v.test])
    got = m.weights(q, "franka")
    franka = np.array([e.embodiment == "franka" for e in m.kb.entries])
    sims = np.stack([np.linalg.norm(q @ np.asarray(e.subspace, np.float64), axis=1)
                     for e in m.kb.entries], 1) / np.linalg.norm(q, axis=1, keepdims=True)
    s = sims[:, franka]
    w = np.stack([_np_weights(row, 5.0, rule) for row in s])
    if rule == "official":
        for row in w:  # the released code's floor: top 0.95, the rest share 0.05
            if row.max() < 0.85:
                top = row.argmax()
                rest = row.sum() - row[top]
                row *= 0.05 / rest
                row[top] = 0.95
    np.testing.assert_allclose(got[:, franka], w, atol=2e-4)
    assert (got[:, ~franka] == 0).all()


def test_sr_gt_routes_by_the_final_evaluations_rule(encoder):
    """Right after stage t, skills 1…t are every learned skill: SR_gt's routing (`upto` = t)
    gives the final evaluation's weights, the `official` top floor included."""
    m = _routing_method(SkillsCrafterConfig(), encoder)  # official weights, floor 0.85
    env = tasks.make("S17")  # never learned: spread similarities, where the floor acts
    eps = tasks.sample_episodes(env, jax.random.key(0), 32)
    final = np.asarray(m.episode_context(env, eps)["weights"])
    sr_gt = np.asarray(m.episode_context(env, eps, upto=len(m.kb))["weights"])
    np.testing.assert_array_equal(sr_gt, final)
    q = m.route_embeddings(env.embodiment.name, eps.instruction)
    unfloored = m.weights(q, env.embodiment.name, over_all=False)
    assert (unfloored.max(1) < 0.85).any()  # the floor changes these episodes' weights …
    np.testing.assert_allclose(final.max(1), np.maximum(unfloored.max(1), 0.95)
                               * (unfloored.max(1) < 0.85) + unfloored.max(1)
                               * (unfloored.max(1) >= 0.85), atol=1e-6)  # … as it says


def test_explain_routing_reports_similarities_weights_and_misfits(encoder):
    """`SkillsCrafter.explain_routing` (evaluate.py --route): Sm against a NumPy computation,
    the weights the agent would use, the held-out reference, and the two warnings."""
    m = _routing_method(SkillsCrafterConfig(), encoder)
    franka = [e.embodiment == "franka" for e in m.kb.entries]
    texts = ["open the drawer", "bake a chocolate cake", tasks.make("S5").variations[0].test[0]]
    out = m.explain_routing(texts, "ur5")
    q32 = np.asarray(encoder.encode(texts))
    q = q32.astype(np.float64)
    sims = np.stack([np.linalg.norm(q @ np.asarray(e.subspace, np.float64), axis=1)
                     for e in m.kb.entries], 1) / np.linalg.norm(q, axis=1, keepdims=True)
    for i, r in enumerate(out["instructions"]):
        np.testing.assert_allclose(r["similarity"], sims[i], atol=1e-5)
        # The agent's weights (one query alone: batching moves the rounding, ~2e-8).
        np.testing.assert_allclose(r["weights"], m.weights(q32[i:i + 1], "ur5")[0], atol=1e-6)
        assert all(r["weights"][t] == 0 for t in range(16) if franka[t])  # the mask
    drawer, cake, buttons = out["instructions"]
    # The held-out phrasings of the learned skills, each against its own skill's subspace.
    held = [(t, p) for t, e in enumerate(m.kb.entries)
            for v in tasks.make(e.skill_id).variations for p in v.test]
    own = [float(np.linalg.norm(encoder.encode([p])[0].astype(np.float64)
                                @ np.asarray(m.kb.entries[t].subspace, np.float64)))
           for t, p in held]
    assert out["reference"]["phrasings"] == len(held)
    np.testing.assert_allclose(out["reference"]["lowest"], min(own), atol=1e-5)
    # A UR5 drawer: S1 (Franka open-drawer) matches it, but the mask keeps it among UR5 skills.
    assert drawer["masked_better"] == "S1" and drawer["top_skill"] in m.kb.skill_ids[12:]
    assert drawer["below_reference"] and cake["below_reference"]
    # A Franka skill's wording for a UR5 robot: S14 (push-two-buttons) is the UR5 counterpart.
    assert buttons["top_skill"] == "S14" and not buttons["truncated"]
    long = m.explain_routing([" ".join(["open the drawer"] * 200)], "franka")["instructions"][0]
    assert long["truncated"] and long["top_skill"] == "S1"
    for bad, err in (([""], ValueError), (["   "], ValueError), ([None], TypeError),
                     ([], ValueError)):
        with pytest.raises(err):
            m.explain_routing(bad, "franka")
    with pytest.raises(ValueError, match="unknown embodiment"):
        m.explain_routing(["open the drawer"], "panda")
    with pytest.raises(ValueError, match="initial observation"):
        _routing_method(SkillsCrafterConfig(vm=True), encoder).explain_routing(["x y"], "ur5")


def test_top_ablation_is_one_hot(encoder):
    m = _routing_method(SkillsCrafterConfig(top=True), encoder)
    env = tasks.make("S17")
    q = [p for v in env.variations for p in v.test]
    w = m.weights(m.route_embeddings(env.embodiment.name, q), env.embodiment.name)
    assert set(np.unique(w)) <= {0.0, 1.0} and (w.sum(1) == 1).all()


def test_avg_ablation_subspace_is_one_direction(encoder):
    m = _routing_method(SkillsCrafterConfig(avg=True), encoder)
    v = np.asarray(m.kb.entries[0].subspace)
    norms = np.linalg.norm(v, axis=0)
    assert np.sum(norms > 1e-6) == 1
    env = tasks.make("S1")
    x = m.route_embeddings("franka", [p for vv in env.variations for p in vv.train])
    mean = x.mean(0) / np.linalg.norm(x.mean(0))
    np.testing.assert_allclose(np.abs(v[:, norms.argmax()] @ mean), 1.0, atol=1e-5)


# ----- ablation flags at the start of a stage ------------------------------------------------
@pytest.fixture(scope="module")
def two_stage_data(toy, encoder):
    cfg, _ = toy
    pc = cfg.pretrain.policy
    out = {}
    for sid in STREAM:
        d = dataset.load(cfg.data.root, sid)
        out[sid] = base.stage_data(tasks.make(sid), d, encoder, pc)
    params, _, _ = pretrain.load_base(cfg.pretrain.out, pc)
    return cfg, params, out


def _after_first(cfg, params, data, encoder, **flags) -> SkillsCrafter:
    sc = SkillsCrafterConfig(**flags)
    m = SkillsCrafter(sc, cfg.pretrain.policy, params,
                      dataclasses.replace(cfg.train, epochs=1), encoder)
    m.learn(0, data["S13"], jax.random.key(1))
    return m


def test_no_ina_leaves_A_at_random_init(two_stage_data, encoder):
    cfg, params, data = two_stage_data
    pc = cfg.pretrain.policy
    key = jax.random.key(2)
    random_init = policy_lib.init_adapters(jax.random.split(key, 3)[0], pc)

    m = _after_first(cfg, params, data, encoder, no_ina=True)
    trainable, ina, _ = m.initialise(data["S1"], key)
    assert ina is None
    for got, want in zip(jax.tree.leaves(trainable["adapters"]), jax.tree.leaves(random_init),
                         strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))

    m = _after_first(cfg, params, data, encoder)
    trainable, ina, _ = m.initialise(data["S1"], key)
    np.testing.assert_allclose(ina, [1.0], atol=1e-6)  # one earlier skill: ω = 1
    learned = m.kb.entries[0].adapters
    for layer_got, layer_prev in zip(trainable["adapters"], learned, strict=True):
        for name, lo in layer_got.items():
            # Eq. 1 with one earlier skill: A_t = A_1 (the *trained* A), B_t = 0.
            np.testing.assert_allclose(np.asarray(lo.A), np.asarray(layer_prev[name].A),
                                       atol=1e-6)
            assert not np.any(np.asarray(lo.B))
    assert any(not np.allclose(np.asarray(a.A), np.asarray(b.A))
               for la, lb in zip(trainable["adapters"], random_init, strict=True)
               for a, b in zip(la.values(), lb.values(), strict=True))


def test_no_ggm_trains_no_gates_and_always_injects(two_stage_data, encoder):
    cfg, params, data = two_stage_data
    m = _after_first(cfg, params, data, encoder, no_ggm=True)
    trainable, _, _ = m.initialise(data["S1"], jax.random.key(3))
    assert set(trainable) == {"adapters"}
    gates = m.agent_params()["gates"]
    const = base.constant_gates(cfg.pretrain.policy)
    np.testing.assert_array_equal(np.asarray(gates.b[0]), np.asarray(const.b))
    with_ggm = _after_first(cfg, params, data, encoder)
    assert "gates" in with_ggm.initialise(data["S1"], jax.random.key(3))[0]


def test_no_sot_drops_the_penalty(two_stage_data, encoder):
    cfg, params, data = two_stage_data
    from sc_jax.methods.skillscrafter import skillscrafter_loss

    pc = cfg.pretrain.policy
    m = _after_first(cfg, params, data, encoder)
    trainable, _, _ = m.initialise(data["S1"], jax.random.key(4))
    # Make B_t non-zero so the penalty against the learned B_1 is non-zero.
    trainable["adapters"] = tuple(
        {k: lora_lib.LoRA(A=v.A, B=m.kb.entries[0].adapters[i][k].B) for k, v in layer.items()}
        for i, layer in enumerate(trainable["adapters"]))
    frozen = {"base": params, "prev": base.pad_stack([e.adapters for e in m.kb.entries],
                                                     16, base.zero_adapters(pc))}
    batch = training.gather(data["S1"].samples, jnp.arange(32))
    key = jax.random.key(5)
    with_sot, m1 = skillscrafter_loss(pc, SkillsCrafterConfig())(trainable, frozen, batch, key)
    without, m0 = skillscrafter_loss(pc, SkillsCrafterConfig(no_sot=True))(
        trainable, frozen, batch, key)
    assert "sot" in m1 and "sot" not in m0 and float(m1["sot"]) > 0
    np.testing.assert_allclose(float(with_sot) - float(without), 0.1 * float(m1["sot"]),
                               rtol=1e-5)


@pytest.mark.xdist_group("stream-rollout")  # needs no toy run: free to run beside it
def test_rollout_actions_equal_the_policy_applied_to_the_recorded_observations():
    """Inside `tasks.runner.rollout` (its step-wise engine: the agent's act program, vmapped)
    the agent acts as the policy applied to the same observations outside it — with adapters
    on, including the action head's (measured once to differ inside the fused engine's
    while_loop when the agent used `lax.cond`). The agent sees S13's 4 object slots
    (`Policy.scene_slots`); the recorded observations, applied here, keep all 8."""
    from sc_jax import agent
    from tasks import runner

    pc = policy_lib.PolicyConfig()  # the default policy: the tiny one did not show the fault
    params = policy_lib.init_params(jax.random.key(0), pc)
    ad = policy_lib.init_adapters(jax.random.key(1), pc)
    ad = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.key(2), x.shape), ad)
    env = tasks.make("S13")
    n, key = 4, jax.random.key(3)
    eps = runner.sample_episodes(env, key, n, "train")
    emb = jax.random.normal(jax.random.key(4), (n, pc.text_dim))
    ctx = {"instruction": emb / jnp.linalg.norm(emb, axis=-1, keepdims=True)}
    for every in (1, pc.chunk):
        res = runner.rollout(agent.make_agent(pc, every), env, key, n, 12,
                             params=agent.agent_params(params, ad), context=ctx, episodes=eps,
                             record=True)
        obs, act = res.trajectory["obs"], np.asarray(res.trajectory["action"])
        assert obs["objects"].shape[2] == obs_lib.MAX_OBJECTS > env.num_objects == 4
        for t in range(0, 12, every):
            o = jax.tree.map(lambda x, t=t: jnp.asarray(x[:, t]), obs)
            logits, _ = policy_lib.apply(params, ad, None, o, ctx["instruction"], config=pc)
            plan = np.asarray(policy_lib.decode_logits(logits, pc.decode))
            for j in range(every):
                live = res.length > t + j
                np.testing.assert_allclose(act[live, t + j], plan[live, j], atol=1e-4)


def test_distillation_kl_matches_numpy():
    """LwF's KL (SPEC §8) against NumPy: KL(softmax(t/T) ‖ softmax(s/T)) per action token,
    the masked mean over valid steps; zero when student and teacher agree."""
    from sc_jax.methods.lwf import distillation_kl

    rng = np.random.default_rng(0)
    s, t = (rng.normal(0, 3, (4, 5, 256)).astype(np.float32) for _ in range(2))
    valid = np.array([1, 1, 0, 1], np.float32)

    def np_kl(s, t, valid, temp):
        def log_softmax(x):
            x = x.astype(np.float64) / temp
            m = x.max(-1, keepdims=True)
            return x - m - np.log(np.exp(x - m).sum(-1, keepdims=True))

        lp, lq = log_softmax(t), log_softmax(s)
        kl = (np.exp(lp) * (lp - lq)).sum(-1)  # [4, 5]
        return (kl * valid[:, None]).sum() / (5 * valid.sum())

    for temp in (1.0, 2.0):
        got = float(distillation_kl(jnp.asarray(s), jnp.asarray(t), jnp.asarray(valid), temp))
        np.testing.assert_allclose(got, np_kl(s, t, valid, temp), rtol=1e-5)
        assert got > 0
    assert abs(float(distillation_kl(jnp.asarray(s), jnp.asarray(s), jnp.asarray(valid)))) < 1e-6
    # A sample with no valid step contributes 0, not NaN.
    assert float(distillation_kl(jnp.asarray(s), jnp.asarray(t), jnp.zeros(4))) == 0.0


def test_lwf_is_seqft_distilled_from_its_last_adapter(two_stage_data, encoder, tmp_path):
    """LwF-LoRA: its first stage is Seq-FT's; its loss is Seq-FT's NLL plus the KL to the
    teacher (zero, with a zero gradient, at the teacher itself); its second stage stays closer
    to the teacher on the batches it trains on than Seq-FT's does; it saves and loads."""
    from sc_jax.methods import LwF, SeqFT
    from sc_jax.methods.lwf import lwf_loss

    cfg, params, data = two_stage_data
    pc = cfg.pretrain.policy
    tc = dataclasses.replace(cfg.train, lr=1e-3)
    lwf, seqft = (M(pc, params, tc, encoder, progress=False) for M in (LwF, SeqFT))
    for m in (lwf, seqft):
        m.learn(0, data["S13"], jax.random.key(7))
    for a, b in zip(jax.tree.leaves(lwf.adapters), jax.tree.leaves(seqft.adapters), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    teacher = lwf.adapters
    batch = training.gather(data["S1"].samples, jnp.arange(32))
    key = jax.random.key(8)
    frozen = {"base": params, "teacher": teacher}
    (loss, m), g = jax.value_and_grad(lwf_loss(pc), has_aux=True)(teacher, frozen, batch, key)
    (nll, _), g_nll = jax.value_and_grad(training.bc_loss(pc), has_aux=True)(
        teacher, params, batch, key)
    assert abs(float(m["kl"])) < 1e-6
    np.testing.assert_allclose(float(loss), float(nll), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_nll), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)

    meta = lwf.learn(1, data["S1"], jax.random.key(9))
    seqft.learn(1, data["S1"], jax.random.key(9))
    assert meta["train"]["kl"] > 0

    def kl_to_teacher(adapters) -> float:
        return float(lwf_loss(pc)(adapters, frozen, batch, key)[1]["kl"])

    assert kl_to_teacher(lwf.adapters) < kl_to_teacher(seqft.adapters)
    lwf.save(tmp_path / "kb")
    back = train_mod.make_method("lwf", dataclasses.replace(cfg, train=tc), params, pc, encoder)
    back.load(tmp_path / "kb")
    assert back.describe()["temperature"] == 2.0 and len(back.kb) == 2
    for a, b in zip(jax.tree.leaves(back.adapters), jax.tree.leaves(lwf.adapters), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Seq-FT's adapters have LwF's shapes: only the manifest's method name tells them apart.
    for other in ("seqft", "skillscrafter"):
        with pytest.raises(knowledge.KnowledgeError, match="of method 'lwf', not of "
                                                           f"'{other}'"):
            train_mod.make_method(other, dataclasses.replace(cfg, train=tc), params, pc,
                                  encoder).load(tmp_path / "kb")


def test_olora_trains_fresh_orthogonal_adapters_and_routes_top_1(two_stage_data, encoder):
    """O-LoRA + SkSA: each skill's A starts at its own random init (no INA) and trains against
    O-LoRA's A-penalty (its A overlaps the earlier A less than the same training without the
    penalty, i.e. SkillsCrafter with no_ina, no_ggm, top and no SOT, under the same key); no
    gates; SkSA's one-hot top-1 at test (`top`, tested with the TOP ablation); the loss adds
    λ1 times the penalty."""
    from sc_jax import orthogonal
    from sc_jax.methods import OLoRA
    from sc_jax.methods.olora import LAMBDA_1, OLoRAConfig, olora_loss

    cfg, params, data = two_stage_data
    pc = cfg.pretrain.policy
    tc = dataclasses.replace(cfg.train, lr=1e-3)
    plain_cfg = SkillsCrafterConfig(no_ina=True, no_ggm=True, top=True, no_sot=True)
    olora = OLoRA(SkillsCrafterConfig(), pc, params, tc, encoder, progress=False)
    plain = SkillsCrafter(plain_cfg, pc, params, tc, encoder, progress=False)
    assert olora.cfg == plain_cfg
    for m in (olora, plain):
        m.learn(0, data["S13"], jax.random.key(11))
    key = jax.random.key(12)
    trainable, ina, _ = olora.initialise(data["S1"], key)
    assert ina is None and set(trainable) == {"adapters"}
    random_init = policy_lib.init_adapters(jax.random.split(key, 3)[0], pc)
    for got, want in zip(jax.tree.leaves(trainable), jax.tree.leaves(random_init), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))

    frozen = {"base": params, "prev": base.pad_stack([e.adapters for e in olora.kb.entries],
                                                     16, base.zero_adapters(pc))}
    batch = training.gather(data["S1"].samples, jnp.arange(32))
    loss, m = olora_loss(pc)(trainable, frozen, batch, key)
    nll, _ = training.bc_loss(pc)(trainable["adapters"], params, batch, key)
    assert float(m["olora"]) > 0
    np.testing.assert_allclose(float(loss), float(nll) + LAMBDA_1 * float(m["olora"]), rtol=1e-5)
    loss_5, _ = olora_loss(pc, 0.05)(trainable, frozen, batch, key)
    np.testing.assert_allclose(float(loss_5), float(nll) + 0.05 * float(m["olora"]), rtol=1e-5)

    meta = olora.learn(1, data["S1"], key)
    plain.learn(1, data["S1"], key)
    assert "olora" in meta["train"]
    # `--olora.lam1 0`: the penalty weighs nothing and O-LoRA trains as the plain method does.
    free = train_mod.make_method(
        "olora", dataclasses.replace(cfg, train=tc, olora=OLoRAConfig(lam1=0.0)), params, pc,
        encoder)
    assert free.describe()["lambda_1"] == 0.0 and olora.describe()["lambda_1"] == LAMBDA_1
    free.learn(0, data["S13"], jax.random.key(11))
    free.learn(1, data["S1"], key)
    for a, b in zip(jax.tree.leaves(free.kb.entries[1].adapters),
                    jax.tree.leaves(plain.kb.entries[1].adapters), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="lam1"):
            OLoRAConfig(lam1=bad)

    def overlap(m) -> float:
        prev = jax.tree.map(lambda x: x[None], m.kb.entries[0].adapters)
        return float(orthogonal.a_overlap_penalty_tree(prev, m.kb.entries[1].adapters))

    assert overlap(olora) < overlap(plain)
    gates = olora.agent_params()["gates"]
    np.testing.assert_array_equal(np.asarray(gates.b[1]),
                                  np.asarray(base.constant_gates(pc).b))


def test_ewc_penalty_and_fisher_match_numpy(two_stage_data):
    """EWC-LoRA's two numeric parts (SPEC §8) against independent computations: the penalty
    Σ F (θ − θ*)² in NumPy over the flattened trees; the Fisher diagonal (vmapped per-sample
    gradients in blocks) against a Python loop of `jax.grad` on one-row batches, averaged in
    NumPy, with the padding past `count` (here mid-block) adding nothing."""
    from sc_jax.methods.ewc import ewc_penalty, fisher_diagonal

    cfg, params, data = two_stage_data
    pc = cfg.pretrain.policy
    rng = np.random.default_rng(3)
    like = policy_lib.init_adapters(jax.random.key(4), pc)
    theta, anchor, fisher = (jax.tree.map(lambda x: jnp.asarray(
        rng.normal(size=x.shape).astype(np.float32)), like) for _ in range(3))
    fisher = jax.tree.map(jnp.abs, fisher)
    want = sum(float(np.sum(np.asarray(f, np.float64) * (np.asarray(t, np.float64)
                                                         - np.asarray(a, np.float64)) ** 2))
               for t, a, f in zip(*(jax.tree.leaves(x) for x in (theta, anchor, fisher)),
                                  strict=True))
    np.testing.assert_allclose(float(ewc_penalty(theta, anchor, fisher)), want, rtol=1e-5)
    assert float(ewc_penalty(theta, theta, fisher)) == 0.0

    # Adapters with a non-zero B, so that every entry has a gradient.
    adapters = jax.tree.map(lambda x: x + 0.05 * jnp.asarray(
        rng.normal(size=x.shape).astype(np.float32)), like)
    n = 21
    s = data["S1"].samples
    small = s.replace(count=jnp.asarray(n, jnp.int32),
                      weight=jnp.where(jnp.arange(s.capacity) < n, s.weight, 0.0))
    got = fisher_diagonal(training.bc_loss(pc), block=8)(adapters, params, small,
                                                          jax.random.key(0))
    loss = training.bc_loss(pc)
    grad_one = jax.grad(lambda a, b: loss(a, params, b, jax.random.key(0))[0])
    total = [np.zeros(x.shape, np.float64) for x in jax.tree.leaves(adapters)]
    for i in range(n):
        g = grad_one(adapters, training.gather(s, jnp.asarray([i])))
        for acc, leaf in zip(total, jax.tree.leaves(g), strict=True):
            acc += np.asarray(leaf, np.float64) ** 2
    for acc, leaf in zip(total, jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(np.asarray(leaf), acc / n, rtol=2e-4, atol=1e-12)
    assert all(float(np.asarray(x).max()) > 0 for x in jax.tree.leaves(got))


def test_ewc_is_seqft_pulled_to_its_last_adapter(two_stage_data, encoder, tmp_path):
    """EWC-LoRA: its first stage is Seq-FT's; each snapshot keeps the running Fisher, F_1 the
    first skill's at its adapter and F_2 = F(skill 2 at θ_2) + γ F_1; the second stage's loss
    is the NLL plus (λ/2) Σ F_1 (θ − θ_1)²; with a large λ it ends nearer θ_1 (in that
    Fisher-weighted distance) than Seq-FT under the same key, with λ = 0 where Seq-FT does;
    the knowledge base, Fisher included, saves and loads."""
    from sc_jax.methods import EWC, EWCConfig, SeqFT
    from sc_jax.methods.ewc import ewc_loss, ewc_penalty, fisher_diagonal

    cfg, params, data = two_stage_data
    pc = cfg.pretrain.policy
    tc = dataclasses.replace(cfg.train, lr=1e-3)
    fisher_of = fisher_diagonal(training.bc_loss(pc))
    strong, free = (EWC(pc, params, tc, encoder, progress=False, ewc=EWCConfig(lam=lam))
                    for lam in (1e4, 0.0))
    seqft = SeqFT(pc, params, tc, encoder, progress=False)
    for m in (strong, free, seqft):
        m.learn(0, data["S13"], jax.random.key(7))
    for a, b in zip(jax.tree.leaves(strong.adapters), jax.tree.leaves(seqft.adapters),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    theta_1, f_1 = strong.adapters, strong.fisher
    for a, b in zip(jax.tree.leaves(f_1), jax.tree.leaves(
            fisher_of(theta_1, params, data["S13"].samples, jax.random.key(0))), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)

    batch = training.gather(data["S1"].samples, jnp.arange(32))
    key = jax.random.key(8)
    frozen = {"base": params, "anchor": theta_1, "fisher": f_1}
    moved = jax.tree.map(lambda x: x + 0.01, theta_1)
    loss, m = ewc_loss(pc, 3.0)(moved, frozen, batch, key)
    nll, _ = training.bc_loss(pc)(moved, params, batch, key)
    np.testing.assert_allclose(float(m["ewc"]), float(ewc_penalty(moved, theta_1, f_1)),
                               rtol=1e-6)
    np.testing.assert_allclose(float(loss), float(nll) + 1.5 * float(m["ewc"]), rtol=1e-5)

    for m in (strong, free, seqft):
        m.learn(1, data["S1"], jax.random.key(9))
    for a, b in zip(jax.tree.leaves(free.adapters), jax.tree.leaves(seqft.adapters),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)

    def drift(m) -> float:
        return float(ewc_penalty(m.adapters, theta_1, f_1))

    assert drift(strong) < 0.5 * drift(seqft)
    f_2 = fisher_of(strong.adapters, params, data["S1"].samples, jax.random.key(0))
    for got, new, old in zip(*(jax.tree.leaves(x) for x in (strong.fisher, f_2, f_1)),
                             strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(new) + 0.9 * np.asarray(old),
                                   rtol=1e-5, atol=1e-12)
    assert strong.kb.entries[1].meta["fisher"]["sum"] > 0

    strong.save(tmp_path / "kb")
    back = train_mod.make_method(
        "ewc", dataclasses.replace(cfg, train=tc, ewc=EWCConfig(lam=1e4)), params, pc, encoder)
    back.load(tmp_path / "kb")
    assert back.describe()["lambda"] == 1e4 and len(back.kb) == 2
    for x, y in ((back.adapters, strong.adapters), (back.fisher, strong.fisher),
                 (back.kb.entries[0].state, f_1)):
        for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="lam"):
        EWCConfig(lam=-1.0)
    with pytest.raises(ValueError, match="gamma"):
        EWCConfig(gamma=1.5)
