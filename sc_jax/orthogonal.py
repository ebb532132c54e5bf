"""Skills orthogonal optimisation, SOT (Eq. 2): the new skill's B orthogonal to earlier ones."""

from __future__ import annotations

from typing import Any, Literal

import chex
import jax
import jax.numpy as jnp

from sc_jax.lora import is_lora

Mode = Literal["abs", "square", "signed"]


def safe_frobenius(x: jax.Array, axes: tuple[int, ...] = (-2, -1)) -> jax.Array:
    """Frobenius norm over `axes` whose gradient at 0 is 0 rather than NaN (B starts at zero)."""
    sq = jnp.sum(jnp.square(x), axis=axes)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def normalise(b: jax.Array, eps: float = 0.01) -> jax.Array:
    """`B̃ = B / (‖B‖_F + ε)` over the last two axes (Eq. 2); a zero B stays zero, even at ε = 0."""
    n = safe_frobenius(b)[..., None, None]
    denom = n + eps
    return b / jnp.where(denom > 0, denom, 1.0)


def orthogonal_penalty(
    B_prev: jax.Array, B_t: jax.Array, eps: float = 0.01, mode: Mode = "abs"
) -> jax.Array:
    """SOT penalty of one adapted map (Eq. 2): `Σ_i f(tr(B̃_iᵀ B̃_t))` over earlier skills i.

    SPEC §2: the paper writes the signed trace but states the goal `Σ tr(·) = 0`; the signed
    sum is unbounded below and rewards anti-alignment, so the default `abs` takes `|·|` of each
    term; `square` takes `(·)²`; `signed` is the paper's letter.

    Args:
      B_prev: `[T, out, r]` the (frozen) B of skills 1…T (T may be 0).
      B_t: `[out, r]` the B being trained.
      eps: ε of the Frobenius normalisation (SPEC §2: 0.01).
      mode: `abs` | `square` | `signed`.

    Returns:
      scalar.
    """
    chex.assert_rank([B_prev, B_t], [3, 2])
    chex.assert_equal(B_prev.shape[1:], B_t.shape)
    # tr(XᵀY) = Σ_ij X_ij Y_ij
    traces = jnp.einsum("tor,or->t", normalise(B_prev, eps), normalise(B_t, eps))
    if mode == "abs":
        terms = jnp.abs(traces)
    elif mode == "square":
        terms = jnp.square(traces)
    elif mode == "signed":
        terms = traces
    else:
        raise ValueError(f"unknown penalty mode {mode!r}; use 'abs', 'square' or 'signed'")
    return jnp.sum(terms)


def orthogonal_penalty_tree(
    prev_tree: Any, cur_tree: Any, eps: float = 0.01, mode: Mode = "abs"
) -> jax.Array:
    """R_t of Eq. 2 summed over every adapted map and layer of an adapter pytree.

    Args:
      prev_tree: adapters of earlier skills, every `B: [T, out, r]` (a leading skill axis).
      cur_tree: the current skill's adapters, same structure, every `B: [out, r]`.
    """
    return _tree_sum(prev_tree, cur_tree,
                     lambda p, c: orthogonal_penalty(p.B, c.B, eps, mode))


def a_overlap_penalty(A_prev: jax.Array, A_t: jax.Array) -> jax.Array:
    """O-LoRA's penalty of one adapted map (SPEC §8): `Σ_i Σ_jk |(A_i A_tᵀ)_jk|`, the entrywise
    L1 norm of the new skill's A against each earlier skill's A (Wang et al. 2023).

    Args:
      A_prev: `[T, r, in]` the (frozen) A of skills 1…T (T may be 0; a zero slot adds 0).
      A_t: `[r, in]` the A being trained.

    Returns:
      scalar.
    """
    chex.assert_rank([A_prev, A_t], [3, 2])
    chex.assert_equal(A_prev.shape[1:], A_t.shape)
    return jnp.sum(jnp.abs(jnp.einsum("tja,ka->tjk", A_prev, A_t)))


def a_overlap_penalty_tree(prev_tree: Any, cur_tree: Any) -> jax.Array:
    """`a_overlap_penalty` summed over every adapted map and layer of an adapter pytree
    (`prev_tree`'s `A: [T, r, in]`, `cur_tree`'s `A: [r, in]`)."""
    return _tree_sum(prev_tree, cur_tree, lambda p, c: a_overlap_penalty(p.A, c.A))


def _tree_sum(prev_tree: Any, cur_tree: Any, penalty) -> jax.Array:
    """`Σ penalty(prev, cur)` over the adapters of two adapter pytrees of one structure."""
    prev = jax.tree.leaves(prev_tree, is_leaf=is_lora)
    cur = jax.tree.leaves(cur_tree, is_leaf=is_lora)
    if len(prev) != len(cur):
        raise ValueError(f"adapter trees differ: {len(prev)} vs {len(cur)} adapters")
    total = jnp.zeros((), cur[0].B.dtype) if cur else jnp.zeros(())
    for p, c in zip(prev, cur, strict=True):
        total = total + penalty(p, c)
    return total
