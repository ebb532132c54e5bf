"""LwF-LoRA (SPEC §8): Seq-FT's one adapter, distilled from its own copy after the last skill.

Learning without Forgetting on the LoRA adapter, as the paper's baseline: for skill t > 1 the
teacher is a frozen copy of the adapter as it was after skill t − 1, and the loss is

    L = NLL (Eq. 4) + w · KL(softmax(teacher / T) ‖ softmax(student / T)),

the KL taken per action token over its bins, on the action-token logits of the current skill's
batches, T = 2, w = 1 (SPEC §8). Skill 1 has no teacher: its stage is Seq-FT's. The KL is the
masked mean over the valid action tokens, as `policy.action_nll` averages the NLL, and is not
multiplied by T² (Hinton et al.'s gradient scaling): SPEC's weight 1 is on the KL as written.
T and w are SPEC's and not on the command line. Everything else — the knowledge base of
snapshots, the agent acting with the newest adapter for every instruction — is `SeqFT`'s.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from sc_jax import policy as policy_lib
from sc_jax import training
from sc_jax.methods.seqft import SeqFT

TEMPERATURE = 2.0  # T of SPEC §8
KL_WEIGHT = 1.0  # w of SPEC §8


def distillation_kl(student: jax.Array, teacher: jax.Array, valid: jax.Array,
                    temperature: float = TEMPERATURE) -> jax.Array:
    """KL(softmax(teacher / T) ‖ softmax(student / T)) of one sample's action tokens.

    Args:
      student, teacher: logits `[chunk, 5, bins]`.
      valid: `[chunk]` 1 where the step is inside the episode.

    Returns:
      scalar: `Σ_{k,j} valid_k · KL_kj / (5 · Σ_k valid_k)`, the mean over valid tokens.
    """
    log_p = jax.nn.log_softmax(teacher / temperature, axis=-1)
    log_q = jax.nn.log_softmax(student / temperature, axis=-1)
    kl = jnp.sum(jnp.exp(log_p) * (log_p - log_q), axis=-1)  # [chunk, 5]
    w = valid.astype(kl.dtype)
    return jnp.sum(kl * w[:, None]) / (kl.shape[-1] * jnp.maximum(jnp.sum(w), 1.0))


def lwf_loss(config: policy_lib.PolicyConfig, *, trace_weight: float = 0.0,
             temperature: float = TEMPERATURE, weight: float = KL_WEIGHT) -> training.LossFn:
    """`training.bc_loss` plus the distillation term: `frozen` is `{"base": params,
    "teacher": adapters}`; the metrics add `"kl"`."""

    def loss_fn(trainable, frozen, batch: training.Batch, key):
        def logits_of(adapters):
            return policy_lib.apply(frozen["base"], adapters, None, batch.obs,
                                    batch.instruction, config=config)

        student, aux = logits_of(trainable)
        teacher, _ = logits_of(frozen["teacher"])
        loss, metrics = training.bc_terms(student, aux, batch, config, trace_weight)
        kl = jax.vmap(functools.partial(distillation_kl, temperature=temperature))(
            student, jax.lax.stop_gradient(teacher), batch.valid)
        metrics["kl"] = training.weighted_mean(kl, batch.weight)
        return loss + weight * metrics["kl"], metrics

    return loss_fn


class LwF(SeqFT):
    name = "lwf"
    label = "lwf"

    def describe(self) -> dict:
        return {**super().describe(), "temperature": TEMPERATURE, "kl_weight": KL_WEIGHT}

    def epoch_and_frozen(self) -> tuple[Any, Any]:
        """Skill 1: Seq-FT's; then the distilling epoch, the teacher the adapter as it is
        (the snapshot after the last skill; the student trains a copy of it)."""
        if self.adapters is None:
            return super().epoch_and_frozen()
        return (_lwf_epoch_fn(self.pc, self.train_cfg),
                {"base": self.base, "teacher": self.adapters})


@functools.lru_cache(maxsize=8)
def _lwf_epoch_fn(pc: policy_lib.PolicyConfig, train: training.TrainConfig):
    return training.stage_epoch(lwf_loss(pc, trace_weight=train.trace_weight), train)
