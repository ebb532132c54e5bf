"""O-LoRA + SkSA (SPEC §8): a fresh LoRA per skill, its A kept orthogonal to the earlier A's.

O-LoRA (Wang et al. 2023) on the skill stream, as the paper's baseline: every skill gets its own
rank-r adapter (A Kaiming-initialised, B zeros: no inheritance), trained with

    L = NLL (Eq. 4) + λ1 Σ_l Σ_maps Σ_{i<t} Σ_jk |(A_i A_tᵀ)_jk|,   λ1 = 0.5,

the entrywise L1 norm of each earlier skill's A against the new one (`orthogonal.
a_overlap_penalty`), every layer injecting (no gates), earlier adapters frozen. At test the
instruction picks one adapter, SkSA's top-1 (SPEC §3's similarity over the learned skills'
subspaces, with SkillsCrafter's routing embedding): O-LoRA itself has no task-id-free
inference, and the paper pairs it with SkSA. In SkillsCrafter's terms this is the method with
`no_ina`, `no_ggm`, `top` and no SOT, its B-penalty replaced by O-LoRA's A-penalty; the routing
options of `SkillsCrafterConfig` (`embed`, `subspace_mode`, …) apply. λ1 is SPEC's 0.5 by
default (`OLoRAConfig`; `train.py --olora.lam1`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax.numpy as jnp
import numpy as np

from sc_jax import orthogonal, training
from sc_jax import policy as policy_lib
from sc_jax.methods.skillscrafter import SkillsCrafter, SkillsCrafterConfig
from sc_jax.text import TextEncoder

LAMBDA_1 = 0.5  # λ1 of SPEC §8


@dataclasses.dataclass(frozen=True)
class OLoRAConfig:
    """O-LoRA's penalty weight λ1 (SPEC §8: 0.5). At 0.5 on the `demo` stream (seed 0) the
    penalty, summed over this policy's 25 adapted maps and every earlier skill, holds the
    training NLL from S9 on 0.3–0.7 nats above SkillsCrafter's and the skills from S8 on are
    hardly learned; mean ASR S1–S16 12.2% at 0.5, 14.8% at 0.05, 19.3% at 0.005 (FR 0.0% at
    each; SkillsCrafter 32.3%; `reports/demo_e20_baselines_2026-12-25.md`). `--olora.lam1`."""

    lam1: float = LAMBDA_1

    def __post_init__(self):
        if not (np.isfinite(self.lam1) and self.lam1 >= 0):
            raise ValueError(f"OLoRAConfig.lam1 must be a finite λ1 ≥ 0, got {self.lam1}")


def olora_loss(pc: policy_lib.PolicyConfig, lam: float = LAMBDA_1,
               trace_weight: float = 0.0) -> training.LossFn:
    """NLL + λ1 · O-LoRA's penalty as a `training` loss: `trainable = {"adapters"}`,
    `frozen = {"base", "prev"}` (`prev`: the earlier skills' adapters, zero-padded: a zero A
    adds nothing); the metrics add `"olora"`."""
    every_layer = jnp.ones((pc.num_layers,))

    def loss_fn(trainable, frozen, batch, key):
        adapters = trainable["adapters"]
        logits, aux = policy_lib.apply(frozen["base"], adapters, every_layer, batch.obs,
                                       batch.instruction, config=pc)
        loss, m = training.bc_terms(logits, aux, batch, pc, trace_weight)
        m["olora"] = orthogonal.a_overlap_penalty_tree(frozen["prev"], adapters)
        return loss + lam * m["olora"], m

    return loss_fn


class OLoRA(SkillsCrafter):
    name = "olora"

    def __init__(self, cfg: SkillsCrafterConfig, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, progress: bool = True,
                 olora: OLoRAConfig | None = None):
        cfg = dataclasses.replace(cfg, no_ina=True, no_ggm=True, top=True, no_sot=True)
        self.olora = olora or OLoRAConfig()  # before describe(), which the base class calls
        super().__init__(cfg, pc, base_params, train, encoder, progress=progress)

    def describe(self) -> dict:
        return {**super().describe(), "lambda_1": self.olora.lam1}

    def epoch_fn(self):
        return _olora_epoch_fn(self.pc, self.train_cfg, self.olora.lam1)


@functools.lru_cache(maxsize=8)
def _olora_epoch_fn(pc: policy_lib.PolicyConfig, train: training.TrainConfig, lam1: float):
    return training.stage_epoch(olora_loss(pc, lam1, trace_weight=train.trace_weight), train)
