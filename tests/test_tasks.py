"""Smoke and expert tests over the whole skill registry (tasks/), small batches for CI.

One recorded expert rollout per skill serves every check (one compile per skill): jit
reset/step inside the vmapped rollout, observation shapes, no NaN over a full episode,
determinism for a fixed key, expert success, and the episode bookkeeping.

The skills' compiles are the largest part of the suite's time, so the rollouts are compiled at
XLA backend optimisation level 0 (`runner.FAST_COMPILE`: S11's first call 48 s instead of 64 s;
the 16 episodes then run in 5.5 s instead of 1.2 s), except the stream test's two skills: its
toy run generates their demonstrations with this very program at the default level (same
batch, horizon and context), which is then compiled once for both.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_stream import STREAM

import tasks
from tasks import obs as obs_lib
from tasks import runner

SKILL_IDS = [s.skill_id for s in tasks.SKILLS]
N = 16


@pytest.fixture(scope="module", params=SKILL_IDS)
def recorded(request):
    env = tasks.make(request.param)
    key = jax.random.key(7)
    ep = runner.sample_episodes(env, key, N, split="all")
    ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(N, jnp.int32)}
    options = None if request.param in STREAM else runner.FAST_COMPILE
    run = lambda: runner.rollout(runner.scripted_policy(env), env, key, N, episodes=ep,  # noqa: E731
                                 context=ctx, record=True, compiler_options=options)
    return env, ep, run(), run()


def test_registry_covers_ids_and_names():
    for s in tasks.SKILLS:
        assert tasks.info(s.skill_id) is s and tasks.info(s.name) is s
        assert s.embodiment in ("franka", "ur5") and s.role in ("train", "test")
    with pytest.raises(KeyError, match="unknown skill"):
        tasks.info("S99")
    with pytest.raises(TypeError):
        tasks.info(5)


def test_phrasings_distinct_within_and_across_skills():
    seen = {}
    for s in tasks.SKILLS:
        env = tasks.make(s.skill_id)
        phr = [p for v in env.variations for p in v.phrasings]
        assert len(phr) >= 20, f"{s.skill_id}: {len(phr)} phrasings, need >= 20"
        assert len(set(phr)) == len(phr), f"{s.skill_id}: duplicate phrasings"
        for v in env.variations:
            assert v.train and v.test, f"{s.skill_id}/{v.key}: needs train and test phrasings"
        for p in phr:
            assert p not in seen, f"{p!r} in both {seen.get(p)} and {s.skill_id}"
            seen[p] = s.skill_id
        assert len(env.variations) >= 2, f"{s.skill_id}: a skill needs >= 2 variations"


def test_shapes_no_nan_and_expert_succeeds(recorded):
    env, ep, res, _ = recorded
    traj = res.trajectory
    spec = obs_lib.spec()
    for k, shape in spec.items():
        assert traj["obs"][k].shape == (N, env.max_episode_steps) + shape
    assert traj["action"].shape == (N, env.max_episode_steps, 5)
    for i in range(N):
        n = res.length[i]
        for k in spec:
            assert np.all(np.isfinite(traj["obs"][k][i, :n])), f"{env.skill_id}: NaN in {k}"
    assert not res.nan.any()
    mask = traj["obs"]["mask"][:, 0]
    assert np.all(mask.sum(-1) == env.num_objects)
    # padded slots are exactly zero
    pad = traj["obs"]["objects"][:, 0, env.num_objects:]
    assert np.all(pad == 0)
    # The expert of each episode's own variation succeeds (≥ 95% is checked at 512 episodes
    # by `python -m tasks.check`; 16 episodes here allow one failure).
    assert res.success.sum() >= N - 1, f"{env.skill_id}: expert {res.success.sum()}/{N}"
    assert np.all(res.length[res.success] < env.max_episode_steps + 1)


def test_deterministic_for_fixed_key(recorded):
    _, _, a, b = recorded
    np.testing.assert_array_equal(a.success, b.success)
    np.testing.assert_array_equal(a.length, b.length)
    np.testing.assert_array_equal(a.trajectory["obs"]["objects"], b.trajectory["obs"]["objects"])
    np.testing.assert_array_equal(a.trajectory["action"], b.trajectory["action"])
