"""What every continual-learning method shares: the stage data, the interface, the evaluation.

A method learns the stream one skill at a time and, at any point, can act on any skill from the
instruction alone. Its interface (`ContinualMethod`) is four calls:

- `learn(stage, data, key) -> metrics` — learn skill `stage` of the stream from `data`;
- `agent_params() -> params` — the closed-loop agent's shared parameters (`sc_jax.agent`):
  the frozen base, a stack of `T_max` adapters (unused slots zero) and a stack of gate
  networks;
- `episode_context(env, episodes, upto) -> context` — per-episode conditioning: the
  instruction embedding, the mixture weights `[T_max]` over the adapter stack and the skill
  whose gates to use. `upto` restricts routing to the first `upto` learned skills (SR_gt);
- `save(dir)` / `load(dir)` — everything needed to resume after the last finished stage.

Every method fills the same fixed-shape `params`/`context`, so one compiled rollout per skill
serves SkillsCrafter, its ablations, Seq-FT, the base model and the oracle alike.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from sc_jax import agent as agent_lib
from sc_jax import policy as policy_lib
from sc_jax import training
from sc_jax.text import TextEncoder, prompt
from tasks import runner
from tasks.core import SkillEnv


@dataclass
class StageData:
    """One skill of the stream, ready to learn from.

    samples: the behaviour-cloning sample set on device (`training.Samples`).
    phrasings: the skill's distinct training phrasings (bare), for its semantic subspace.
    initial_obs: first observation of every demonstration episode (`[E, ...]` dict), for the
      VM ablation.
    """

    skill_id: str
    name: str
    embodiment: str
    samples: training.Samples
    phrasings: list[str]
    initial_obs: dict[str, np.ndarray]
    num_demos: int


def stream_shapes(demos: Iterable[Any]) -> dict[str, int]:
    """One sample-set shape for every skill of a stream: `stage_data`'s `capacity` and
    `table_rows` (the largest `training.bucket` of the skills' sample and instruction counts).

    With one shape, each stage reuses the first stage's compiled epoch. With a shape per skill,
    the demo stream compiled it five times (sample buckets 2048–8192, instruction tables of 16
    and 32 rows): ~12 s each for SkillsCrafter, ~6 s for Seq-FT. Training is unchanged by the
    padding: the epoch's shuffle draws each row's key from its index (JAX's partitionable
    threefry), so the real samples come in the same order, and the steps past them are
    skipped (`tests/test_training.py`). The object slots stay each skill's own
    (`training.to_device`: 4 for a skill of ≤ 4 objects, else 8), so the 16 skills' stream
    compiles its epoch twice: fewer tokens for 12 of them are worth a second compile.
    """
    demos = list(demos)
    if not demos:
        raise ValueError("stream_shapes needs at least one skill's demonstrations")
    return {"capacity": max(training.bucket(d.num_steps) for d in demos),
            "table_rows": max(training.bucket(len(set(training.instruction_texts(d))), 16)
                              for d in demos)}


def stage_data(env: SkillEnv, demos, encoder: TextEncoder, config: policy_lib.PolicyConfig,
               capacity: int | None = None, table_rows: int | None = None) -> StageData:
    """`StageData` of a skill from its demonstrations (`tasks.dataset.Demos`); `capacity` and
    `table_rows` pad its sample set (default: its own buckets; a stream: `stream_shapes`)."""
    host = training.host_samples([demos], encoder, config.chunk)
    starts = demos.episode_start
    initial = {k: v[starts] for k, v in demos.obs().items()}
    return StageData(
        skill_id=env.skill_id, name=env.name, embodiment=env.embodiment.name,
        samples=training.to_device(host, capacity, table_rows),
        phrasings=[p for v in env.variations for p in v.train],
        initial_obs=initial, num_demos=demos.num_episodes)


class ContinualMethod(Protocol):
    name: str

    def learn(self, stage: int, data: StageData, key: jax.Array) -> dict: ...

    def agent_params(self) -> dict: ...

    def episode_context(self, env: SkillEnv, episodes: runner.Episodes,
                        upto: int | None = None) -> dict: ...


def constant_gates(config: policy_lib.PolicyConfig, value: float = 1.0) -> policy_lib.GateNets:
    """Gate networks that always output `value` (1 inject / 0 skip) whatever the input."""
    inject = 1.0 if value > 0.5 else -1.0
    return policy_lib.GateNets(w=jnp.zeros((config.num_layers, config.d_model, 2)),
                               b=jnp.zeros((config.num_layers, 2)).at[:, 1].set(inject))


def pad_stack(trees: list[Any], t_max: int, template: Any) -> Any:
    """Stack `trees` on a leading axis, padded with zeros (shaped like `template`) to `t_max`."""
    if len(trees) > t_max:
        raise ValueError(f"{len(trees)} skills exceed T_max = {t_max}")
    zeros = jax.tree.map(jnp.zeros_like, template)
    full = list(trees) + [zeros] * (t_max - len(trees))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *full)


def instruction_embeddings(encoder: TextEncoder, embodiment: str, texts: list[str]) -> np.ndarray:
    """Policy conditioning: embeddings of the SPEC §1 templated instructions `[N, 384]`."""
    return encoder.encode([prompt(embodiment, t) for t in texts])


def evaluate(env: SkillEnv, method: ContinualMethod, key: jax.Array, num_episodes: int, *,
             config: policy_lib.PolicyConfig, replan_every: int = 1, split: str = "test",
             upto: int | None = None) -> tuple[runner.RolloutResult, dict]:
    """Task-id-free closed-loop success of `method` on `env`; also returns the context used."""
    episodes = runner.sample_episodes(env, key, num_episodes, split)
    ctx = method.episode_context(env, episodes, upto)
    res = runner.rollout(agent_lib.make_agent(config, replan_every), env, key, num_episodes,
                         env.max_episode_steps, params=method.agent_params(), context=ctx,
                         episodes=episodes)
    return res, jax.device_get(ctx)


def zero_adapters(config: policy_lib.PolicyConfig) -> Any:
    """An adapter tree of zeros (A and B): a no-op adapter, the padding of the stacks."""
    tree = policy_lib.init_adapters(jax.random.key(0), config)
    return jax.tree.map(jnp.zeros_like, tree)


def host_copy(tree: Any) -> Any:
    """A copy of a pytree as host-backed arrays: safe to keep after training state is donated."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)
