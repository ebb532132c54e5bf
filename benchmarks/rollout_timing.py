"""What `compile_flags.py` and `rollout_engine.py` time: a skill's two rollouts in the order of
`make demo` — the scripted expert recording demonstrations, then a randomly initialised agent
(its rollouts run to the horizon, as most evaluation episodes do) — each timed on its first
call (trace + compile + run) and on the median of further calls (run only)."""

from __future__ import annotations

import functools
import statistics
import time


def random_agent():
    """`(PolicyConfig, agent params)`: the default architecture, randomly initialised."""
    import jax

    from sc_jax import agent
    from sc_jax import policy as policy_lib

    pc = policy_lib.PRESETS["default"]
    return pc, agent.agent_params(policy_lib.init_params(jax.random.key(0), pc),
                                  policy_lib.init_adapters(jax.random.key(1), pc))


def skill_calls(env, pc, params, episodes: int, engine: str) -> dict:
    """`{"expert_record": call, "agent": call}`: the two rollouts of `env` on the same
    `episodes` training-phrasing episodes, with `tasks.runner.rollout`'s `engine`."""
    import jax
    import jax.numpy as jnp

    from sc_jax import agent
    from tasks import runner

    ep = runner.sample_episodes(env, jax.random.key(2), episodes, split="train")
    expert_ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(episodes, jnp.int32)}
    agent_ctx = {"instruction": jax.random.normal(jax.random.key(3), (episodes, pc.text_dim))}
    return {
        "expert_record": functools.partial(
            runner.rollout, runner.scripted_policy(env), env, None, episodes, episodes=ep,
            context=expert_ctx, record=True, engine=engine),
        "agent": functools.partial(
            runner.rollout, agent.make_agent(pc), env, None, episodes, episodes=ep,
            params=params, context=agent_ctx, engine=engine),
    }


def time_call(call, repeats: int) -> tuple[dict, object]:
    """`(row, result)`: first-call and median run seconds, compile account, success, steps."""
    from sc_jax import runtime

    c0 = runtime.compile_clock()
    t0 = time.perf_counter()
    res = call()
    first = time.perf_counter() - t0
    clock = runtime.compile_delta(c0)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = call()
        runs.append(time.perf_counter() - t0)
    run = statistics.median(runs)
    row = {"first_s": round(first, 2), "run_s": round(run, 3), "compile_s": round(first - run, 2),
           "trace_s": clock["trace_s"], "backend_s": clock["backend_s"],
           "success": float(res.success.mean()), "steps": int(res.length.sum())}
    return row, res
