"""Pretraining's primitive demonstrations: generated in two processes, the same as in one, and
the expert behind them sound (P1 and P4 here; `test_training.py` rolls out the other four)."""

import dataclasses

import numpy as np

from sc_jax import pretrain
from tasks import dataset
from tasks import obs as obs_lib
from tasks import primitives as prim

# Episodes per primitive. Both tests generate at this batch, so the second loads the first's
# compiled rollouts from the persistent cache.
N = 16


def test_primitives_generated_in_two_processes_equal_those_made_in_turn(tmp_path, monkeypatch):
    # Two primitives, one per embodiment, 16 episodes each (the parent alone reads the list; the
    # spawned generators build each primitive by its id).
    two = [p for p in prim.PRIMITIVES if p.skill_id in ("P1", "P4")]
    assert len(two) == 2
    monkeypatch.setattr(prim, "PRIMITIVES", two)
    cfg = dataclasses.replace(pretrain.PRESETS["demo"], episodes=N)
    out = {}
    for workers in (2, 1):
        c = dataclasses.replace(cfg, data_dir=str(tmp_path / f"w{workers}"))
        demos, seconds, account = pretrain.ensure_primitive_data(c, progress=False,
                                                                 workers=workers)
        assert [d.skill_id for d in demos] == ["P1", "P4"] and seconds > 0
        # Each generator ran (compiled or loaded) at least its rollout program, in whichever
        # process it ran.
        assert account["programs"] >= 2, account
        out[workers] = demos
        # Present now: loaded, nothing generated.
        again, seconds, account = pretrain.ensure_primitive_data(c, progress=False,
                                                                 workers=workers)
        assert seconds == 0.0 and [d.num_episodes for d in again] == [N, N]
        assert account["programs"] == 0 and account["backend_s"] == 0.0
    for a, b in zip(out[2], out[1], strict=True):
        assert a.num_episodes == b.num_episodes == N and a.instruction == b.instruction
        for k in ("proprio", "objects", "mask", "action", "episode_length", "variation"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=f"{a.skill_id} {k}")
    assert dataset.load(str(tmp_path / "w2"), "P1").meta["seed"] == cfg.seed
    # The expert behind the data (what `test_training.test_primitive_experts_succeed` checks for
    # the other primitives, from the generator's own rollouts of 16 or more episodes): no
    # episode diverged, most succeed (failed ones are dropped), and every kept step has the
    # observation layout with exactly the primitive's objects present.
    for d in out[1]:
        env = prim.make_primitive(d.skill_id)
        assert d.meta["diverged"] == 0 and d.meta["attempted"] >= N, d.meta
        # Pushing a free cube is the least reliable expert (~80%).
        assert d.meta["expert_success_rate"] >= 0.6, d.meta
        assert d.objects.shape[1:] == obs_lib.spec()["objects"]
        assert np.all(d.mask.sum(-1) == env.num_objects)
        for k in ("proprio", "objects", "action"):
            assert np.all(np.isfinite(getattr(d, k))), f"{d.skill_id}: NaN in {k}"


def test_pretrain_writes_a_base_that_loads_and_is_deterministic(tmp_path, monkeypatch):
    """`pretrain.pretrain` end to end on two primitives and the tiny policy: the checkpoint loads
    with its architecture, a second run refuses to clobber it, and `--overwrite` reuses the
    demonstrations and trains the same base (same seed: the same parameters, bit for bit)."""
    import jax
    import pytest

    from sc_jax import checkpoint
    from sc_jax import policy as policy_lib

    monkeypatch.setattr(prim, "PRIMITIVES",
                        [p for p in prim.PRIMITIVES if p.skill_id in ("P1", "P4")])
    pc = policy_lib.PRESETS["tiny"]
    cfg = dataclasses.replace(
        pretrain.PRESETS["demo"], policy=pc, episodes=N, epochs=2, batch_size=32, warmup_steps=2,
        val_fraction=0.25, data_dir=str(tmp_path / "data"), out=str(tmp_path / "base"),
        text_cache=str(tmp_path / "text_cache.npz"), progress=False)
    first = pretrain.pretrain(cfg, workers=1)
    assert first["episodes"] == {"P1": N, "P4": N} and first["val_samples"] > 0
    assert first["generate_seconds"] > 0 and np.isfinite(first["train"]["nll"])
    assert len(first["epoch_seconds"]) == 2 and np.isfinite(first["val"]["nll"])
    params, stored, meta = pretrain.load_base(cfg.out, pc)
    assert stored == pc and meta["config"]["summary"]["samples"] == first["samples"]
    with pytest.raises(checkpoint.CheckpointError, match="--overwrite"):
        pretrain.pretrain(cfg, workers=1)
    again = pretrain.pretrain(dataclasses.replace(cfg, overwrite=True), workers=1)
    assert again["generate_seconds"] == 0.0 and again["generate_compile"]["programs"] == 0
    assert again["train"] == first["train"] and again["val"] == first["val"]
    jax.tree.map(np.testing.assert_array_equal, params, pretrain.load_base(cfg.out)[0])
