"""The mixture-of-LoRA-experts baselines of SPEC §8: Dense MoLE, Sparse MoLE, MoLA, HydraLoRA.

Each is Seq-FT with another adapter: every adapted map (attention q, k, v, o, both MLP maps of
every layer, and the action head) carries a `lora.Routed` mixture of LoRA experts whose router
weighs them token by token, `ΔW x = Σ_i g_i(x) B_i A_i x`, `g = softmax(x W_r)`. Router and
experts are one adapter tree fine-tuned on every skill of the stream in turn (NLL only, no
skill id anywhere), and the agent acts with the newest for every instruction — so whatever
keeps an old skill has to come from the routing itself. The variants (`VARIANTS`):

- `dense_mole` — Dense MoLE: N = 16 experts, all weighted by the softmax;
- `sparse_mole` — Sparse MoLE: the same with top-k, N = 16, k = 2, weights renormalised;
- `mola` — MoLA: Sparse MoLE (k = 2) with more experts in deeper layers, 2 / 4 / 6 / 8 by
  depth quarter (this policy's 4 layers: 2, 4, 6, 8; the head has the last layer's);
- `hydralora` — HydraLoRA: one shared A per map, N = 16 heads B_i, the softmax router without
  bias, `ΔW x = Σ_i g_i B_i A x`.

Choices SPEC §8 leaves open, the project's own:
- Each expert is a rank-r LoRA (r = 8, SPEC §2's rank and scale s = α / r). SPEC says "the
  adapter split into N experts"; a rank-8 adapter cannot be split into 16 experts, so the
  experts are whole rank-8 LoRAs: 16 of them hold as many parameters as SkillsCrafter's
  knowledge base after the 16 skills (HydraLoRA's shared A about half as many).
- HydraLoRA's N = 16, as the MoLEs' (its paper picks N by clustering the data).
- No load-balancing loss (SPEC's losses are the NLL only).
- The router `W_r ~ N(0, 1/in)`, every B zero: the mixture starts as the base model
  (`lora.init_routed`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax

from sc_jax import knowledge, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods.seqft import SeqFT
from sc_jax.text import TextEncoder


@dataclass(frozen=True)
class MoLEConfig:
    """One mixture-of-experts adapter layout: `experts` per layer (an int: every layer), `top_k`
    (0: dense softmax), and whether the experts share one A (HydraLoRA)."""

    experts: int | tuple[int, ...] = 16
    top_k: int = 0
    shared_a: bool = False

    def per_layer(self, num_layers: int) -> tuple[int, ...]:
        e = self.experts
        per = (e,) * num_layers if isinstance(e, int) else tuple(e)
        if len(per) != num_layers:
            raise ValueError(f"experts {e}: {len(per)} layers given, the policy has {num_layers}")
        return per


def by_depth_quarter(num_layers: int, counts: tuple[int, ...] = (2, 4, 6, 8)) -> tuple[int, ...]:
    """MoLA's experts per layer: `counts[q]` for the layers of depth quarter q."""
    return tuple(counts[4 * l // num_layers] for l in range(num_layers))


def variants(num_layers: int) -> dict[str, MoLEConfig]:
    """SPEC §8's four layouts for a policy of `num_layers` layers (see the module docstring)."""
    return {
        "dense_mole": MoLEConfig(experts=16),
        "sparse_mole": MoLEConfig(experts=16, top_k=2),
        "mola": MoLEConfig(experts=by_depth_quarter(num_layers), top_k=2),
        "hydralora": MoLEConfig(experts=16, shared_a=True),
    }


VARIANTS = tuple(variants(4))


def init_routed_adapters(key: jax.Array, config: policy_lib.PolicyConfig, mole: MoLEConfig
                         ) -> tuple[dict, ...]:
    """A routed adapter tree mirroring `policy.init_adapters`' (the same maps and layers)."""
    per = mole.per_layer(config.num_layers)
    shapes = config.adapted_shapes()
    names = policy_lib.ADAPTED
    keys = jax.random.split(key, config.num_layers * len(names) + 1)
    k_head, keys = keys[-1], keys[:-1].reshape(config.num_layers, len(names))

    def one(k, shape, n):
        return lora_lib.init_routed(k, *shape, config.lora_rank, n,
                                    min(mole.top_k, n), mole.shared_a)

    layers = [{name: one(keys[l, i], shapes[name], per[l]) for i, name in enumerate(names)}
              for l in range(config.num_layers)]
    if config.adapt_head:
        layers[-1][policy_lib.HEAD] = one(k_head, config.head_shape, per[-1])
    return tuple(layers)


class MoLE(SeqFT):
    """Seq-FT over a routed mixture-of-experts adapter; `variant` one of `VARIANTS`."""

    def __init__(self, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, variant: str,
                 progress: bool = True):
        table = variants(pc.num_layers)
        if variant not in table:
            raise ValueError(f"unknown MoLE variant {variant!r}; known: {', '.join(table)}")
        self.name = self.label = variant
        self.mole = table[variant]
        super().__init__(pc, base_params, train, encoder, progress=progress)

    def describe(self) -> dict:
        return {**super().describe(), "mole": {
            "experts": list(self.mole.per_layer(self.pc.num_layers)),
            "top_k": self.mole.top_k, "shared_a": self.mole.shared_a}}

    def fresh_adapters(self, key: jax.Array) -> Any:
        return init_routed_adapters(key, self.pc, self.mole)

    def load(self, directory: str | Path) -> None:
        """`SeqFT.load` (which refuses another method's knowledge base), refusing also one of
        this name but another layout: the arrays show the experts' shapes, not `top_k`."""
        super().load(directory)
        stored, want = self.kb.config.get("method"), self.name
        layout, want_layout = self.kb.config.get("mole"), self.describe()["mole"]
        if layout != want_layout:
            raise knowledge.KnowledgeError(
                f"{directory}: a knowledge base of {stored!r} {layout}, not of {want!r} "
                f"{want_layout}")
