"""BranchLoRA (SPEC §8): one shared A, branch B's with top-k routing, a router per skill.

SPEC §8 fixes its shape and says no official code exists, so this reading is the project's
own. Every adapted map carries a `lora.Routed` adapter: one A `[r, in]` shared by N = 16
branches `B_i: [out, r]`, weighted token by token by the top-2 of a bias-free softmax router,
renormalised. Each skill has its own router `W_r^t: [in, N]` (stacked over T_max = 16 skills:
`router: [T_max, in, N]`). Stage t (0-based):

- trains a fresh router t, every branch not frozen, and — at stage 0 only — the shared A
  (frozen from then on: a shared A trained further would move every earlier skill's model);
  the earlier routers are frozen (stage t's loss does not read them);
- the frozen branches take no gradient (`stop_gradient` by a per-map mask `[N]`; a fresh Adam
  per stage, so their updates are exactly zero);
- afterwards freezes, per map, the branch that skill t relies on most — the one its stage
  changed most, ‖ΔB_i‖_F (with top-k routing a branch no token picked is not changed at all).
  One per skill and map, so the 16th skill still finds a free branch in every map; its second
  routed branch may be changed by later skills, which is where BranchLoRA can forget.

At test a task selector picks the router: the skill whose prototype — the mean of its training
phrasings' policy embeddings (the SPEC §1 template, `base.instruction_embeddings`),
normalised — is nearest (cosine) to the episode's instruction embedding; the agent then acts
with that skill's router over the current branches (`agent.resolve` selects it per episode).
The knowledge base keeps the mixture after every stage (Seq-FT's snapshots) and the frozen
masks beside it (`SkillEntry.state`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc_jax import knowledge, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods import base
from sc_jax.methods.seqft import SeqFT
from sc_jax.text import TextEncoder
from tasks import runner
from tasks.core import SkillEnv

BRANCHES = 16  # N
TOP_K = 2
T_MAX = 16  # routers kept (the stream's length)


def _is_routed(x: Any) -> bool:
    return isinstance(x, lora_lib.Routed)


def init_branch_adapters(key: jax.Array, config: policy_lib.PolicyConfig,
                         branches: int = BRANCHES, top_k: int = TOP_K, t_max: int = T_MAX
                         ) -> tuple[dict, ...]:
    """A fresh BranchLoRA tree: per map a shared A, zero branches and `t_max` routers."""
    from sc_jax.methods import mole

    layout = mole.MoLEConfig(experts=branches, top_k=top_k, shared_a=True)
    tree = mole.init_routed_adapters(key, config, layout)
    keys = iter(jax.random.split(jax.random.fold_in(key, 1), 1024))

    def stacked(r: lora_lib.Routed) -> lora_lib.Routed:
        d_in = r.router.shape[0]
        routers = jax.random.normal(next(keys), (t_max, d_in, branches)) / np.sqrt(d_in)
        return r.replace(router=routers)

    return jax.tree.map(stacked, tree, is_leaf=_is_routed)


def fresh_router(key: jax.Array, tree: Any) -> Any:
    """Router slots' shape `[in, N]` of every map, freshly drawn (LeCun normal)."""
    leaves, treedef = jax.tree.flatten(tree, is_leaf=_is_routed)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(treedef, [
        jax.random.normal(k, l.router.shape[1:]) / np.sqrt(l.router.shape[1])
        for k, l in zip(keys, leaves, strict=True)])


def branch_loss(config: policy_lib.PolicyConfig, top_k: int = TOP_K,
                trace_weight: float = 0.0) -> training.LossFn:
    """The stage NLL: `trainable = {"B", "router", "A"?}` trees of the maps' arrays,
    `frozen = {"base", "mask", "A"?}` (`mask`: 1 for a frozen branch, per map `[N]`)."""
    bc = training.bc_loss(config, trace_weight=trace_weight)

    def loss_fn(trainable, frozen, batch, key):
        a_tree = trainable["A"] if "A" in trainable else frozen["A"]

        def build(a, b, r, m):
            m = m[:, None, None].astype(b.dtype)
            return lora_lib.Routed(a, m * jax.lax.stop_gradient(b) + (1 - m) * b, r, top_k)

        adapters = jax.tree.map(build, a_tree, trainable["B"], trainable["router"],
                                frozen["mask"])
        return bc(adapters, frozen["base"], batch, key)

    return loss_fn


class BranchLoRA(SeqFT):
    name = "branchlora"
    label = "branchlora"

    def __init__(self, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, progress: bool = True):
        super().__init__(pc, base_params, train, encoder, progress=progress)
        self._prototypes: tuple[int, np.ndarray] | None = None

    def describe(self) -> dict:
        return {**super().describe(),
                "branchlora": {"branches": BRANCHES, "top_k": TOP_K, "t_max": T_MAX}}

    def fresh_adapters(self, key: jax.Array) -> Any:
        return init_branch_adapters(key, self.pc)

    def state_template(self) -> Any:
        """The frozen-branch masks after each stage: per map `[N]`."""
        return jax.tree.map(lambda l: jnp.zeros((BRANCHES,)), self.fresh_adapters(
            jax.random.key(0)), is_leaf=_is_routed)

    @property
    def masks(self) -> Any:
        return self.kb.entries[-1].state if len(self.kb) else self.state_template()

    def learn(self, stage: int, data: base.StageData, key: jax.Array) -> dict:
        if stage != len(self.kb):
            raise ValueError(f"stage {stage} but {len(self.kb)} stages done: stages go in order")
        if stage >= T_MAX:
            raise ValueError(f"BranchLoRA keeps {T_MAX} routers; stage {stage + 1} has none")
        k_init, k_router, k_train = jax.random.split(key, 3)
        tree = self.adapters
        tree = self.fresh_adapters(k_init) if tree is None else jax.tree.map(jnp.copy, tree)
        masks = self.masks

        def part(field):
            return jax.tree.map(lambda l: getattr(l, field), tree, is_leaf=_is_routed)

        trainable = {"B": part("B"), "router": fresh_router(k_router, tree)}
        frozen = {"base": self.base, "mask": masks}
        if stage == 0:
            trainable["A"] = part("A")
        else:
            frozen["A"] = part("A")
        before = jax.tree.map(np.asarray, trainable["B"])
        opt = training.make_optimizer(self.train_cfg)
        state = training.init_state(trainable, opt)
        state, history = training.fit(_epoch_fn(self.pc, self.train_cfg), state, frozen,
                                      data.samples, k_train, self.train_cfg.epochs,
                                      progress=self.progress, desc=f"{data.skill_id} {self.label}")
        learned = base.host_copy(training.ema_params(state, self.train_cfg.ema))
        a_tree = learned["A"] if stage == 0 else frozen["A"]

        def merge(l, a, b, r, m):
            # The frozen branches as they were, bit for bit: the weight EMA (the `demo`
            # preset's) of a constant equals it only up to rounding.
            b = jnp.where(jnp.asarray(m)[:, None, None] > 0, l.B, b)
            return l.replace(A=a, B=b, router=l.router.at[stage].set(r))

        new_tree = base.host_copy(jax.tree.map(merge, tree, a_tree, learned["B"],
                                               learned["router"], masks, is_leaf=_is_routed))
        change = jax.tree.map(lambda b0, b1: np.linalg.norm(
            (np.asarray(b1) - b0).reshape(b0.shape[0], -1), axis=1), before, learned["B"])

        def freeze(m, c):
            m = np.asarray(m).copy()
            c = np.where(m > 0, -1.0, c)  # the most-changed branch still free
            if c.max() > 0:
                m[int(np.argmax(c))] = 1.0
            return jnp.asarray(m)

        new_masks = jax.tree.map(freeze, masks, change)
        frozen_counts = [int(np.asarray(m).sum()) for m in jax.tree.leaves(new_masks)]
        meta = {"stage": stage, "demos": data.num_demos, "samples": int(data.samples.count),
                "train": history[-1] if history else {},
                "seconds": float(sum(h["seconds"] for h in history)),
                "frozen_branches": {"min": min(frozen_counts), "max": max(frozen_counts)}}
        self.kb.add(knowledge.SkillEntry(
            data.skill_id, data.name, data.embodiment, new_tree, base.constant_gates(self.pc),
            np.zeros((1, 1), np.float32), list(data.phrasings), meta, state=new_masks))
        self._prototypes = None
        return meta

    # ----- the task selector --------------------------------------------------------------
    def prototypes(self) -> np.ndarray:
        """`[T, 384]` unit mean embedding of each learned skill's training phrasings."""
        if self._prototypes is None or self._prototypes[0] != len(self.kb):
            rows = []
            for e in self.kb.entries:
                x = np.asarray(base.instruction_embeddings(self.encoder, e.embodiment,
                                                           e.instructions), np.float64)
                x /= np.linalg.norm(x, axis=1, keepdims=True)
                m = x.mean(0)
                rows.append(m / np.linalg.norm(m))
            self._prototypes = (len(self.kb), np.stack(rows).astype(np.float32))
        return self._prototypes[1]

    def select(self, embeddings: np.ndarray, upto: int | None = None) -> np.ndarray:
        """The router (skill index) of each row of `embeddings`, among skills `< upto`."""
        p = self.prototypes()[: upto or len(self.kb)]
        q = np.asarray(embeddings, np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        return np.argmax(q @ p.T.astype(np.float64), axis=1).astype(np.int32)

    def episode_context(self, env: SkillEnv, episodes: runner.Episodes,
                        upto: int | None = None) -> dict:
        if len(self.kb) == 0:
            raise ValueError("no skill learned yet: no router to select")
        instr = base.instruction_embeddings(self.encoder, env.embodiment.name,
                                            episodes.instruction)
        skill = self.select(np.asarray(instr), upto)
        # The selection as one-hot weights too, for the record only (the agent reads "skill"):
        # the evaluation's routing accuracy and heatmap then measure the task selector.
        weights = np.eye(T_MAX, dtype=np.float32)[skill]
        return {"instruction": jnp.asarray(instr), "skill": jnp.asarray(skill),
                "routing_weights": jnp.asarray(weights)}


@functools.lru_cache(maxsize=8)
def _epoch_fn(pc: policy_lib.PolicyConfig, train: training.TrainConfig):
    return training.stage_epoch(branch_loss(pc, TOP_K, train.trace_weight), train)
