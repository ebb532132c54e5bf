"""A pure `jax.numpy` Cholesky for MJX, installed in place of the batched LAPACK call.

Why: on this machine (jax 0.10.2, mujoco-mjx 3.17.0, 2 CPU cores) a vmapped MJX step whose batch
is ≥ ~384 never returns when it reaches `jax.scipy.linalg.cho_factor`: both XLA worker threads
wait inside the batched LAPACK `potrf` custom call and no CPU is used (`../shared/MJX_NOTES.md`;
reproduced here with the Newton solver at batch 1024). MJX factors small dense matrices (the
mass matrix, `nv × nv`, and the Newton Hessian) every step; a column-by-column Cholesky in
plain `jax.numpy` has no such lock, and is not slower.

`install()` swaps the `jax` name seen by the three MJX modules that call `cho_factor` /
`cho_solve` (`smooth`, `solver`, `forward`) for a proxy whose `scipy.linalg` has these two
functions; everything else is forwarded to the real `jax`. No other code is affected.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp

_PATCHED_MODULES = ("smooth", "solver", "forward")


def cholesky_lower(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor `L` of a symmetric positive-definite `a: [n, n]` (`a = L Lᵀ`).

    A `lax.fori_loop` over the n columns on full-size arrays (column j is `a[:, j] - L L[j]`,
    kept from row j down; columns ≥ j of `L` are still zero). One loop body, whatever n.
    Written out over the columns in Python (until 2026-12-18), S11's rollout programs (nv = 22)
    took 1.24–1.32× this compile time and its expert rollout 1.39× this run time at 256
    episodes (1.15× at 1024); S6's programs were no different (`reports/compile_cholesky.jsonl`,
    from `benchmarks/compile_flags.py --flags "" --cholesky unrolled loop`).
    A non-positive pivot is clamped to the smallest normal float rather than producing NaN
    (LAPACK would report failure; MJX's matrices are SPD).
    """
    a = jnp.asarray(a)
    n = a.shape[-1]
    tiny = jnp.finfo(a.dtype).tiny
    rows = jnp.arange(n)

    def column(j, lower):
        v = a[:, j] - lower @ lower[j]
        d = jnp.sqrt(jnp.maximum(v[j], tiny))
        return lower.at[:, j].set(jnp.where(rows >= j, v / d, 0.0))

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))


def _solve_lower(lower: jax.Array, b: jax.Array) -> jax.Array:
    """`lower⁻¹ b` by forward substitution (rows of `y` not yet solved are zero)."""
    n = lower.shape[-1]

    def row(i, y):
        return y.at[i].set((b[i] - jnp.tensordot(lower[i], y, axes=1)) / lower[i, i])

    return jax.lax.fori_loop(0, n, row, jnp.zeros_like(b))


def _solve_upper(upper: jax.Array, b: jax.Array) -> jax.Array:
    """`upper⁻¹ b` by back substitution."""
    n = upper.shape[-1]

    def row(k, x):
        i = n - 1 - k
        return x.at[i].set((b[i] - jnp.tensordot(upper[i], x, axes=1)) / upper[i, i])

    return jax.lax.fori_loop(0, n, row, jnp.zeros_like(b))


def cho_factor(a: jax.Array, lower: bool = False, overwrite_a: bool = False,
               check_finite: bool = True) -> tuple[jax.Array, bool]:
    """Drop-in for `jax.scipy.linalg.cho_factor`: returns `(c, lower)`."""
    del overwrite_a, check_finite
    low = cholesky_lower(a)
    return (low, True) if lower else (low.T, False)


def cho_solve(c_and_lower: tuple[jax.Array, bool], b: jax.Array, overwrite_b: bool = False,
              check_finite: bool = True) -> jax.Array:
    """Drop-in for `jax.scipy.linalg.cho_solve`: solves `a x = b` for `b: [n]` or `[n, k]`."""
    del overwrite_b, check_finite
    c, lower = c_and_lower
    c, b = jnp.asarray(c), jnp.asarray(b)
    low = c if lower else c.T
    y = _solve_lower(low, b)
    return _solve_upper(low.T, y)


class _JaxWithPureCholesky(types.ModuleType):
    """`jax`, except that `.scipy.linalg.cho_factor/cho_solve` are the functions above."""

    def __init__(self) -> None:
        super().__init__("jax")
        linalg = types.SimpleNamespace(cho_factor=cho_factor, cho_solve=cho_solve)
        self.scipy = types.SimpleNamespace(linalg=linalg)

    def __getattr__(self, name: str):
        return getattr(jax, name)


_installed = False


def install() -> None:
    """Route MJX's dense Cholesky through `cho_factor` / `cho_solve` above (idempotent)."""
    global _installed
    if _installed:
        return
    import importlib

    proxy = _JaxWithPureCholesky()
    for name in _PATCHED_MODULES:
        mod = importlib.import_module(f"mujoco.mjx._src.{name}")
        mod.jax = proxy
    _installed = True
