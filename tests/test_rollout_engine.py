"""`tasks.runner.rollout`'s step-wise engine (the default) against the fused reference.

The step-wise engine drives four programs from Python (the skill's reset and step, the
policy's init and act), so that a skill's expert and agent rollouts share its MJX programs;
`engine="fused"` runs the whole rollout as one `while_loop` program, as before 2026-12-19.
For scripted policies both give the same numbers bit for bit — success, lengths, divergence
flags and recorded trajectories — with episodes that end before the horizon (held while the
others run) and episodes cut by it, and under DART noise. These cases compile at the
default XLA level, the one their users run: at backend level 0 (`FAST_COMPILE`) the two
engines round differently on some CPUs (measured on S13: the DART sum one ulp apart from step 24
on, on an AVX-512 EPYC; the zero and random modes, 53 of 143360 recorded values ≤ 3.6e-7
apart, on an AVX2 EPYC).

A learned policy's actions are not bit-identical between the engines: inside the fused
engine's `while_loop` XLA compiles the policy differently (rounding-level differences, which
contacts amplify: a tiny random agent with the expert mixed in, S13, differed from step 4).
The step-wise engine applies it as a program of its own; `tests/test_stream.py` checks its
actions against the policy applied directly to the recorded observations.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tasks
from tasks import runner

SKILL = "S13"  # a cheap skill (UR5: latency and observation noise too)
N = 8  # even: sharded over the two host devices
HORIZON = 40


@pytest.fixture(scope="module")
def setup():
    env = tasks.make(SKILL)
    ep = runner.sample_episodes(env, jax.random.key(0), N, split="train")
    return env, ep


def _both(env, ep, policy, context, params=None, record=True, options=None):
    return [runner.rollout(policy, env, None, N, HORIZON, episodes=ep, params=params,
                           context=context, record=record, engine=engine,
                           compiler_options=options, fast_reset=False)
            for engine in ("fused", "steps")]


def _assert_same(a, b):
    for f in ("success", "length", "nan"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert (a.trajectory is None) == (b.trajectory is None)
    if a.trajectory is not None:
        la, ta = jax.tree.flatten(a.trajectory)
        lb, tb = jax.tree.flatten(b.trajectory)
        assert ta == tb
        for x, y in zip(la, lb, strict=True):
            assert x.shape == y.shape
            np.testing.assert_array_equal(x, y)


def test_expert_with_dart_noise_recorded(setup):
    env, ep = setup
    ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(N, jnp.int32),
           "action_noise": jnp.full(N, 0.05)}
    a, b = _both(env, ep, runner.scripted_policy(env), ctx, options=None)
    _assert_same(a, b)
    # Both ways an episode stops are exercised: done before the horizon, and cut by it.
    assert (a.length < HORIZON).any() and (a.length == HORIZON).any(), a.length
    # Recorded steps past an episode's end are zeros, as in the fused engine's buffer.
    first = int(np.argmin(a.length))
    assert not np.any(b.trajectory["action"][first, a.length[first]:])


def test_expert_zero_and_random_per_episode(setup):
    """The three scripted modes side by side (the random one draws from each step's key, so
    the keys must be threaded alike), at the default XLA level (see the module docstring)."""
    env, ep = setup
    ctx = {"variation": jnp.asarray(ep.variation),
           "mode": jnp.asarray(np.arange(N) % 3, jnp.int32)}
    a, b = _both(env, ep, runner.scripted_policy(env), ctx)
    _assert_same(a, b)
    assert (a.length < HORIZON).any() and (a.length == HORIZON).any(), a.length


def test_fast_reset_starts_from_the_same_states_to_rounding(setup):
    """The default step-wise rollout compiles `reset` at XLA level 0 (`fast_reset`): the
    initial observations agree with the default level's to float32 rounding."""
    env, ep = setup
    ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(N, jnp.int32)}
    fast, full = (runner.rollout(runner.scripted_policy(env), env, None, N, 4, episodes=ep,
                                 context=ctx, record=True, fast_reset=f) for f in (True, False))
    for k in ("proprio", "objects"):
        a, b = fast.trajectory["obs"][k][:, 0], full.trajectory["obs"][k][:, 0]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5, err_msg=k)
        assert np.abs(a).max() > 0.1  # real states, not zeros


def test_unknown_engine_and_empty_horizon_are_refused(setup):
    env, ep = setup
    with pytest.raises(ValueError, match="engine"):
        runner.rollout(runner.scripted_policy(env), env, None, N, HORIZON, episodes=ep,
                       context={"variation": jnp.asarray(ep.variation),
                                "mode": jnp.zeros(N, jnp.int32)}, engine="warp")
    with pytest.raises(ValueError, match="max_steps"):
        runner.rollout(runner.scripted_policy(env), env, None, N, 0, episodes=ep)
