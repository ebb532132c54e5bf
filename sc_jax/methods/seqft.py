"""Seq-FT (SPEC §8): one adapter fine-tuned on every skill of the stream in turn, NLL only.

The control that shows how much forgetting the benchmark causes without a continual-learning
method. Its knowledge base holds the adapter as it was after each stage (so a resumed stream
continues from the last snapshot and the history can be inspected); the agent always acts with
the newest one, for every instruction, with every layer injecting.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc_jax import knowledge, training
from sc_jax import policy as policy_lib
from sc_jax.methods import base
from sc_jax.text import TextEncoder
from tasks import runner
from tasks.core import SkillEnv


class SeqFT:
    name = "seqft"
    label = "seq-ft"  # the progress bars'

    def __init__(self, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, progress: bool = True):
        self.pc, self.train_cfg, self.encoder = pc, train, encoder
        self.progress = progress  # per-epoch progress bars while learning
        self.base = base_params
        self.kb = knowledge.KnowledgeBase(knowledge.tree_hash(base_params), self.describe())

    def describe(self) -> dict:
        return {"method": self.name, "policy": dataclasses.asdict(self.pc),
                "train": dataclasses.asdict(self.train_cfg)}

    def fresh_adapters(self, key: jax.Array) -> Any:
        """The adapter tree skill 1 starts from (and the structure snapshots load into)."""
        return policy_lib.init_adapters(key, self.pc)

    @property
    def adapters(self) -> Any:
        return self.kb.entries[-1].adapters if len(self.kb) else None

    def learn(self, stage: int, data: base.StageData, key: jax.Array) -> dict:
        if stage != len(self.kb):
            raise ValueError(f"stage {stage} but {len(self.kb)} stages done: stages go in order")
        k_init, k_train = jax.random.split(key)
        adapters = self.adapters
        if adapters is None:
            adapters = self.fresh_adapters(k_init)
        else:  # a fresh copy: training donates its state, the stored snapshot must survive
            adapters = jax.tree.map(jnp.copy, adapters)
        opt = training.make_optimizer(self.train_cfg)
        state = training.init_state(adapters, opt)
        epoch, frozen = self.epoch_and_frozen()
        state, history = training.fit(epoch, state, frozen, data.samples, k_train,
                                      self.train_cfg.epochs, progress=self.progress,
                                      desc=f"{data.skill_id} {self.label}")
        meta = {"stage": stage, "demos": data.num_demos, "samples": int(data.samples.count),
                "train": history[-1] if history else {},
                "seconds": float(sum(h["seconds"] for h in history))}
        learned = base.host_copy(training.ema_params(state, self.train_cfg.ema))
        self.kb.add(knowledge.SkillEntry(
            data.skill_id, data.name, data.embodiment, learned,
            base.constant_gates(self.pc), np.zeros((1, 1), np.float32), list(data.phrasings),
            meta))
        return meta

    def epoch_and_frozen(self) -> tuple[Any, Any]:
        """The compiled epoch of the next stage and its frozen argument (the base)."""
        return _epoch_fn(self.pc, self.train_cfg), self.base

    def agent_params(self) -> dict:
        if self.adapters is None:
            raise ValueError("no stage learned yet")
        # The one adapter as it is, every layer injecting (g = 1, as in training). Until
        # 2026-12-20 it was padded to SkillsCrafter's 16-skill stack with one-hot weights, so
        # both methods ran one compiled agent program; a rank-128 mixture costs the closed-loop
        # step ~2× the matmuls of one rank-8 adapter, more than the program's compile saved.
        return {"base": self.base, "adapters": self.adapters, "gates": None}

    def episode_context(self, env: SkillEnv, episodes: runner.Episodes,
                        upto: int | None = None) -> dict:
        instr = base.instruction_embeddings(self.encoder, env.embodiment.name,
                                            episodes.instruction)
        return {"instruction": jnp.asarray(instr)}

    def save(self, directory: str | Path) -> Path:
        return self.kb.save(directory)

    def state_template(self) -> Any:
        """The structure of each snapshot's own arrays (`SkillEntry.state`; None: none)."""
        return None

    def load(self, directory: str | Path) -> None:
        self.kb = knowledge.KnowledgeBase.load(
            directory, self.fresh_adapters(jax.random.key(0)),
            base.constant_gates(self.pc), base_hash=knowledge.tree_hash(self.base),
            state_template=self.state_template(), method=self.name)


@functools.lru_cache(maxsize=8)
def _epoch_fn(pc: policy_lib.PolicyConfig, train: training.TrainConfig):
    return training.stage_epoch(training.bc_loss(pc, trace_weight=train.trace_weight), train)
