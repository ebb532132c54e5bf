"""EWC-LoRA (SPEC §8): Seq-FT's one adapter, held near its past values by online EWC.

Elastic Weight Consolidation on the LoRA adapter, as the paper's baseline, in its online form
(Schwarz et al. 2018): after skill t the diagonal Fisher of the NLL at the adapter θ*_t just
learned is added to a running one,

    F_t = γ F_{t−1} + E_{x ∈ skill t}[ (∂ NLL(x) / ∂θ)² ],   γ = 0.9 (SPEC §8),

the expectation the mean over the skill's behaviour-cloning samples of the squared per-sample
gradient (the empirical Fisher: `fisher_diagonal`), and skill t + 1 trains with

    L = NLL (Eq. 4) + (λ/2) Σ F_t (θ − θ*_t)²

over every adapter entry (A and B of every adapted map). Skill 1 has no penalty: its stage is
Seq-FT's. θ*_t is the stage's result (the weight EMA when `TrainConfig.ema` is set, like every
method's); the Fisher is taken there. Everything else — the knowledge base of snapshots, the
agent acting with the newest adapter for every instruction — is `SeqFT`'s; each snapshot
also keeps the running Fisher after it (`knowledge.SkillEntry.state`), so `--resume` continues
with the same penalty.

SPEC §8 leaves λ open. `EWCConfig.lam`'s default is the project's choice, measured on this
benchmark (`reports/ewc_lambda.md`); `--ewc.lam` sets it.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc_jax import policy as policy_lib
from sc_jax import training
from sc_jax.methods import base
from sc_jax.methods.seqft import SeqFT
from sc_jax.text import TextEncoder

FISHER_BLOCK = 64  # samples per vmapped block of per-sample gradients


@dataclass(frozen=True)
class EWCConfig:
    """EWC-LoRA's two constants: the penalty weight λ and the Fisher decay γ (SPEC §8).

    λ = 1 (SPEC leaves it open) is the Laplace scale: with the NLL a per-sample mean and the
    skills' data sizes alike, (1/2) Σ F (θ − θ*)² is the quadratic estimate of how much the
    earlier skills' mean NLL rises. Measured on the `demo` stream, seed 0, λ = 1 / 10 / 100 /
    1000 (`reports/ewc_lambda.md`): mean ASR S1–S16 0.5 / 0.4 / 0.0 / 0.0%, none keeps an
    earlier skill; the larger λ only stop the new ones being learned (mean SR_gt 26.3 / 15.1 /
    7.3 / 5.4%; Seq-FT 30.0%). The estimate is far off here: after S2 at λ = 1 it predicts
    S1's NLL to rise by 0.03 nats, and it rose by 4.9.
    """

    lam: float = 1.0
    gamma: float = 0.9

    def __post_init__(self):
        if not (np.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f"EWCConfig.lam must be a finite λ ≥ 0, got {self.lam}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"EWCConfig.gamma must lie in [0, 1], got {self.gamma}")


def ewc_penalty(adapters: Any, anchor: Any, fisher: Any) -> jax.Array:
    """`Σ F (θ − θ*)²` over every leaf of the adapter pytree (without the λ/2)."""
    terms = jax.tree.map(lambda p, a, f: jnp.sum(f * jnp.square(p - a)), adapters, anchor, fisher)
    return sum(jax.tree.leaves(terms), jnp.zeros(()))


def ewc_loss(config: policy_lib.PolicyConfig, lam: float, *,
             trace_weight: float = 0.0) -> training.LossFn:
    """`training.bc_loss` plus `(λ/2) · ewc_penalty`: `frozen` is `{"base": params, "anchor":
    adapters θ*, "fisher": F}` (F shaped like the adapters); the metrics add `"ewc"` (the
    penalty's sum, without λ/2)."""
    nll = training.bc_loss(config, trace_weight=trace_weight)

    def loss_fn(trainable, frozen, batch: training.Batch, key):
        loss, metrics = nll(trainable, frozen["base"], batch, key)
        metrics["ewc"] = ewc_penalty(trainable, frozen["anchor"], frozen["fisher"])
        return loss + 0.5 * lam * metrics["ewc"], metrics

    return loss_fn


def fisher_diagonal(loss_fn: training.LossFn, block: int = FISHER_BLOCK):
    """A jitted `fisher(trainable, frozen, data, key) -> F`: the mean over the real samples of
    `data` of the squared gradient of `loss_fn` on each sample alone (`F` shaped like
    `trainable`).

    Each sample's loss is `loss_fn` on a one-row batch, so with `training.bc_loss` it is that
    sample's NLL (Eq. 4: the mean over its valid action tokens). Rows run in fixed blocks of
    `block` per-sample gradients (vmapped); the padding past `data.count` adds nothing.
    """

    def fisher(trainable, frozen, data: training.Samples, key):
        def sample_loss(params, one: training.Batch):
            return loss_fn(params, frozen, jax.tree.map(lambda x: x[None], one), key)[0]

        per_sample = jax.vmap(jax.grad(sample_loss), in_axes=(None, 0))
        steps = -(-data.capacity // block)
        rows = jnp.arange(steps * block).reshape(steps, block)

        def add_block(total, r):
            batch = training.gather(data, jnp.minimum(r, data.capacity - 1))
            w = batch.weight * (r < data.count)
            grads = per_sample(trainable, batch)
            return jax.tree.map(lambda t, g: t + jnp.tensordot(w, jnp.square(g), axes=1),
                                total, grads)

        def body(total, r):  # blocks wholly past the real samples are skipped
            return jax.lax.cond(r[0] < data.count, add_block, lambda t, _: t, total, r), None

        total, _ = jax.lax.scan(body, jax.tree.map(jnp.zeros_like, trainable), rows)
        n = jnp.maximum(data.count.astype(jnp.float32), 1.0)
        return jax.tree.map(lambda t: t / n, total)

    return jax.jit(fisher)


class EWC(SeqFT):
    name = "ewc"
    label = "ewc"

    def __init__(self, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, progress: bool = True,
                 ewc: EWCConfig | None = None):
        self.ewc_cfg = EWCConfig() if ewc is None else ewc
        super().__init__(pc, base_params, train, encoder, progress=progress)

    def describe(self) -> dict:
        return {**super().describe(), "lambda": self.ewc_cfg.lam, "gamma": self.ewc_cfg.gamma}

    @property
    def fisher(self) -> Any:
        """The running Fisher F_t after the last learned skill (None before the first)."""
        return self.kb.entries[-1].state if len(self.kb) else None

    def epoch_and_frozen(self) -> tuple[Any, Any]:
        """Skill 1: Seq-FT's; then the penalised epoch, anchored at the adapter as it is (the
        snapshot after the last skill; the new stage trains a copy of it)."""
        if self.adapters is None:
            return super().epoch_and_frozen()
        return (_ewc_epoch_fn(self.pc, self.train_cfg, self.ewc_cfg.lam),
                {"base": self.base, "anchor": self.adapters, "fisher": self.fisher})

    def learn(self, stage: int, data: base.StageData, key: jax.Array) -> dict:
        """Seq-FT's stage (with the penalty after the first), then F ← γF + the new skill's
        Fisher at the adapter just learned, kept with its snapshot."""
        previous = self.fisher
        meta = super().learn(stage, data, key)
        entry = self.kb.entries[-1]
        t0 = time.perf_counter()
        new = _fisher_fn(self.pc)(entry.adapters, self.base, data.samples, key)
        if previous is not None:
            new = jax.tree.map(lambda f, p: f + self.ewc_cfg.gamma * p, new, previous)
        entry.state = base.host_copy(new)
        leaves = [np.asarray(x) for x in jax.tree.leaves(entry.state)]
        if not all(np.isfinite(x).all() for x in leaves):
            raise FloatingPointError(f"{data.skill_id}: the EWC Fisher is not finite")
        meta["fisher"] = {"sum": float(sum(x.sum() for x in leaves)),
                          "max": float(max(x.max() for x in leaves)),
                          "seconds": time.perf_counter() - t0}
        return meta

    def state_template(self) -> Any:
        """The running Fisher: shaped like the adapters."""
        return policy_lib.init_adapters(jax.random.key(0), self.pc)


@functools.lru_cache(maxsize=8)
def _ewc_epoch_fn(pc: policy_lib.PolicyConfig, train: training.TrainConfig, lam: float):
    return training.stage_epoch(ewc_loss(pc, lam, trace_weight=train.trace_weight), train)


@functools.lru_cache(maxsize=8)
def _fisher_fn(pc: policy_lib.PolicyConfig):
    return fisher_diagonal(training.bc_loss(pc))
