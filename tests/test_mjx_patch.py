"""`tasks.mjx_patch`: the pure-JAX Cholesky factor and solve that MJX calls instead of LAPACK,
against NumPy's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tasks import mjx_patch


def _spd(n, seed):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(n, n))
    return (m @ m.T + n * np.eye(n)).astype(np.float32)


@pytest.mark.parametrize("n", [1, 2, 7, 22])
def test_factor_matches_numpy(n):
    a = _spd(n, n)
    low = np.asarray(mjx_patch.cholesky_lower(jnp.asarray(a)))
    ref = np.linalg.cholesky(a.astype(np.float64))
    np.testing.assert_allclose(low, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    assert np.all(np.triu(low, 1) == 0)  # exactly lower triangular
    c, lower = mjx_patch.cho_factor(jnp.asarray(a))
    assert lower is False
    np.testing.assert_array_equal(np.asarray(c), low.T)


@pytest.mark.parametrize("lower", [True, False])
@pytest.mark.parametrize("rhs", [(), (3,)])
def test_solve_matches_numpy(lower, rhs):
    n = 9
    a = _spd(n, 1)
    b = np.random.default_rng(2).normal(size=(n, *rhs)).astype(np.float32)
    x = mjx_patch.cho_solve(mjx_patch.cho_factor(jnp.asarray(a), lower=lower), jnp.asarray(b))
    ref = np.linalg.solve(a.astype(np.float64), b.astype(np.float64))
    assert x.shape == b.shape
    np.testing.assert_allclose(np.asarray(x), ref, rtol=1e-4, atol=1e-5)


def test_vmapped_factor_and_solve_equal_one_at_a_time():
    a = np.stack([_spd(6, s) for s in range(5)])
    b = np.random.default_rng(0).normal(size=(5, 6)).astype(np.float32)

    def solve(a, b):
        return mjx_patch.cho_solve(mjx_patch.cho_factor(a, lower=True), b)

    batched = np.asarray(jax.jit(jax.vmap(solve))(jnp.asarray(a), jnp.asarray(b)))
    for i in range(5):
        np.testing.assert_allclose(batched[i], np.asarray(solve(jnp.asarray(a[i]), b[i])),
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(batched[i], np.linalg.solve(a[i], b[i]), rtol=1e-4,
                                   atol=1e-5)


def test_non_positive_pivot_gives_finite_numbers():
    a = jnp.array([[1.0, 2.0], [2.0, 1.0]])  # indefinite: the second pivot is -3
    low = np.asarray(mjx_patch.cholesky_lower(a))
    assert np.all(np.isfinite(low))
    assert low[0, 0] == 1.0 and low[1, 0] == 2.0


def test_install_routes_mjx_through_these_functions():
    mjx_patch.install()
    import importlib

    for name in mjx_patch._PATCHED_MODULES:
        mod = importlib.import_module(f"mujoco.mjx._src.{name}")
        assert mod.jax.scipy.linalg.cho_factor is mjx_patch.cho_factor
        assert mod.jax.scipy.linalg.cho_solve is mjx_patch.cho_solve
        assert mod.jax.numpy is jnp  # everything else is the real jax
