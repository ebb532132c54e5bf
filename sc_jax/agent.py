"""The closed-loop agent: the policy inside the jitted, vmapped MJX rollout of `tasks.runner`.

`make_agent(config, replan_every)` is a `tasks.runner.Policy` whose

- `params` (shared by every episode, a jit argument) are a dict
  `{"base": θ0, "adapters": None | adapter tree, "gates": None | [L] | GateNets}`;
- per-episode `context` is a dict with at least `"instruction": [text_dim]` (the embedding of
  the templated instruction), and optionally
  - `"weights": [T]` — `params["adapters"]` is then a stack of T skills' adapters (leading
    skill axis) and the episode uses their Eq. 12 aggregate `sc_jax.lora.Mixture` with its own
    weights (one shared copy of the stack, SPEC §3);
  - `"map_weights"`: a tree like the stacked adapters with one `[T]` weight vector per adapted
    map, in place of `"weights"` for the mixture (`"weights"` may still be there for routing
    statistics): SD-LoRA's skill models, whose newest term has a per-map scale;
  - `"skill": []` int — `params["gates"]` is then stacked per skill (`[T, L]` or `GateNets`
    with leading `[T]`) and the episode uses that skill's gates (SPEC §4: top-1 skill's H).
  Other fields are carried along untouched, so routing code can add its own.

Chunk execution: every `replan_every` steps the policy predicts the next z actions and the
agent executes the first `replan_every` of them (1 = receding horizon, z = the whole chunk
open-loop); only those are decoded (`policy.apply(steps=replan_every)`). Both parameters and
context are jit arguments of fixed shapes: a new skill's adapters or new instructions reuse the
compiled rollout of the environment.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax import text as text_lib
from tasks import runner


def agent_params(base: dict, adapters: Any = None, gates: policy_lib.Gates = None) -> dict:
    """The `params` of `make_agent`'s Policy."""
    return {"base": base, "adapters": adapters, "gates": gates}


def resolve(params: dict, context: dict) -> tuple[Any, policy_lib.Gates]:
    """The adapters and gates one episode uses (see the module docstring)."""
    adapters, gates = params["adapters"], params["gates"]
    if "map_weights" in context:  # one weight vector per adapted map (`methods.sdlora`)
        if adapters is None:
            raise ValueError("context has 'map_weights' but params has no adapters")
        adapters = jax.tree.map(lambda l, w: lora_lib.Mixture(l, w), adapters,
                                context["map_weights"], is_leaf=lora_lib.is_lora)
    elif "weights" in context:
        if adapters is None:
            raise ValueError("context has mixture 'weights' but params has no adapters")
        adapters = lora_lib.mixture_tree(adapters, context["weights"])
    if "skill" in context and gates is not None:
        gates = jax.tree.map(lambda x: x[context["skill"]], gates)
    if "skill" in context and adapters is not None:  # per-skill routers (`methods.branchlora`)
        adapters = lora_lib.select_router(adapters, context["skill"])
    return adapters, gates


def make_agent(config: policy_lib.PolicyConfig, replan_every: int = 1,
               ensemble: float | None = None) -> runner.Policy:
    """The policy as a `tasks.runner.Policy` (cached: one object, one compile per skill).

    Args:
      config: the policy architecture.
      replan_every: steps between forward passes, in 1 … `config.chunk`.
      ensemble: None, or temporal ensembling (ACT, Zhao et al. 2023) with this decay m:
        a forward pass at every step (`replan_every` must be 1), and the executed action is
        the weighted mean of the predictions for the current step from the last z chunks,
        the prediction made j steps ago weighted ∝ exp(m·j) (ACT's exp(−m·i) with i = 0 the
        oldest); m = 0 is the plain mean, m < 0 favours the newest.
    """
    if not 1 <= replan_every <= config.chunk:
        raise ValueError(f"replan_every must be in 1..{config.chunk}, got {replan_every}")
    if ensemble is not None:
        if replan_every != 1:
            raise ValueError(f"temporal ensembling predicts at every step: replan_every must "
                             f"be 1, got {replan_every}")
        if not math.isfinite(ensemble):
            raise ValueError(f"ensemble decay must be finite, got {ensemble}")
        return _ensemble_agent(config, float(ensemble))
    return _receding_agent(config, replan_every)


@functools.cache
def _receding_agent(config: policy_lib.PolicyConfig, replan_every: int) -> runner.Policy:
    """`make_agent(config, replan_every)`: see there."""

    def init(params, context, state):
        # `step = replan_every` forces a forward pass at the first step.
        return {"chunk": jnp.zeros((replan_every, policy_lib.ACTION_DIM)),
                "step": jnp.asarray(replan_every, jnp.int32)}

    def apply(params, context, carry, state, key):
        adapters, gates = resolve(params, context)

        def plan(_):
            # Only the `replan_every` steps that will be executed are decoded (the action head
            # of the other queries would be discarded).
            logits, _ = policy_lib.apply(params["base"], adapters, gates, state.obs,
                                         context["instruction"], config=config,
                                         steps=replan_every)
            return policy_lib.decode_logits(logits, config.decode)

        replan = carry["step"] >= replan_every
        # A select, not `lax.cond`: under the rollout's vmap a cond is a select anyway (both
        # branches run; chunked execution is a behavioural choice, not a saving), and with
        # `lax.cond` here the policy inside the vmapped `while_loop` of `tasks.runner.rollout`
        # (its fused engine, then the only one) computed other actions than the same policy
        # applied to the same observations outside it whenever adapters were given (measured
        # with jax 0.10 on CPU: first-step yaw −0.10 instead of −0.92; LoRA oracles at 0–3%
        # success while teacher-forced errors were small). `tests/test_stream.py` checks
        # rollout actions against direct application.
        chunk = jnp.where(replan, plan(None), carry["chunk"])
        step = jnp.where(replan, 0, carry["step"])
        return chunk[step], {"chunk": chunk, "step": step + 1}

    return runner.Policy(init, apply, f"agent/{config!r}/{replan_every}", obs_only=True,
                         scene_slots=True)


@functools.cache
def _ensemble_agent(config: policy_lib.PolicyConfig, decay: float) -> runner.Policy:
    """`make_agent(config, 1, ensemble=decay)`: see there."""
    z = config.chunk
    age = jnp.arange(z)

    def init(params, context, state):
        # buf[j]: the chunk predicted j steps ago (its row j is its prediction for now).
        return {"buf": jnp.zeros((z, z, policy_lib.ACTION_DIM)),
                "count": jnp.asarray(0, jnp.int32)}

    def apply(params, context, carry, state, key):
        adapters, gates = resolve(params, context)
        logits, _ = policy_lib.apply(params["base"], adapters, gates, state.obs,
                                     context["instruction"], config=config)
        chunk = policy_lib.decode_logits(logits, config.decode)
        buf = jnp.concatenate([chunk[None], carry["buf"][:-1]], axis=0)
        count = jnp.minimum(carry["count"] + 1, z)  # chunks predicted so far, this one too
        w = jnp.where(age < count, jnp.exp(decay * age), 0.0)
        action = jnp.einsum("j,ja->a", w, buf[age, age]) / jnp.sum(w)
        return action, {"buf": buf, "count": count}

    return runner.Policy(init, apply, f"agent/{config!r}/ensemble{decay!r}", obs_only=True,
                         scene_slots=True)


def instruction_context(encoder: text_lib.TextEncoder, embodiment: str):
    """`context` builder for `tasks.rollout`: `{"instruction": [N, text_dim]}` of the sampled
    episodes' phrasings in the SPEC §1 template."""

    def build(episodes: runner.Episodes) -> dict:
        texts = [text_lib.prompt(embodiment, i) for i in episodes.instruction]
        return {"instruction": jnp.asarray(encoder.encode(texts))}

    return build


def evaluate(env, params: dict, encoder: text_lib.TextEncoder, key: jax.Array,
             num_episodes: int, *, config: policy_lib.PolicyConfig, replan_every: int = 1,
             split: str = "test", extra_context: dict | None = None,
             max_steps: int | None = None) -> runner.RolloutResult:
    """Closed-loop success of the agent on `env` over `num_episodes` vmapped episodes.

    Episodes and phrasings come from `tasks.sample_episodes(env, key, num_episodes, split)`
    (default: held-out test phrasings). `extra_context` adds per-episode fields `[N, ...]`
    (e.g. mixture weights) to the instruction embeddings.
    """
    build = instruction_context(encoder, env.embodiment.name)

    def context(episodes):
        ctx = build(episodes)
        if extra_context:
            ctx.update({k: jnp.asarray(v) for k, v in extra_context.items()})
        return ctx

    return runner.rollout(make_agent(config, replan_every), env, key, num_episodes,
                          max_steps or env.max_episode_steps, params=params, context=context,
                          split=split)

