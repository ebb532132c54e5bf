"""Pretraining's primitive demonstrations: generated in two processes, the same as in one."""

import dataclasses

import numpy as np

from sc_jax import pretrain
from tasks import dataset
from tasks import primitives as prim


def test_primitives_generated_in_two_processes_equal_those_made_in_turn(tmp_path, monkeypatch):
    # Two primitives, one per embodiment, 4 episodes each (the parent alone reads the list; the
    # spawned generators build each primitive by its id).
    two = [p for p in prim.PRIMITIVES if p.skill_id in ("P1", "P4")]
    assert len(two) == 2
    monkeypatch.setattr(prim, "PRIMITIVES", two)
    cfg = dataclasses.replace(pretrain.PRESETS["demo"], episodes=4)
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
        assert seconds == 0.0 and [d.num_episodes for d in again] == [4, 4]
        assert account["programs"] == 0 and account["backend_s"] == 0.0
    for a, b in zip(out[2], out[1], strict=True):
        assert a.num_episodes == b.num_episodes == 4 and a.instruction == b.instruction
        for k in ("proprio", "objects", "mask", "action", "episode_length", "variation"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=f"{a.skill_id} {k}")
    assert dataset.load(str(tmp_path / "w2"), "P1").meta["seed"] == cfg.seed
