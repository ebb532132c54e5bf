"""The agent's backbone F_θ0: a small pre-LayerNorm transformer policy with LoRA and GGM hooks.

Tokens (one sample): the instruction embedding (the text encoder's output for the SPEC §1
template) projected to one token, one proprioception token, one token per object slot of the
`tasks.obs` layout (padded slots masked out of attention) and `chunk` learned action-query
tokens — `1 + 1 + S + chunk` tokens for S ≤ MAX_OBJECTS slots. No positional encoding: object
slots come in a random order per episode, so the policy is permutation-invariant over them by
construction, and the padding slots can be cut off (`tasks.obs.trim_slots`: the training sets
and the closed-loop agent keep the slots a skill's objects fill, 4 for most skills).

Output: logits `[chunk, 5, num_bins]` of the next z = `chunk` actions, every dimension
discretised into 256 bins over [-1, 1] (LLARVA/RT-2-style action tokens), decoded in parallel
from the action-query tokens; and the auxiliary future end-effector trace `[chunk, 3]` (the
analogue of LLARVA's visual trace), regressed from the same tokens. Training targets are
Gaussian soft labels over the bins (`PolicyConfig.label_sigma`, 0 = Eq. 4's one-hot) and the
executed action is the mean of each bin distribution (`PolicyConfig.decode`); see `action_nll`.

Conditioning: the instruction token is one token among the others, and every object token is
also modulated by the instruction, `embed(o)·(1 + W e)` (FiLM-style), so that a slot's own
MLP can tell whether it is the object the instruction names (measured in `PolicyNet`).

LoRA (SPEC §2): in every layer the attention maps q, k, v, o and both MLP maps are computed by
`sc_jax.lora.apply` with an adapter from the `adapters` pytree — a tuple with one dict per layer,
`{"q", "k", "v", "o", "mlp_in", "mlp_out"} -> LoRA | Mixture` — and the layer's gate. The
embeddings and heads are not adapted.

Gates (GGM, Eq. 5–6): `gates` is None (every layer injects), a fixed `[L]` array (1 inject,
0 skip; w/o-GGM uses ones), or `GateNets` (one linear map R^d → R² per layer) evaluated inside
the forward pass on em_l = the mean over valid tokens of the hidden state entering layer l.

`apply` takes one sample or a batch (a leading `[B]` axis); both compose with `jax.vmap`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from sc_jax import gates as gates_lib
from sc_jax import lora as lora_lib
from tasks import obs as obs_lib

ADAPTED = ("q", "k", "v", "o", "mlp_in", "mlp_out")
HEAD = "head"  # the action head's adapter, kept in the last layer's dict (see `init_adapters`)
ACTION_DIM = 5
GRIP = 4
TEXT_DIM = 384
DECODE_MODES = ("mean", "argmax", "local", "hybrid")
LOCAL_WINDOW = 6  # bins either side of the argmax that the "local" decoding averages over


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of the policy (hashable: a static argument of jitted functions).

    The default (d = 64, 4 layers, ~0.3 M parameters, ~6.5 MFLOP per forward pass) is sized
    for two shared CPU cores: one skill's rank-8 LoRA trains in well under a minute, and the
    policy's forward pass inside every step of the vectorised MJX rollouts stays cheaper than
    the physics (`benchmarks/train_throughput.py`; d = 128 costs ~4× in both).
    """

    d_model: int = 64
    num_layers: int = 4
    num_heads: int = 4
    mlp_dim: int = 256
    chunk: int = 4  # z: actions predicted per step (Eq. 4)
    num_bins: int = 256
    text_dim: int = TEXT_DIM
    lora_rank: int = 8  # r of one skill's adapter (SPEC §2)
    lora_alpha: float = 16.0  # s = α / r
    trace_scale: float = 0.03  # m per unit of the trace head's output (≈ one action step)
    layer_norm_eps: float = 1e-5
    label_sigma: float = 2.0  # σ (in bins) of the Gaussian soft action labels; 0: one-hot
    decode: str = "mean"  # action from the bin distribution: one of DECODE_MODES
    adapt_head: bool = True  # a LoRA on the action head too (in the last layer's adapter dict)

    def __post_init__(self):
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by {self.num_heads} heads")
        if self.decode not in DECODE_MODES:
            raise ValueError(f"PolicyConfig.decode must be one of {DECODE_MODES}, "
                             f"not {self.decode!r}")
        if self.label_sigma < 0:
            raise ValueError(f"PolicyConfig.label_sigma must be ≥ 0, got {self.label_sigma}")
        for f in ("d_model", "num_layers", "num_heads", "mlp_dim", "chunk", "num_bins"):
            if getattr(self, f) <= 0:
                raise ValueError(f"PolicyConfig.{f} must be positive, got {getattr(self, f)}")

    @property
    def lora_scale(self) -> float:
        """s = α / r with the per-skill rank r: an aggregate of T skills (rank T·r, Eq. 12)
        keeps the scale of its parts, so s cannot be read off an adapter's shape."""
        return self.lora_alpha / self.lora_rank

    @property
    def num_tokens(self) -> int:
        """Tokens of a sample with all MAX_OBJECTS slots (the most; `flops_per_sample`)."""
        return 2 + obs_lib.MAX_OBJECTS + self.chunk

    def replace(self, **kw) -> PolicyConfig:
        return dataclasses.replace(self, **kw)

    def adapted_shapes(self) -> dict[str, tuple[int, int]]:
        """`(in, out)` of every adapted map of one layer."""
        d, m = self.d_model, self.mlp_dim
        return {"q": (d, d), "k": (d, d), "v": (d, d), "o": (d, d),
                "mlp_in": (d, m), "mlp_out": (m, d)}

    @property
    def head_shape(self) -> tuple[int, int]:
        """`(in, out)` of the action head (adapted when `adapt_head`)."""
        return (self.d_model, ACTION_DIM * self.num_bins)


PRESETS = {
    "default": PolicyConfig(),
    "wide": PolicyConfig(d_model=128, mlp_dim=512),
    # For tests: a few milliseconds to compile and step.
    "tiny": PolicyConfig(d_model=32, num_layers=2, num_heads=2, mlp_dim=64, num_bins=32),
}


@struct.dataclass
class GateNets:
    """GGM gate networks H_l (Eq. 5): `w: [..., L, d_model, 2]`, `b: [..., L, 2]`.

    Index 0 of the last axis is skip, 1 is inject (`sc_jax.gates`). Leading axes (stacked
    skills) are the caller's to select before `apply`.
    """

    w: jax.Array
    b: jax.Array


Gates = None | jax.Array | GateNets


def init_gate_nets(key: jax.Array, config: PolicyConfig, inject_bias: float) -> GateNets:
    """Fresh H: `w ~ N(0, 1/d)`-scaled small weights and a bias favouring inject.

    `inject_bias` > 0 makes an untrained gate inject at evaluation (a tie would skip) and with
    probability σ(inject_bias) under Gumbel noise — the adapter starts switched on, as in LoRA.
    No default: the method's value is `SkillsCrafterConfig.inject_bias` (measured, see there).
    """
    d, n = config.d_model, config.num_layers
    w = jax.random.normal(key, (n, d, 2)) * (0.1 / math.sqrt(d))
    b = jnp.zeros((n, 2)).at[:, gates_lib.INJECT].set(inject_bias)
    return GateNets(w=w, b=b)


def init_adapters(key: jax.Array, config: PolicyConfig, rank: int | None = None
                  ) -> tuple[dict, ...]:
    """Fresh adapters (SPEC §2: Kaiming-uniform A, zero B) mirroring the layers.

    Returns a tuple of `config.num_layers` dicts `{q, k, v, o, mlp_in, mlp_out} -> LoRA` of rank
    `config.lora_rank` (the rank the scale s = α / r is computed with).
    """
    rank = config.lora_rank if rank is None else rank
    if rank != config.lora_rank:
        raise ValueError(f"rank {rank} != config.lora_rank {config.lora_rank}: the LoRA scale "
                         "is α / config.lora_rank; set it in the config instead")
    keys = jax.random.split(key, config.num_layers * len(ADAPTED) + 1)
    k_head, keys = keys[-1], keys[:-1].reshape(config.num_layers, len(ADAPTED))
    shapes = config.adapted_shapes()
    layers = [{name: lora_lib.init_lora(keys[l, i], *shapes[name], rank)
               for i, name in enumerate(ADAPTED)} for l in range(config.num_layers)]
    if config.adapt_head:
        layers[-1][HEAD] = lora_lib.init_lora(k_head, *config.head_shape, rank)
    return tuple(layers)


class AdaptedDense(nn.Module):
    """A frozen-kernel linear map with a LoRA hook: `x W0 + b0 + s·g·(x Aᵀ) Bᵀ` (Eq. 6)."""

    features: int
    scale: float

    @nn.compact
    def __call__(self, x, adapter, gate):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if adapter is None:
            return x @ kernel + bias
        return lora_lib.apply(x, kernel, adapter, self.scale, gate) + bias


class Block(nn.Module):
    """Pre-LN transformer layer over B samples of T tokens, flattened to `x: [B·T, d]`.

    Every linear map sees a 2-D `[B·T, in]` input: XLA:CPU compiles the backward pass of a
    3-D `[B, T, in] @ [in, out]` (what `vmap` of a one-sample layer gives) into transposed
    copies, measured 1.7–2.8× slower per map and ~6× slower for the whole backward pass.
    """

    config: PolicyConfig

    @nn.compact
    def __call__(self, x, valid, adapter, gate, keep: tuple[int, int] | None = None):
        """`keep = (start, n)`: only tokens `start … start + n − 1` of each sample leave the layer
        (`[B·n, d]`): every token is still attended to (keys and values), but queries, the
        output map and the MLP run on the kept tokens only. The last layer keeps the action
        queries, the only tokens the heads read: the same outputs for less work."""
        c = self.config
        b, t = valid.shape
        d, h = c.d_model, c.num_heads
        s = c.lora_scale
        get = (lambda n: None) if adapter is None else adapter.__getitem__
        g = jnp.repeat(gate, t)  # [B·T]: each sample's layer gate on each of its tokens
        y = nn.LayerNorm(epsilon=c.layer_norm_eps, name="ln_attn")(x)
        k, v = (AdaptedDense(d, s, name=n)(y, get(n), g).reshape(b, t, h, d // h)
                for n in ("k", "v"))
        tq = t
        if keep is not None:
            start, tq = keep
            x = x.reshape(b, t, d)[:, start:start + tq].reshape(b * tq, d)
            y = y.reshape(b, t, d)[:, start:start + tq].reshape(b * tq, d)
            g = jnp.repeat(gate, tq)
        q = AdaptedDense(d, s, name="q")(y, get("q"), g).reshape(b, tq, h, d // h)
        logits = jnp.einsum("bqhc,bkhc->bhqk", q, k) / math.sqrt(d // h)
        logits = jnp.where(valid[:, None, None, :] > 0, logits, jnp.finfo(logits.dtype).min)
        att = jnp.einsum("bhqk,bkhc->bqhc", jax.nn.softmax(logits, axis=-1), v)
        x = x + AdaptedDense(d, s, name="o")(att.reshape(b * tq, d), get("o"), g)
        y = nn.LayerNorm(epsilon=c.layer_norm_eps, name="ln_mlp")(x)
        y = nn.gelu(AdaptedDense(c.mlp_dim, s, name="mlp_in")(y, get("mlp_in"), g))
        return x + AdaptedDense(d, s, name="mlp_out")(y, get("mlp_out"), g)


class PolicyNet(nn.Module):
    """The backbone over a batch `[B, ...]`. Use `init_params` / `apply`, not this directly."""

    config: PolicyConfig

    @nn.compact
    def __call__(self, proprio, objects, mask, instruction, adapters, gates, gate_noise, gate_key,
                 steps=None):
        c = self.config
        steps = c.chunk if steps is None else steps
        b, n_obj = objects.shape[:2]
        queries = self.param("action_queries", nn.initializers.normal(0.02), (c.chunk, c.d_model))
        # The sentence embedding is a unit vector in R^384 whose skill- and colour-specific part
        # is a small share of it: standardise it before projecting (no learned scale/shift).
        # Measured on its own it changed nothing (S13 selection 44% with and without it).
        instruction = nn.LayerNorm(epsilon=c.layer_norm_eps, use_scale=False, use_bias=False,
                                   name="ln_instruction")(instruction)
        # Object tokens are modulated by the instruction (FiLM-style, x·(1 + W e)): each slot's
        # own MLP can then tell whether it is the named object. With the instruction as a
        # separate token only, the policy never learned to pick the named one of four dolls
        # (S13, 800 demos: the first move chose the right doll in 23% of held-out episodes,
        # chance 25%); with the modulation 95%.
        tokens = jnp.concatenate([
            nn.Dense(c.d_model, name="embed_instruction")(instruction)[:, None],
            nn.Dense(c.d_model, name="embed_proprio")(proprio)[:, None],
            nn.Dense(c.d_model, name="embed_object")(
                objects.reshape(b * n_obj, -1)).reshape(b, n_obj, c.d_model)
            * (1.0 + nn.Dense(c.d_model, name="condition_object")(instruction)[:, None]),
            jnp.broadcast_to(queries, (b, c.chunk, c.d_model)),
        ], axis=1)
        valid = jnp.concatenate([jnp.ones((b, 2)), mask, jnp.ones((b, c.chunk))], axis=1)
        valid = valid.astype(tokens.dtype)  # [B, T]
        t = valid.shape[1]
        x = tokens.reshape(b * t, c.d_model)
        gate_values, means = [], []
        keys = None if gate_key is None else jax.random.split(gate_key, c.num_layers)
        for l in range(c.num_layers):
            xs = x.reshape(b, t, c.d_model)
            # The masked token sum as a contraction: XLA:CPU (jax 0.10) ran the same sum as a
            # multiply-and-reduce over the token axis ~30× slower (2.4 vs 0.07 ms for 200 samples,
            # 14 tokens, d = 64), ~9 ms of each closed-loop step's forward pass.
            em = jnp.einsum("btd,bt->bd", xs, valid) / jnp.sum(valid, axis=1, keepdims=True)
            means.append(em)
            g = _layer_gate(gates, l, em, gate_noise, None if keys is None else keys[l])
            gate_values.append(g)
            last = l == c.num_layers - 1
            x = Block(c, name=f"layer_{l}")(x, valid, None if adapters is None else adapters[l], g,
                                            keep=(t - c.chunk, steps) if last else None)
        # x: [B·steps, d], the first `steps` action queries after the last layer
        out = nn.LayerNorm(epsilon=c.layer_norm_eps, name="ln_out")(x)
        # The action head is adapted too (`adapt_head`), by the last layer's dict under the
        # last layer's gate. Departure from SPEC §2 (attention and MLP maps only), measured:
        # with the head frozen a rank-8 LoRA on the primitives' base could not fit S1 (training
        # loss 2.96 where fine-tuning every weight reached 2.02; oracle success 0%); a rank-8
        # LoRA on the head as well reached 2.41 after 4 epochs, fine-tuning all 2.37.
        head = None if adapters is None else adapters[-1].get(HEAD)
        g_head = jnp.repeat(gate_values[-1], steps) if head is not None else None
        logits = AdaptedDense(ACTION_DIM * c.num_bins, c.lora_scale, name="action_head")(
            out, head, g_head)
        trace = nn.Dense(3, name="trace_head")(out)
        aux = {"gates": jnp.stack(gate_values, axis=-1), "hidden_means": jnp.stack(means, axis=1),
               "trace": trace.reshape(b, steps, 3)}
        return logits.reshape(b, steps, ACTION_DIM, c.num_bins), aux


def _layer_gate(gates: Gates, l: int, em: jax.Array, noise: bool, key) -> jax.Array:
    """Gate values `[B]` of layer l from the hidden means `em: [B, d]`."""
    if gates is None:
        return jnp.ones(em.shape[:1], em.dtype)
    if isinstance(gates, GateNets):
        e = em @ gates.w[l] + gates.b[l]  # Eq. 5: e_{t,l} = H_{t,l}(em_{t,l}), [B, 2]
        return gates_lib.gumbel_gate(e, key, noise=noise)
    return jnp.broadcast_to(jnp.asarray(gates, em.dtype)[l], em.shape[:1])


def init_params(key: jax.Array, config: PolicyConfig) -> dict:
    """Base parameters θ0 (the Flax `params` collection) of a freshly initialised policy."""
    o = obs_lib.spec()
    one = lambda shape: jnp.ones((1,) + shape)  # noqa: E731
    return PolicyNet(config).init(key, one(o["proprio"]), one(o["objects"]), one(o["mask"]),
                                  one((config.text_dim,)), None, None, False, None)["params"]


def apply(
    params: dict,
    adapters: Any,
    gates: Gates,
    obs: dict[str, jax.Array],
    instruction: jax.Array,
    *,
    config: PolicyConfig,
    gate_noise: bool = False,
    gate_key: jax.Array | None = None,
    steps: int | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Forward pass of one sample, or of a batch (a leading `[B]` axis on obs and instruction).

    One sample gives `logits [chunk, 5, num_bins]`, a batch `[B, chunk, 5, num_bins]`
    (`steps` instead of `chunk` when given). A batch is computed natively (2-D matmuls, see
    `Block`): train with batches, not `vmap` of the one-sample call; the closed-loop agent
    vmaps the one-sample call (forward only).

    Args:
      params: base parameters (`init_params`).
      adapters: None (the base model), or a tuple of `num_layers` dicts
        `{q, k, v, o, mlp_in, mlp_out} -> LoRA | Mixture` (`init_adapters`).
      gates: None (g = 1), a fixed `[num_layers]` array, or `GateNets` (`w: [L, d, 2]`,
        `b: [L, 2]`) evaluated on each sample's hidden means (without adapters they change
        nothing, but `aux["gates"]` still reports them).
      obs: `proprio [(B,) PROPRIO_DIM]`, `objects [(B,) S, OBJECT_DIM]`, `mask [(B,) S]` with
        1 ≤ S ≤ MAX_OBJECTS object slots.
      instruction: `[(B,) text_dim]` embedding of the templated instruction
        (`sc_jax.text.prompt`).
      config: the architecture.
      gate_noise: Gumbel noise in the gates (training); False is the deterministic gate.
      gate_key: PRNG key of the noise (needed when `gate_noise` and `gates` is `GateNets`);
        one key serves a whole batch: noise is drawn per sample and layer.
      steps: predict only the first `steps` of the z action steps (default: all z). The
        closed-loop agent asks for the steps it executes (1 with a receding horizon): the
        other queries still take part in attention, their heads are not computed. The
        outputs of the steps kept are those of the full call up to rounding.

    Returns:
      logits and `aux`: `gates [(B,) L]` (the values used — straight-through under noise, the
      input of the sparsity loss L_s), `hidden_means [(B,) L, d]` (em_l), `trace [(B,) chunk, 3]`
      (predicted TCP displacements in units of `config.trace_scale` m).
    """
    spec = obs_lib.spec()
    single = instruction.ndim == 1
    lead = () if single else instruction.shape[:1]
    # Any number of object slots 1 … MAX_OBJECTS: the policy is invariant to the padding slots
    # (masked out of attention and of the hidden means), so callers may cut them off
    # (`obs_lib.trim_slots`): fewer tokens, the same outputs up to rounding.
    slots = obs["objects"].shape[-2] if obs["objects"].ndim >= 2 else 0
    if not 1 <= slots <= spec["objects"][0]:
        raise ValueError(f"obs['objects'] has {slots} slots; the policy reads 1 … "
                         f"{spec['objects'][0]}")
    chex.assert_shape([obs["proprio"], obs["objects"], obs["mask"], instruction],
                      [lead + spec["proprio"], lead + (slots,) + spec["objects"][1:],
                       lead + (slots,), lead + (config.text_dim,)])
    if steps is not None and not 1 <= steps <= config.chunk:
        raise ValueError(f"steps must be in 1..{config.chunk} (the chunk z), got {steps}")
    if adapters is not None and len(adapters) != config.num_layers:
        raise ValueError(f"adapters has {len(adapters)} layers, the policy {config.num_layers}")
    if isinstance(gates, GateNets):
        chex.assert_shape([gates.w, gates.b], [(config.num_layers, config.d_model, 2),
                                               (config.num_layers, 2)])
        if gate_noise and gate_key is None:
            raise ValueError("gate_noise=True with GateNets needs gate_key")
    elif gates is not None:
        chex.assert_shape(gates, (config.num_layers,))
    if single:
        obs = jax.tree.map(lambda x: x[None], obs)
        instruction = instruction[None]
    logits, aux = PolicyNet(config).apply(
        {"params": params}, obs["proprio"], obs["objects"], obs["mask"], instruction,
        adapters, gates, gate_noise, gate_key if gate_noise else None, steps)
    if single:
        logits, aux = logits[0], jax.tree.map(lambda x: x[0], aux)
    return logits, aux


# ----- action tokens (Eq. 4) -----------------------------------------------------------------
def bin_centres(num_bins: int = 256) -> jax.Array:
    """`[num_bins]` centres of equal bins over [-1, 1]: `-1 + (i + ½)·2/num_bins`."""
    return -1.0 + (jnp.arange(num_bins) + 0.5) * (2.0 / num_bins)


def discretize(actions: jax.Array, num_bins: int = 256) -> jax.Array:
    """Continuous actions in [-1, 1] `[..., 5]` -> bin indices `[...,5]` int32 (clipped)."""
    idx = jnp.floor((jnp.clip(actions, -1.0, 1.0) + 1.0) * (num_bins / 2.0))
    return jnp.clip(idx, 0, num_bins - 1).astype(jnp.int32)


def decode(tokens: jax.Array, num_bins: int = 256) -> jax.Array:
    """Bin indices `[..., 5]` -> actions: bin centres, the grip snapped to ±1 (closes if > 0)."""
    a = bin_centres(num_bins)[tokens]
    return a.at[..., GRIP].set(jnp.where(a[..., GRIP] > 0, 1.0, -1.0))


def greedy_actions(logits: jax.Array) -> jax.Array:
    """The most likely action chunk `[..., chunk, 5]` from logits `[..., chunk, 5, bins]`."""
    return decode(jnp.argmax(logits, axis=-1), logits.shape[-1])


def mean_actions(logits: jax.Array) -> jax.Array:
    """The expected action chunk `[..., chunk, 5]` under the bins' distribution (bin centres
    weighted by their softmax probabilities); the grip snapped to ±1 as in `decode`."""
    p = jax.nn.softmax(logits, axis=-1)
    a = jnp.sum(p * bin_centres(logits.shape[-1]), axis=-1)
    return a.at[..., GRIP].set(jnp.where(a[..., GRIP] > 0, 1.0, -1.0))


def local_mean_actions(logits: jax.Array, window: int = LOCAL_WINDOW) -> jax.Array:
    """The mean action chunk `[..., chunk, 5]` of the most likely mode: bin centres weighted by
    their softmax probabilities over the `window` bins either side of each distribution's
    argmax only (renormalised); the grip snapped to ±1 as in `decode`.

    Between `greedy_actions` (a bin centre: quantised) and `mean_actions` (which averages two
    modes into an action that neither demonstration took, e.g. between two look-alike objects):
    sub-bin precision within one mode. The default window, 6 bins, is 3σ of the soft labels
    (`PolicyConfig.label_sigma` = 2), the width of one demonstrated action's label."""
    nb = logits.shape[-1]
    p = jax.nn.softmax(logits, axis=-1)
    top = jnp.argmax(logits, axis=-1)[..., None]
    near = jnp.abs(jnp.arange(nb) - top) <= window
    w = jnp.where(near, p, 0.0)
    a = jnp.sum(w * bin_centres(nb), axis=-1) / jnp.sum(w, axis=-1)
    return a.at[..., GRIP].set(jnp.where(a[..., GRIP] > 0, 1.0, -1.0))


def hybrid_actions(logits: jax.Array) -> jax.Array:
    """`local_mean_actions` for the arm's dimensions, `mean_actions`' grip: whether to close
    is decided by the sign of the expectation over all bins, not by the argmax's mode (where a
    closing mass spread over several bins near +1 can lose to a sharper opening peak)."""
    return local_mean_actions(logits).at[..., GRIP].set(mean_actions(logits)[..., GRIP])


def decode_logits(logits: jax.Array, mode: str = "mean") -> jax.Array:
    """Actions from logits by `PolicyConfig.decode` (one of `DECODE_MODES`)."""
    if mode == "mean":
        return mean_actions(logits)
    if mode == "argmax":
        return greedy_actions(logits)
    if mode == "local":
        return local_mean_actions(logits)
    if mode == "hybrid":
        return hybrid_actions(logits)
    raise ValueError(f"decode must be one of {DECODE_MODES}, not {mode!r}")


def soft_labels(actions: jax.Array, num_bins: int, sigma: float) -> jax.Array:
    """Target distributions `[..., num_bins]` of continuous actions `[...]` in [-1, 1].

    `sigma = 0`: one-hot at `discretize(actions)` (Eq. 4's token). `sigma > 0`: the mass of a
    Gaussian N(a, (σ·bin width)²) falling in each bin (its CDF at the bin edges) — the
    "HL-Gauss" histogram loss (Imani & White 2018; Farebrother et al. 2024). The tails beyond
    ±1 go to the two end bins (the outer edges are ∓∞) rather than being renormalised away, so
    that a saturated action (the experts' commonest value) still decodes close to ±1.
    """
    if sigma == 0:
        return jax.nn.one_hot(discretize(actions, num_bins), num_bins)
    edges = -1.0 + jnp.arange(num_bins + 1) * (2.0 / num_bins)
    edges = edges.at[0].set(-jnp.inf).at[-1].set(jnp.inf)
    a = jnp.clip(actions, -1.0, 1.0)[..., None]
    # Φ(x) = (1 + erf(x/√2)) / 2, not `jax.scipy.stats.norm.cdf`: that one evaluates erf and
    # erfc and selects; a LoRA epoch ran 1.066× as fast with this (`benchmarks/
    # train_variants.py`, `ndtr_labels`; `reports/train_variants.json`). Here Φ's far tails
    # round to 0 or 1: the labels differ from the exact histogram by ≤ 2.4e-7 (two float32
    # ulps near 1).
    x = (edges - a) * (1.0 / (sigma * 2.0 / num_bins * math.sqrt(2.0)))
    cdf = 0.5 * (1.0 + jax.lax.erf(x))
    return jnp.maximum(cdf[..., 1:] - cdf[..., :-1], 0.0)  # rounding: no mass < 0


def action_nll(logits: jax.Array, actions: jax.Array, valid: jax.Array,
               sigma: float = 0.0) -> jax.Array:
    """Eq. 4 for one sample: mean cross-entropy of the z × 5 action tokens over valid steps.

    Departure (measured, stated): with `sigma > 0` (the default policy uses 2 bins) the target
    of each token is `soft_labels` instead of a one-hot bin — 256 unordered classes made the
    policy treat neighbouring bins as unrelated; with soft labels and mean decoding the S13
    policy closed the gripper within 2 cm of an object in 28% of held-out episodes instead of
    11%. `sigma = 0` is exactly Eq. 4's negative log-likelihood.

    Args:
      logits: `[chunk, 5, bins]`.
      actions: `[chunk, 5]` continuous targets a_t … a_{t+z−1}.
      valid: `[chunk]` 1 where the step is inside the episode.
      sigma: label width in bins (0: one-hot).

    Returns:
      scalar: `Σ_{k,j} valid_k · H(q_kj, p_kj) / (5 · Σ_k valid_k)`.
    """
    q = soft_labels(actions, logits.shape[-1], sigma)
    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.sum(q * logp, axis=-1)  # [chunk, 5]
    w = valid.astype(nll.dtype)
    return jnp.sum(nll * w[:, None]) / (ACTION_DIM * jnp.maximum(jnp.sum(w), 1.0))


def batch_nll(logits: jax.Array, actions: jax.Array, valid: jax.Array,
              config: PolicyConfig) -> jax.Array:
    """`action_nll` of every sample of a batch `[B]`, with the config's label width."""
    return jax.vmap(lambda lg, a, v: action_nll(lg, a, v, config.label_sigma))(
        logits, actions, valid)


def trace_loss(trace: jax.Array, target: jax.Array, valid: jax.Array, config: PolicyConfig):
    """Auxiliary end-effector trace loss for one sample: masked mean squared error.

    `trace: [chunk, 3]` in units of `config.trace_scale`; `target: [chunk, 3]` future TCP
    displacements p_{t+k} − p_t (m), k = 1 … chunk; `valid: [chunk]`.
    """
    w = valid.astype(trace.dtype)
    err = jnp.sum(jnp.square(trace - target / config.trace_scale), axis=-1)
    return jnp.sum(err * w) / (3 * jnp.maximum(jnp.sum(w), 1.0))


def token_accuracy(logits: jax.Array, actions: jax.Array, valid: jax.Array) -> jax.Array:
    """Fraction of valid action tokens whose argmax is the target bin (one sample)."""
    hit = (jnp.argmax(logits, -1) == discretize(actions, logits.shape[-1])).astype(jnp.float32)
    w = valid.astype(jnp.float32)
    return jnp.sum(hit * w[:, None]) / (ACTION_DIM * jnp.maximum(jnp.sum(w), 1.0))


def num_params(tree: Any) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(tree))


def flops_per_sample(config: PolicyConfig, rank: int | None = None) -> int:
    """Matmul FLOPs (2 per multiply-add) of one forward pass (all z action steps); rank adds
    the LoRA maps. The last layer computes keys and values of every token, the rest for the
    action queries only (`Block(keep=...)`)."""
    c, t = config, config.num_tokens
    d = c.d_model
    o = obs_lib.spec()
    # instruction token and the object modulation (two text maps), proprio, object slots
    embed = 2 * (2 * c.text_dim * d + o["proprio"][0] * d + o["objects"][0] * o["objects"][1] * d)
    shapes = c.adapted_shapes()

    def layer(tq):  # tq of the t tokens leave the layer (the last keeps the z action queries)
        n = {"k": t, "v": t, "q": tq, "o": tq, "mlp_in": tq, "mlp_out": tq}
        f = sum(2 * n[k] * i * j for k, (i, j) in shapes.items()) + 2 * 2 * tq * t * d
        if rank:
            f += sum(2 * n[k] * rank * (i + j) for k, (i, j) in shapes.items())
        return f

    head = 2 * c.chunk * d * (ACTION_DIM * c.num_bins + 3)
    if rank and c.adapt_head:
        head += 2 * c.chunk * rank * sum(c.head_shape)
    return embed + (c.num_layers - 1) * layer(t) + layer(c.chunk) + head
