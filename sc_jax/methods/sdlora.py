"""SD-LoRA + SkSA (SPEC §8): earlier skills' directions frozen and normalised, magnitudes learned.

SD-LoRA (Wu et al., ICLR 2025), as its official code trains it, on the skill stream: at stage t
every adapted map is

    ΔW_t = Σ_{i<t} α_i B_i A_i / (‖B_i‖_F ‖A_i‖_F) + α_t B_t A_t,

with the earlier skills' A_i, B_i frozen, a fresh A_t (Kaiming) and B_t (zeros), and every α
(one scalar per skill, shared by all maps, each initialised to 0.8 at every stage) trained with
A_t and B_t on the NLL alone; every layer injects (no gates). Skill k's model is the one its
stage ended with, `Σ_{i<k} α^{(k)}_i N_i + α^{(k)}_k B_k A_k` with its own α^{(k)} (stored in
the knowledge-base entry's metadata). At test the instruction picks one skill, SkSA's top-1
(SPEC §3, with SkillsCrafter's routing embedding), and acts with that skill's model: SD-LoRA
has no task-id-free inference of its own, and the paper pairs it with SkSA.

In the agent this is one stack of the T_max skills' *normalised* directions N_i and per-map
mixture weights (`agent` context `"map_weights"`): α^{(k)}_i for i < k and α^{(k)}_k times map
m's ‖B_k‖‖A_k‖ for i = k — exactly skill k's model, since its newest term is unnormalised.
A map whose B_i A_i has norm 0 contributes nothing (its direction is taken as 0).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc_jax import knowledge, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods import base
from sc_jax.methods.skillscrafter import SkillsCrafter, SkillsCrafterConfig
from sc_jax.text import TextEncoder
from tasks import runner
from tasks.core import SkillEnv

ALPHA_INIT = 0.8  # SPEC §8 and the official code's `scaling_factor` init


def map_norms(adapters: Any) -> Any:
    """`‖B‖_F ‖A‖_F` of every adapted map of an adapter tree (leaves `[]`; with a leading skill
    axis `[T]`)."""
    def one(l: lora_lib.LoRA) -> jax.Array:
        axes_a, axes_b = tuple(range(l.A.ndim - 2, l.A.ndim)), tuple(range(l.B.ndim - 2, l.B.ndim))
        return jnp.sqrt(jnp.sum(l.A ** 2, axes_a)) * jnp.sqrt(jnp.sum(l.B ** 2, axes_b))

    return jax.tree.map(one, adapters, is_leaf=lora_lib.is_lora)


def normalised(adapters: Any) -> Any:
    """Every map's direction `B A / (‖B‖‖A‖)` as an adapter (B divided; zero where the norm is
    zero), for a tree with or without a leading skill axis."""
    def one(l: lora_lib.LoRA) -> lora_lib.LoRA:
        n = map_norms(l)
        inv = jnp.where(n > 0, 1.0 / jnp.where(n > 0, n, 1.0), 0.0)
        return lora_lib.LoRA(A=l.A, B=l.B * inv[..., None, None])

    return jax.tree.map(one, adapters, is_leaf=lora_lib.is_lora)


def stage_weights(alpha: jax.Array, t: jax.Array) -> jax.Array:
    """The mixture weights `[T]` of stage `t` (0-based): α_i for i ≤ t, 0 beyond."""
    return jnp.where(jnp.arange(alpha.shape[0]) <= t, alpha, 0.0)


def sdlora_loss(pc: policy_lib.PolicyConfig, trace_weight: float = 0.0) -> training.LossFn:
    """NLL of stage `t`'s SD-LoRA model as a `training` loss: `trainable = {"adapters",
    "alpha" [T]}`, `frozen = {"base", "prev" (the earlier skills' normalised directions,
    zero-padded to T), "t" (the stage, 0-based: an array, so one compile serves every stage)}`."""
    every_layer = jnp.ones((pc.num_layers,))

    def loss_fn(trainable, frozen, batch, key):
        t, alpha = frozen["t"], trainable["alpha"]
        stack = jax.tree.map(lambda p, c: p.at[t].set(c), frozen["prev"],
                             trainable["adapters"])
        adapters = lora_lib.mixture_tree(stack, stage_weights(alpha, t))
        logits, aux = policy_lib.apply(frozen["base"], adapters, every_layer, batch.obs,
                                       batch.instruction, config=pc)
        loss, m = training.bc_terms(logits, aux, batch, pc, trace_weight)
        m["alpha_new"] = alpha[t]
        return loss, m

    return loss_fn


class SDLoRA(SkillsCrafter):
    name = "sdlora"

    def __init__(self, cfg: SkillsCrafterConfig, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, progress: bool = True):
        cfg = dataclasses.replace(cfg, no_ina=True, no_ggm=True, top=True, no_sot=True)
        super().__init__(cfg, pc, base_params, train, encoder, progress=progress)

    def describe(self) -> dict:
        return {**super().describe(), "alpha_init": ALPHA_INIT}

    def learn(self, stage: int, data: base.StageData, key: jax.Array) -> dict:
        cfg, pc = self.cfg, self.pc
        t = len(self.kb)
        if stage != t:
            raise ValueError(f"stage {stage} but {t} skills are learned: stages go in order")
        if t >= cfg.t_max:
            raise ValueError(f"{t + 1} skills exceed T_max = {cfg.t_max}")
        k_train = jax.random.split(key, 3)[2]
        trainable, _, v = self.initialise(data, key)  # fresh A_t, B_t = 0; V_t
        trainable["alpha"] = jnp.full((cfg.t_max,), ALPHA_INIT, jnp.float32)
        frozen = {"base": self.base, "prev": self.directions(), "t": jnp.asarray(t, jnp.int32)}
        opt = training.make_optimizer(self.train_cfg)
        state = training.init_state(trainable, opt)
        state, history = training.fit(_epoch_fn(pc, self.train_cfg), state, frozen,
                                      data.samples, k_train, self.train_cfg.epochs,
                                      progress=self.progress, desc=f"{data.skill_id} sd-lora")
        learned = base.host_copy(training.ema_params(state, self.train_cfg.ema))
        alpha = np.asarray(learned["alpha"])[: t + 1]
        final = history[-1] if history else {}
        meta = {"stage": stage, "demos": data.num_demos, "samples": int(data.samples.count),
                "alpha": [float(a) for a in alpha], "train": final,
                "seconds": float(sum(h["seconds"] for h in history))}
        self.kb.add(knowledge.SkillEntry(data.skill_id, data.name, data.embodiment,
                                         learned["adapters"], base.constant_gates(pc), v,
                                         list(data.phrasings), meta))
        self._params_cache = None
        return meta

    def _stack(self) -> tuple[int, dict, Any]:
        """`(knowledge-base size, agent params, map_norms of the raw stack)`, the params'
        adapters being `directions()`: made once per knowledge-base size (the knowledge base
        only grows, and `learn` / `load` reset the cache)."""
        if self._params_cache is None or self._params_cache[0] != len(self.kb):
            raw = base.pad_stack([e.adapters for e in self.kb.entries], self.cfg.t_max,
                                 base.zero_adapters(self.pc))
            params = {"base": self.base, "adapters": normalised(raw), "gates": None}
            self._params_cache = (len(self.kb), params, map_norms(raw))
        return self._params_cache

    def directions(self) -> Any:
        """The learned skills' normalised directions, stacked and zero-padded to T_max."""
        return self._stack()[1]["adapters"]

    def alphas(self) -> np.ndarray:
        """`[T_max, T_max]`: row k the α^{(k)} of skill k's model (zeros past k and for the
        skills not learned)."""
        out = np.zeros((self.cfg.t_max, self.cfg.t_max), np.float32)
        for k, e in enumerate(self.kb.entries):
            out[k, : k + 1] = e.meta["alpha"]
        return out

    def agent_params(self) -> dict:
        return self._stack()[1]

    def model_weights(self, skills: np.ndarray) -> Any:
        """Per-map mixture weights over `directions()` of skill `skills [N]`'s model: a tree
        like the adapters with leaves `[N, T_max]` (see the module docstring)."""
        t_max = self.cfg.t_max
        norms = self._stack()[2]
        alphas = self.alphas()[skills]  # [N, T]
        own = np.arange(t_max)[None, :] == np.asarray(skills)[:, None]  # [N, T]

        def one(n: jax.Array) -> jax.Array:
            return jnp.asarray(np.where(own, alphas * np.asarray(n)[None, :], alphas))

        return jax.tree.map(one, norms)

    def episode_context(self, env: SkillEnv, episodes: runner.Episodes,
                        upto: int | None = None) -> dict:
        ctx = super().episode_context(env, episodes, upto)  # SkSA top-1: weights, skill
        # "weights" (one-hot) stay for the routing statistics; the agent acts with the
        # per-map "map_weights" of the routed skill's model.
        return {**ctx, "map_weights": self.model_weights(np.asarray(ctx["skill"]))}


@functools.lru_cache(maxsize=8)
def _epoch_fn(pc: policy_lib.PolicyConfig, train: training.TrainConfig):
    return training.stage_epoch(sdlora_loss(pc, trace_weight=train.trace_weight), train)
