"""Low-rank adapters (LoRA) as plain pytrees: init, apply, inheritance (Eq. 1), aggregation (Eq. 12)

Conventions (SPEC §2): an adapted linear map has a frozen Flax kernel `W0: [in, out]` and an
adapter `ΔW = B A` with `A: [r, in]`, `B: [out, r]`; its output is
`x @ W0 + s * g * (x @ A.T) @ B.T`, with scale `s = α / r` and a layer gate `g` (GGM, Eq. 6).
"""

from __future__ import annotations

import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class LoRA:
    """One adapter. `A: [..., r, in]`, `B: [..., out, r]` (leading axes: stacked skills)."""

    A: jax.Array
    B: jax.Array

    @property
    def rank(self) -> int:
        return self.A.shape[-2]


@struct.dataclass
class Mixture:
    """The aggregated adapter of Eq. 12, `Σ_t ω_t B_t A_t`, kept as its parts.

    `stacked`: adapters of T skills (`A: [T, r, in]`, `B: [T, out, r]`); `weights: [T]`.
    `apply` computes it as the rank-`T·r` adapter of `aggregate` with the weights moved onto
    the rank-space activations, so that per-episode weights under `vmap` share one copy of the
    stacked adapters instead of materialising a weighted B per episode.
    """

    stacked: LoRA
    weights: jax.Array


@struct.dataclass
class Routed:
    """LoRA experts mixed token by token by a router (SPEC §8's MoLE family and HydraLoRA).

    `ΔW x = Σ_i g_i(x) B_i A_i x` with `g = softmax(x W_r)` (no bias) over the N experts, or,
    with `top_k = k > 0`, the k largest of those probabilities renormalised to sum 1 (the
    others 0; Sparse MoLE, MoLA). `A: [N, r, in]` gives each expert its own A; `A: [r, in]` is
    one A shared by all (HydraLoRA: `Σ_i g_i B_i A x`). `B: [N, out, r]`, `router: [in, N]`.
    The experts are computed densely and the top-k only zeroes weights: at this policy's size
    the gathers of a sparse dispatch would cost more than the matmuls they save.
    """

    A: jax.Array
    B: jax.Array
    router: jax.Array
    top_k: int = struct.field(pytree_node=False, default=0)

    @property
    def experts(self) -> int:
        return self.B.shape[-3]

    @property
    def shared_a(self) -> bool:
        return self.A.ndim == 2


def is_lora(x: Any) -> bool:
    """`is_leaf` predicate for tree maps that should stop at adapters."""
    return isinstance(x, LoRA | Mixture | Routed)


def init_routed(key: jax.Array, in_dim: int, out_dim: int, rank: int, experts: int,
                top_k: int = 0, shared_a: bool = False, dtype: Any = jnp.float32) -> Routed:
    """Fresh routed adapter: every A Kaiming-uniform as `init_lora`'s, every B zero (so it
    starts as the base model), the router `W_r ~ N(0, 1/in)` (LeCun normal: on the
    layer-normalised inputs its logits have unit scale, so the tokens start spread over the
    experts; a zero router would tie every probability and top-k would train the first k only).
    """
    if experts < 1 or not 0 <= top_k <= experts:
        raise ValueError(f"experts {experts}, top_k {top_k}: need experts ≥ 1 and "
                         "0 ≤ top_k ≤ experts (0: dense)")
    k_a, k_r = jax.random.split(key)
    bound = 1.0 / math.sqrt(in_dim)
    a_shape = (rank, in_dim) if shared_a else (experts, rank, in_dim)
    a = jax.random.uniform(k_a, a_shape, dtype, minval=-bound, maxval=bound)
    router = jax.random.normal(k_r, (in_dim, experts), dtype) / math.sqrt(in_dim)
    return Routed(A=a, B=jnp.zeros((experts, out_dim, rank), dtype), router=router,
                  top_k=top_k)


def route(x: jax.Array, router: jax.Array, top_k: int = 0) -> jax.Array:
    """Router weights `[..., N]` of inputs `x: [..., in]` (see `Routed`)."""
    p = jax.nn.softmax(x @ router, axis=-1)
    n = p.shape[-1]
    if not top_k or top_k >= n:
        return p
    vals, idx = jax.lax.top_k(p, top_k)  # exactly k (a tie goes to the lower index)
    vals = vals / jnp.sum(vals, axis=-1, keepdims=True)
    return jnp.einsum("...k,...kn->...n", vals, jax.nn.one_hot(idx, n, dtype=p.dtype))


def select_router(tree: Any, skill: jax.Array) -> Any:
    """Every `Routed` map of `tree` with per-skill routers `router: [T, in, N]` acting with
    router `skill` (BranchLoRA's task selector); every other adapter as it is."""
    def one(l):
        if isinstance(l, Routed) and l.router.ndim == 3:
            return l.replace(router=l.router[skill])
        return l

    return jax.tree.map(one, tree, is_leaf=is_lora)


def default_scale(alpha: float = 16.0, rank: int = 8) -> float:
    """LoRA scale `s = α / r` (SPEC §2: α = 16, r = 8 → s = 2)."""
    return alpha / rank


def init_lora(
    key: jax.Array, in_dim: int, out_dim: int, rank: int, dtype: Any = jnp.float32
) -> LoRA:
    """Fresh adapter (SPEC §2): Kaiming-uniform `A: [rank, in_dim]`, zero `B: [out_dim, rank]`.

    Kaiming-uniform as PyTorch/PEFT initialise LoRA-A (`kaiming_uniform_(a=√5)`): gain
    `√(2 / (1 + 5)) = √(1/3)`, bound `gain · √(3 / fan_in) = 1 / √in_dim`, so
    `A ~ U(-1/√in_dim, 1/√in_dim)`.
    """
    bound = 1.0 / math.sqrt(in_dim)
    a = jax.random.uniform(key, (rank, in_dim), dtype, minval=-bound, maxval=bound)
    return LoRA(A=a, B=jnp.zeros((out_dim, rank), dtype))


def delta(lora: LoRA) -> jax.Array:
    """Dense weight update `ΔW = B A: [out, in]`. For tests and analysis, not the hot path."""
    return lora.B @ lora.A


def _leading(gate: jax.Array | float, ndim: int) -> jax.Array:
    """Broadcast a gate whose shape is a prefix of `x.shape[:-1]` against `[..., features]`."""
    g = jnp.asarray(gate)
    return jnp.reshape(g, g.shape + (1,) * (ndim - g.ndim))


def apply(
    x: jax.Array,
    kernel: jax.Array,
    lora: LoRA | Mixture,
    scale: float,
    gate: jax.Array | float = 1.0,
) -> jax.Array:
    """Adapted linear map (Eq. 6): `x @ kernel + scale * gate * (x @ A.T) @ B.T`.

    Args:
      x: `[..., in]` inputs.
      kernel: `[in, out]` frozen weight (Flax layout).
      lora: adapter with `A: [r, in]`, `B: [out, r]` (any rank, e.g. the aggregated `T·r`), a
        `Mixture` of T stacked adapters and weights (Eq. 12, same result as
        `apply(x, kernel, aggregate(stacked, weights), ...)`), or a `Routed` mixture of
        experts weighted per input row.
      scale: `s = α / r`.
      gate: a scalar, or an array whose shape is a prefix of `x.shape[:-1]` (for instance a
        per-sample gate `[batch]` for `x: [batch, tokens, in]`).

    Returns:
      `[..., out]`. The bias, if any, is the caller's.
    """
    chex.assert_equal(x.shape[-1], kernel.shape[0])
    if isinstance(lora, Mixture):
        a, b, w = lora.stacked.A, lora.stacked.B, lora.weights
        chex.assert_rank([a, b, w], [3, 3, 1])
        chex.assert_equal((a.shape[-1], b.shape[-2]), kernel.shape)
        h = jnp.einsum("...i,tri->...tr", x, a) * w.astype(x.dtype)[:, None]
        low = jnp.einsum("...tr,tor->...o", h, b)
    elif isinstance(lora, Routed):
        chex.assert_equal((lora.A.shape[-1], lora.B.shape[-2]), kernel.shape)
        chex.assert_shape(lora.router, (kernel.shape[0], lora.experts))
        g = route(x, lora.router, lora.top_k)  # [..., N]
        if lora.shared_a:
            h = g[..., :, None] * (x @ lora.A.T)[..., None, :]  # [..., N, r]
        else:
            h = g[..., :, None] * jnp.einsum("...i,nri->...nr", x, lora.A)
        low = jnp.einsum("...nr,nor->...o", h, lora.B)
    else:
        chex.assert_equal(lora.A.shape[-1], kernel.shape[0])
        chex.assert_equal(lora.B.shape[-2], kernel.shape[1])
        low = (x @ lora.A.T) @ lora.B.T
    return x @ kernel + scale * _leading(gate, x.ndim) * low


def inherit_A(A_stack: jax.Array, weights: jax.Array) -> jax.Array:
    """Adapter inheritance, INA (Eq. 1): `A_t* = Σ_g ω_g A_g`.

    Args:
      A_stack: `[T, r, in]` the A matrices of the learned skills 1…T in one layer/map.
      weights: `[T]` SkSA weights Ω_t over those skills.

    Returns:
      `[r, in]`, the initial A of the new skill.
    """
    chex.assert_rank(A_stack, 3)
    chex.assert_shape(weights, (A_stack.shape[0],))
    return jnp.einsum("t,tri->ri", weights.astype(A_stack.dtype), A_stack)


def aggregate(stacked: LoRA, weights: jax.Array) -> LoRA:
    """Skill aggregation (Eq. 12) as one adapter of rank `T·r`, never a dense `[out, in]` matrix.

    `ΔW̃ = Σ_t ω_t B_t A_t = [ω_1 B_1 … ω_T B_T] · [A_1; …; A_T]`.

    Args:
      stacked: adapters of T skills, `A: [T, r, in]`, `B: [T, out, r]`.
      weights: `[T]` aggregation weights Ω.

    Returns:
      `LoRA(A: [T·r, in], B: [out, T·r])`.
    """
    chex.assert_rank([stacked.A, stacked.B], 3)
    t, r, d_in = stacked.A.shape
    chex.assert_shape(weights, (t,))
    d_out = stacked.B.shape[1]
    a = stacked.A.reshape(t * r, d_in)
    b = weights.astype(stacked.B.dtype)[:, None, None] * stacked.B  # [T, out, r]
    b = jnp.transpose(b, (1, 0, 2)).reshape(d_out, t * r)
    return LoRA(A=a, B=b)


def stack(adapters: list[Any]) -> Any:
    """Stack a list of equally-shaped adapter pytrees along a new leading skill axis `[T, ...]`."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *adapters)


def aggregate_tree(stacked_tree: Any, weights: jax.Array) -> Any:
    """`aggregate` applied to every adapter of a pytree whose leaves carry a leading skill axis.

    Leaves may have extra leading axes before the skill axis only if the caller vmaps; here the
    skill axis is axis 0 of every `A` and `B`.
    """
    return jax.tree.map(lambda l: aggregate(l, weights), stacked_tree,
                        is_leaf=lambda x: isinstance(x, LoRA))


def mixture_tree(stacked_tree: Any, weights: jax.Array) -> Any:
    """Every adapter of a stacked pytree (leading skill axis) as a `Mixture` with `weights`."""
    return jax.tree.map(lambda l: Mixture(l, weights), stacked_tree,
                        is_leaf=lambda x: isinstance(x, LoRA))


def inherit_tree(stacked_tree: Any, weights: jax.Array) -> Any:
    """INA over a pytree (Eq. 1): every adapter gets `A = Σ ω_g A_g` and `B = 0`."""

    def one(l: LoRA) -> LoRA:
        return LoRA(A=inherit_A(l.A, weights), B=jnp.zeros_like(l.B[0]))

    return jax.tree.map(one, stacked_tree, is_leaf=lambda x: isinstance(x, LoRA))
