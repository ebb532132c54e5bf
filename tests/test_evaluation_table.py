"""The markdown table of `sc_jax.evaluation.markdown` (what evaluate.py prints and writes)."""

import math
from pathlib import Path

from sc_jax import evaluation


def _result(per_skill, routing):
    return {"summary": {"per_skill": per_skill, "asr_mean": 0.25, "fr_mean": math.nan,
                        "asr_mean_stream": math.nan, "fr_mean_stream": math.nan},
            "routing_accuracy": routing}


def test_markdown_rows_and_missing_values():
    ps = {"S1": {"asr": 0.5, "ci95": (0.43, 0.57), "sr_gt": 0.6, "fr": (0.6 - 0.5) / 0.6},
          "S17": {"asr": 0.0, "ci95": (0.0, 0.019), "sr_gt": 0.0, "fr": math.nan}}
    md = evaluation.markdown({"m": _result(ps, 1.0)})
    assert "| m | 50.0 | 0.0 | 25.0 |" in md  # ASR row: S1, S17, mean
    assert "| S1 | 50.0 | 43.0–57.0 | 60.0 | 16.7 |" in md
    assert "| S17 | 0.0 | 0.0–1.9 | 0.0 | n/a |" in md
    assert "held-out phrasings): 100.0%" in md
    # An evaluation of S17/S18 only has no S1–S16 means and no routing accuracy: "n/a", no "%".
    md = evaluation.markdown({"m": _result(ps, math.nan)})
    assert "held-out phrasings): n/a\n" in md
    assert "mean ASR S1–S16 n/a, mean FR S1–S16 n/a" in md and "n/a%" not in md


def _clock(trace, lower, backend, programs, hits, wait=None):
    c = {"trace_s": trace, "lower_s": lower, "backend_s": backend, "cache_load_s": 0.0,
         "programs": programs, "cache_hits": hits}
    if wait is not None:  # runs made before the lock wait was clocked have no lock_wait_s
        c["lock_wait_s"] = wait
    return c


def test_time_account_adds_stage_and_final_times():
    stages = [
        {"train_seconds": 30.0, "seconds": 75.0,
         "compile": {"train": _clock(1.0, 0.5, 4.0, 2, 0),
                     "eval": _clock(6.0, 3.0, 25.0, 1, 0, wait=0.0)}},
        {"train_seconds": 20.0, "seconds": 33.0,
         "compile": {"train": _clock(0.0, 0.0, 0.0, 0, 0),
                     "eval": _clock(5.0, 2.0, 3.0, 1, 1, wait=4.0)}},
    ]
    final = {"S1": {"seconds": 13.0, "compile": _clock(0.0, 0.0, 0.0, 0, 0, wait=0.0)},
             "S2": {"seconds": 40.0, "compile": _clock(5.0, 2.0, 21.0, 1, 0, wait=6.0)}}
    a = evaluation.time_account({"stages": stages, "final": final})
    # By hand: training 30 + 20 s, of it compiling 1 + 0.5 + 4; stage evaluations (75 − 30) +
    # (33 − 20) s, of it 6 + 3 + 25 + 5 + 2 + 3; final 13 + 40 s, of it 5 + 2 + 21; programs
    # 2 + 1 + 1 + 1 = 5 built, 1 of them from the cache; waits 4 s (stage 2), 6 s (final S2);
    # unknown (None) where a clock has no lock_wait_s (the training clocks here).
    assert a["train"] == {"seconds": 50.0, "compile_seconds": 5.5, "lock_wait_seconds": None}
    assert a["stage_eval"] == {"seconds": 58.0, "compile_seconds": 44.0,
                               "lock_wait_seconds": 4.0}
    assert a["final_eval"] == {"seconds": 53.0, "compile_seconds": 28.0,
                               "lock_wait_seconds": 6.0}
    assert a["programs"] == {"built": 5, "cache_loaded": 1}
    ps = {"S1": {"asr": 0.5, "ci95": (0.43, 0.57), "sr_gt": 0.6, "fr": 1 / 6}}
    md = evaluation.markdown({"m": {**_result(ps, 1.0), "stages": stages, "final": final}})
    assert "| m | 0.8 | 0.1 | 1.0 | 0.7 | 0.1 | 0.9 | 0.5 | 0.1 | 5 (1) |" in md
    # A run made before the lock wait was clocked: "n/a", not 0.0.
    unclocked = [{**st, "compile": {k: {n: v for n, v in c.items() if n != "lock_wait_s"}
                                    for k, c in st["compile"].items()}} for st in stages]
    assert evaluation.time_account({"stages": unclocked, "final": final})[
        "stage_eval"]["lock_wait_seconds"] is None
    md = evaluation.markdown({"m": {**_result(ps, 1.0), "stages": unclocked, "final": final}})
    assert "| m | 0.8 | 0.1 | 1.0 | 0.7 | n/a | 0.9 | 0.5 | 0.1 | 5 (1) |" in md
    # A run made before the compile clock has no such table.
    old = [{k: v for k, v in s.items() if k != "compile"} for s in stages]
    assert evaluation.time_account({"stages": old, "final": final}) is None
    assert "Where the time went" not in evaluation.markdown(
        {"m": {**_result(ps, 1.0), "stages": old, "final": final}})


def test_evaluate_cli_choices_match_the_library():
    # evaluate.py spells its --routing / --embed choices out (its CLI does not import JAX);
    # they must be exactly what SkillsCrafterConfig accepts.
    import evaluate
    from sc_jax.methods import skillscrafter

    assert evaluate.EMBED_MODES == skillscrafter.EMBED_MODES
    assert set(evaluate.ROUTINGS) == {"top", *skillscrafter.WEIGHTS}
    for w in skillscrafter.WEIGHTS:
        assert skillscrafter.SkillsCrafterConfig(weights=w).weights == w
    for e in skillscrafter.EMBED_MODES:
        assert skillscrafter.SkillsCrafterConfig(embed=e).embed == e


def test_provenance_line_in_the_report():
    ps = {"S1": {"asr": 0.5, "ci95": (0.43, 0.57), "sr_gt": 0.6, "fr": (0.6 - 0.5) / 0.6}}
    prov = {"machine": {"cpu": "Test CPU", "simd": ["avx2", "fma"], "cores": 2,
                        "python": "3.11.9", "jax": "0.0.1"},
            "code": {"commit": "0123456789abcdef" * 2 + "01234567", "dirty": True}}
    md = evaluation.markdown({"m": {**_result(ps, 1.0), "provenance": prov}})
    assert ("- final evaluation computed on Test CPU (avx2, fma), 2 cores, Python 3.11.9, "
            "JAX 0.0.1; commit 0123456789ab with uncommitted changes\n") in md
    prov["code"] = None
    assert "; code outside a git checkout" in evaluation.markdown(
        {"m": {**_result(ps, 1.0), "provenance": prov}})
    # Results written before provenance was recorded have no line.
    assert "computed on" not in evaluation.markdown({"m": _result(ps, 1.0)})


def _fake_run(root, name, seed, asr, base_hash="ab" * 32, ema=0.0, shard=True):
    """A run directory as train.py and evaluate.py leave it, for what --compare reads."""
    import dataclasses
    import json

    import train

    run = root / name
    kb = run / "skillscrafter" / "kb"
    (kb / "v0002").mkdir(parents=True)
    (kb / "LATEST").write_text("v0002\n")
    (kb / "v0002" / "manifest.json").write_text(json.dumps({"base_hash": base_hash}))
    cfg = train.RunConfig(
        run=str(run), stream=tuple(sorted(asr)), seed=seed,
        pretrain=dataclasses.replace(train.PretrainConfig(), out="runs/base"),
        data=dataclasses.replace(train.DataConfig(), root="data/demos", sim_episodes=100,
                                 real_episodes=50),
        train=dataclasses.replace(train.TrainConfig(), epochs=10, lr=1e-3, batch_size=32,
                                  ema=ema, shard=shard))
    (run / "progress.json").write_text(json.dumps({"config": train.config_dict(cfg)}))
    ps = {s: {"asr": a, "ci95": (0.0, 1.0), "sr_gt": a, "fr": 0.0} for s, a in asr.items()}
    (run / "results.json").write_text(json.dumps({"skillscrafter": _result(ps, 1.0)}))
    return str(run)


def _fake_oracle(root, seed, success, base="ab" * 8, epochs=10, ema=None, episodes=None,
                 shift=None, shard=True):
    """Oracle caches as `sc_jax.oracle` leaves them; `episodes`: each skill's demonstrations
    (default: the fake run's, 100 per Franka and 50 per UR5 skill)."""
    import json

    for s, p in success.items():
        d = root / f"seed{seed}" / s
        (d / "adapter").mkdir(parents=True)
        (d / "eval.json").write_text(json.dumps({"config": {"base": base},
                                                 "oracle": {"success": p, "n": 200}}))
        # As `Oracle.adapter_config` writes it: "ema", "shift" and "shard" only when set.
        train = {"epochs": epochs, "lr": 1e-3, "batch_size": 32, **({"ema": ema} if ema else {}),
                 **({"shift": shift} if shift else {}), **({} if shard else {"shard": False})}
        (d / "adapter" / "config.json").write_text(json.dumps(
            {"config": {"data": {"episodes": episodes or (50 if s in ("S13", "S14") else 100)},
                        "train": train}}))


def test_compare_against_the_oracle_of_each_runs_seed(tmp_path, capsys):
    import pytest

    import evaluate

    a = _fake_run(tmp_path, "a", 0, {"S1": 0.5, "S2": 0.1})
    b = _fake_run(tmp_path, "b", 1, {"S1": 0.3, "S2": 0.1})
    orc = tmp_path / "oracle"
    _fake_oracle(orc, 0, {"S1": 0.4, "S2": 0.2})
    _fake_oracle(orc, 1, {"S1": 0.6, "S2": 0.2})
    md = evaluate.oracle_comparison([a, b], str(orc))
    # Seed 0: mean ASR (50 + 10) / 2 = 30 against the oracle's (40 + 20) / 2 = 30: ratio 1.00.
    assert "| a/skillscrafter | 0 | 2 | 30.0 | 30.0 | 1.00 | 200 |" in md
    # Seed 1, its own oracle: 20 against 40, ratio 0.50.
    assert "| b/skillscrafter | 1 | 2 | 20.0 | 40.0 | 0.50 | 200 |" in md
    # Over both: 25 against 35 (0.714), the ratio of the means, not the mean of the ratios
    # (0.75).
    assert "mean over the 2 runs: 25.0% against the oracle's 35.0% (ratio 0.71)" in md
    assert "| a/skillscrafter | +10.0 | -10.0 |" in md
    assert "| b/skillscrafter | -30.0 | -10.0 |" in md
    # An oracle trained on another base is refused; so is a seed without its oracle.
    _fake_oracle(tmp_path / "other", 0, {"S1": 0.4, "S2": 0.2}, base="cd" * 8)
    with pytest.raises(ValueError, match="not comparable"):
        evaluate.oracle_comparison([a], str(tmp_path / "other"))
    with pytest.raises(FileNotFoundError, match=r"seed1 has no oracle of S1, S2 .*--seeds 1"):
        evaluate.oracle_comparison([b], str(tmp_path / "other"))
    # The command it gives trains the oracle the run's way: parsed by the oracle's own CLI, it
    # is the `config_for` of the run's data and training (with and without the weight EMA).
    import re
    import shlex

    import tyro

    import train
    from sc_jax import oracle as oracle_mod

    for run, ema in ((b, 0.0), (_fake_run(tmp_path, "b_ema", 1, {"S1": 0.3}, ema=0.99), 0.99)):
        with pytest.raises(FileNotFoundError) as err:
            evaluate.oracle_comparison([run], str(tmp_path / "other"))
        argv = shlex.split(re.search(r"`python -m sc_jax.oracle (.*)`", str(err.value))[1])
        assert ("--ema" in argv) == bool(ema)
        run_cfg, _ = train.load_run(run)
        assert tyro.cli(oracle_mod.OracleConfig, args=argv) == oracle_mod.config_for(
            run_cfg.data, run_cfg.train, base="runs/base", seeds=(1,),
            skills=tuple(run_cfg.stream), out=str(tmp_path / "other"))
        assert run_cfg.train.ema == ema
    _fake_oracle(tmp_path / "longer", 0, {"S1": 0.4, "S2": 0.2}, epochs=20)
    with pytest.raises(ValueError, match=r"not trained as .*: epochs 20 \(run 10\)"):
        evaluate.oracle_comparison([a], str(tmp_path / "longer"))
    _fake_oracle(tmp_path / "ema", 0, {"S1": 0.4, "S2": 0.2}, ema=0.99)
    with pytest.raises(ValueError, match=r"not trained as .*: ema 0.99 \(run 0.0\)"):
        evaluate.oracle_comparison([a], str(tmp_path / "ema"))
    _fake_oracle(tmp_path / "shift", 0, {"S1": 0.4, "S2": 0.2}, shift=0.03)
    with pytest.raises(ValueError, match=r"not trained as .*: shift 0.03 \(run 0.0\)"):
        evaluate.oracle_comparison([a], str(tmp_path / "shift"))
    # A run of one-device epochs (the `demo` preset's) against an oracle trained sharded: the
    # gradients are summed otherwise, so it is refused; its own oracle is compared.
    one = _fake_run(tmp_path, "one", 0, {"S1": 0.5, "S2": 0.1}, shard=False)
    with pytest.raises(ValueError, match=r"not trained as .*: shard True \(run False\)"):
        evaluate.oracle_comparison([one], str(orc))
    _fake_oracle(tmp_path / "one_device", 0, {"S1": 0.4, "S2": 0.2}, shard=False)
    assert "| one/skillscrafter | 0 | 2 | 30.0 | 30.0 | 1.00 | 200 |" in (
        evaluate.oracle_comparison([one], str(tmp_path / "one_device")))
    # The demonstrations are counted by embodiment: a UR5 skill's oracle trains on the run's
    # 50, a Franka skill's on its 100.
    c = _fake_run(tmp_path, "c", 0, {"S1": 0.5, "S13": 0.1})
    _fake_oracle(tmp_path / "ur5", 0, {"S1": 0.4, "S13": 0.2})
    assert "| c/skillscrafter | 0 | 2 | 30.0 | 30.0 | 1.00 | 200 |" in evaluate.oracle_comparison(
        [c], str(tmp_path / "ur5"))
    _fake_oracle(tmp_path / "ur5_100", 0, {"S1": 0.4, "S13": 0.2}, episodes=100)
    with pytest.raises(ValueError, match=r"S13 was not trained as .*: demonstrations 100 "
                                         r"\(run 50\)"):
        evaluate.oracle_comparison([c], str(tmp_path / "ur5_100"))
    # A run whose knowledge base is gone is compared, and its base said to be unchecked.
    import shutil

    shutil.rmtree(Path(a) / "skillscrafter" / "kb")
    md = evaluate.oracle_comparison([a], str(orc))
    assert "| a/skillscrafter | 0 | 2 | 30.0 | 30.0 | 1.00 | 200 |" in md
    assert "base not checked (no readable knowledge base): a/skillscrafter" in md
    # The command line prints both tables, or an error and nothing else.
    capsys.readouterr()
    assert evaluate.main(["--compare", b, "--oracle", str(orc)]) == 0
    out = capsys.readouterr().out
    assert "### ASR (%)" in out and "| b/skillscrafter | 1 | 2 | 20.0 | 40.0 | 0.50 | 200 |" in out
    assert evaluate.main(["--compare", b, "--oracle", str(tmp_path / "other")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "seed1 has no oracle of S1, S2" in err


def _fake_joint(root, seed, success, base="ab" * 8, episodes=None, epochs=10, ema=0.0,
                rank=8, stale=(), recorded=True):
    """A joint bound's cache as `sc_jax.joint` leaves it: the adapter's checkpoint (its
    config as `Joint.adapter_config` writes it) and one evaluation per skill of `success`;
    `stale`: skills whose evaluation is of another adapter (another training record);
    `recorded=False`: an adapter config without its training record (nor its evaluations)."""
    import json

    import numpy as np

    from sc_jax import checkpoint, joint

    episodes = episodes or {s: 50 if s in ("S13", "S14") else 100 for s in success
                            if s not in ("S17", "S18")}  # evaluated, never trained
    record = {"samples": 123, "epoch_nll": [2.5, 2.4]}
    config = {"base": base, "data": [{"skill": s, "sha256": {}, "episodes": n}
                                     for s, n in episodes.items()],
              "train": {"epochs": epochs, "lr": 1e-3, "batch_size": 32, "rank": rank,
                        "ema": ema, "shift": 0.0, "seed": seed}, "record": record}
    if not recorded:
        del config["record"]
    d = joint.seed_dir(root, seed)
    checkpoint.save(d / "adapter", {"adapters": {"w": np.zeros(2, np.float32)}},
                    kind=joint.KIND, config=config, overwrite=True)
    for s, p in success.items():
        (d / s).mkdir(parents=True, exist_ok=True)
        rec = {**record, "samples": 7} if s in stale else record if recorded else None
        (d / s / "eval.json").write_text(json.dumps(
            {"config": {"base": base, "seed": seed, "adapter": rec},
             "joint": {"success": p, "n": 200}}))


def test_compare_against_the_joint_bound_of_each_runs_seed(tmp_path, capsys):
    import re
    import shlex

    import pytest
    import tyro

    import evaluate
    import train
    from sc_jax import joint

    a = _fake_run(tmp_path, "a", 0, {"S1": 0.5, "S2": 0.1})
    b = _fake_run(tmp_path, "b", 1, {"S1": 0.3, "S13": 0.1})
    jnt = tmp_path / "joint"
    _fake_joint(jnt, 0, {"S1": 0.2, "S2": 0.1, "S17": 0.0}, rank=128)  # any rank
    _fake_joint(jnt, 1, {"S1": 0.4, "S13": 0.4})
    md = evaluate.joint_comparison([a, b], str(jnt))
    assert md.startswith("### Against the multi-task joint (")
    assert "| Run / method | seed | skills | mean ASR | joint mean | ratio | joint episodes |" in md
    # Seed 0: (50 + 10) / 2 = 30 against (20 + 10) / 2 = 15, ratio 2.00; seed 1: 20 against 40.
    assert "| a/skillscrafter | 0 | 2 | 30.0 | 15.0 | 2.00 | 200 |" in md
    assert "| b/skillscrafter | 1 | 2 | 20.0 | 40.0 | 0.50 | 200 |" in md
    # Over both, the ratio of the means: 25 against 27.5 (0.91).
    assert "mean over the 2 runs: 25.0% against the joint's 27.5% (ratio 0.91)" in md
    assert "| a/skillscrafter | +30.0 | +0.0 | – |" in md  # columns S1, S2, S13
    assert "| b/skillscrafter | -10.0 | – | -30.0 |" in md
    # Refused: another base, another epoch count, another set of skills, another UR5 data
    # size, an evaluation of another adapter; a seed without a joint gives the command that
    # makes it the run's way (parsed by the joint's own CLI).
    cases = {"base": dict(base="cd" * 8), "epochs": dict(epochs=20),
             "skills": dict(success={"S1": 0.2}), "ur5": dict(episodes={"S1": 100, "S13": 100}),
             "stale": dict(stale=("S13",)), "unrecorded": dict(recorded=False)}
    for name, kw in cases.items():
        _fake_joint(tmp_path / name, 1, **{"success": {"S1": 0.4, "S13": 0.4}, **kw})
    with pytest.raises(ValueError, match="on base cdcdcdcdcdcdcdcd, .*not comparable"):
        evaluate.joint_comparison([b], str(tmp_path / "base"))
    with pytest.raises(ValueError, match=r"not trained as .*: epochs 20 \(run 10\)"):
        evaluate.joint_comparison([b], str(tmp_path / "epochs"))
    with pytest.raises(ValueError, match=r"skills S1 \(run S1 S13\)"):
        evaluate.joint_comparison([b], str(tmp_path / "skills"))
    with pytest.raises(ValueError, match=r"episodes S13 100 \(run 50\)"):
        evaluate.joint_comparison([b], str(tmp_path / "ur5"))
    with pytest.raises(FileNotFoundError, match="S13 has no evaluation of"):
        evaluate.joint_comparison([b], str(tmp_path / "stale"))
    # No training record: nothing to tell its evaluations by (both lack it), refused.
    with pytest.raises(ValueError, match=r"training record None \(run \(written by"):
        evaluate.joint_comparison([b], str(tmp_path / "unrecorded"))
    with pytest.raises(FileNotFoundError, match="has no joint adapter") as err:
        evaluate.joint_comparison([a], str(tmp_path / "epochs"))
    argv = shlex.split(re.search(r"`python -m sc_jax.joint (.*)`", str(err.value))[1])
    run_cfg, _ = train.load_run(a)
    assert tyro.cli(joint.JointConfig, args=argv) == joint.config_for(
        run_cfg.data, run_cfg.train, base="runs/base", seeds=(0,), skills=("S1", "S2"),
        out=str(tmp_path / "epochs"))
    # The command line: --joint beside --oracle, or an error; --joint needs --compare.
    capsys.readouterr()
    assert evaluate.main(["--compare", a, "--joint", str(jnt)]) == 0
    assert "| a/skillscrafter | 0 | 2 | 30.0 | 15.0 | 2.00 | 200 |" in capsys.readouterr().out
    assert evaluate.main(["--compare", a, "--joint", str(tmp_path / "epochs")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "has no joint adapter" in err
    with pytest.raises(SystemExit):
        evaluate.main([a, "--joint", str(jnt)])
