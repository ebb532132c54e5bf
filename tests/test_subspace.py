"""sc_jax.subspace (Eq. 7–11) against NumPy, with the edge cases SPEC §3 names."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sc_jax import subspace as S


def _np_projector(x, r_s, rtol=1e-6):
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    rank = int((s > rtol * s[0]).sum()) if s[0] > 0 else 0
    k = min(r_s, rank)
    v = vt[:k].T
    return v @ v.T, k


def _proj(v):
    v = np.asarray(v, np.float64)
    return v @ v.T


def _unit_rows(rng, m, d):
    x = rng.standard_normal((m, d))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


class SubspaceTest(chex.TestCase):
    @chex.all_variants(with_pmap=False)
    def test_projector_matches_numpy_svd(self):
        rng = np.random.default_rng(0)
        x = _unit_rows(rng, 30, 16).astype(np.float32)
        v = self.variant(lambda x: S.skill_subspace(x, r_s=10))(jnp.asarray(x))
        assert v.shape == (16, 10)
        psi_np, k = _np_projector(x.astype(np.float64), 10)
        assert k == 10
        np.testing.assert_allclose(_proj(v), psi_np, atol=1e-4)


@given(m=st.integers(1, 25), d=st.integers(2, 24), seed=st.integers(0, 2**16))
def test_psi_symmetric_idempotent_and_rank_capped(m, d, seed):
    rng = np.random.default_rng(seed)
    x = _unit_rows(rng, m, d).astype(np.float32)
    v = np.asarray(S.skill_subspace(jnp.asarray(x), r_s=20), np.float64)
    psi = v @ v.T
    np.testing.assert_allclose(psi, psi.T, atol=1e-5)
    np.testing.assert_allclose(psi @ psi, psi, atol=1e-4)
    k = int((np.linalg.norm(v, axis=0) > 0.5).sum())
    assert k == min(20, m, d)
    np.testing.assert_allclose(psi, _np_projector(x.astype(np.float64), 20)[0], atol=1e-4)


def test_rank_deficient_fewer_rows_than_rs_pads_zero_columns():
    rng = np.random.default_rng(1)
    x = _unit_rows(rng, 5, 32).astype(np.float32)  # M = 5 < r_s = 20
    v = np.asarray(S.skill_subspace(jnp.asarray(x)))
    assert v.shape == (32, 20)
    norms = np.linalg.norm(v, axis=0)
    np.testing.assert_allclose(norms[:5], 1.0, atol=1e-5)
    np.testing.assert_array_equal(norms[5:], 0.0)


def test_duplicate_instructions_do_not_add_directions():
    rng = np.random.default_rng(2)
    base = _unit_rows(rng, 3, 24)
    x = np.concatenate([base, base, base[:1]]).astype(np.float32)  # 7 rows, rank 3
    v = np.asarray(S.skill_subspace(jnp.asarray(x)))
    assert int((np.linalg.norm(v, axis=0) > 0.5).sum()) == 3
    np.testing.assert_allclose(_proj(v), _np_projector(base, 20)[0], atol=1e-4)


def test_zero_embeddings_give_empty_subspace_and_zero_similarity():
    v = S.skill_subspace(jnp.zeros((4, 8)))
    np.testing.assert_array_equal(np.asarray(v), 0.0)
    sim = S.projection_similarity(jnp.ones(8), v[None])
    np.testing.assert_array_equal(np.asarray(sim), 0.0)


def test_energy_mode_keeps_smallest_k_reaching_90_percent():
    # Rows along e1, e2, e3 scaled so σ² = [0.6, 0.25, 0.15] of the energy: 90% needs k = 3,
    # 80% needs k = 2.
    d = 6
    x = np.zeros((3, d), np.float32)
    x[0, 0], x[1, 1], x[2, 2] = np.sqrt(0.6), np.sqrt(0.25), np.sqrt(0.15)
    for energy, k in ((0.9, 3), (0.8, 2), (0.5, 1)):
        v = np.asarray(S.skill_subspace(jnp.asarray(x), r_s=5, mode="energy", energy=energy))
        assert int((np.linalg.norm(v, axis=0) > 0.5).sum()) == k
        expected = np.zeros((d, d))
        expected[range(k), range(k)] = 1.0
        np.testing.assert_allclose(_proj(v), expected, atol=1e-5)


def test_unknown_modes_raise():
    with pytest.raises(ValueError, match="rank"):
        S.skill_subspace(jnp.ones((2, 3)), mode="pca")
    with pytest.raises(ValueError, match="paper"):
        S.aggregation_weights(jnp.ones(3), mode="max")


def test_mean_subspace_is_mean_direction_projector():
    rng = np.random.default_rng(3)
    x = _unit_rows(rng, 9, 12)
    v = S.mean_subspace(jnp.asarray(x, jnp.float32), r_s=4)
    mu = x.mean(0)
    np.testing.assert_allclose(_proj(v), np.outer(mu, mu) / (mu @ mu), atol=1e-5)


class SimilarityTest(chex.TestCase):
    @chex.all_variants(with_pmap=False)
    def test_matches_cosine_with_dense_projector(self):
        rng = np.random.default_rng(4)
        vs = np.stack([np.asarray(S.skill_subspace(jnp.asarray(_unit_rows(rng, m, 20),
                                                               jnp.float32), r_s=6))
                       for m in (3, 6, 10)])
        e = rng.standard_normal(20)
        sim = self.variant(S.projection_similarity)(jnp.asarray(e, jnp.float32), jnp.asarray(vs))
        expected = []
        for v in vs:
            pe = _proj(v) @ e
            expected.append(e @ pe / (np.linalg.norm(e) * np.linalg.norm(pe)))
        np.testing.assert_allclose(np.asarray(sim), expected, atol=1e-5)


def test_similarity_one_inside_zero_orthogonal_zero_query():
    v = np.zeros((1, 5, 2), np.float32)
    v[0, 0, 0] = v[0, 1, 1] = 1.0
    sims = [float(S.projection_similarity(jnp.asarray(e, jnp.float32), jnp.asarray(v))[0])
            for e in ([3.0, -4.0, 0, 0, 0], [0, 0, 1.0, 2.0, 0], [0.0] * 5)]
    np.testing.assert_allclose(sims, [1.0, 0.0, 0.0], atol=1e-6)


def _np_weights(sim, gamma, mode):
    sim = np.asarray(sim, np.float64)
    if mode == "paper":
        p = sim**gamma
        return p / p.sum() if p.sum() > 0 else np.full_like(sim, 1 / sim.size)
    z = (sim + 1) ** gamma
    z = np.exp(z - z.max())
    return z / z.sum()


@pytest.mark.parametrize("mode", ["paper", "official"])
def test_weights_match_numpy(mode):
    sim = np.array([0.9, 0.5, 0.7, 0.1, 0.0], np.float32)
    w = jax.jit(S.aggregation_weights, static_argnames="mode")(jnp.asarray(sim), 5.0, mode=mode)
    np.testing.assert_allclose(np.asarray(w), _np_weights(sim, 5.0, mode), rtol=1e-5, atol=1e-7)


@given(sim=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=16),
       gamma=st.floats(0.5, 50.0), mode=st.sampled_from(["paper", "official", "top"]))
def test_weights_on_simplex_never_nan(sim, gamma, mode):
    sim = np.asarray(sim, np.float32)  # what the function sees: 1 − 1e-16 rounds to 1.0
    w = np.asarray(S.aggregation_weights(jnp.asarray(sim), gamma, mode))
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-5)
    assert np.argmax(w) == np.argmax(sim) or np.isclose(w.max(), w[np.argmax(sim)])


def test_all_zero_similarity_gives_uniform_weights():
    w = np.asarray(S.aggregation_weights(jnp.zeros(4)))
    np.testing.assert_allclose(w, 0.25)


def test_tiny_similarities_keep_their_ratio():
    # (1e-9)^5 underflows float32; the log-space form keeps ratio (2e-9/1e-9)^5 = 32.
    w = np.asarray(S.aggregation_weights(jnp.array([1e-9, 2e-9], jnp.float32)))
    np.testing.assert_allclose(w, [1 / 33, 32 / 33], rtol=1e-4)


def test_top_floor_official_variant():
    sim = jnp.array([0.50, 0.48, 0.30])
    w = np.asarray(S.aggregation_weights(sim, 5.0, "official", top_floor=0.85))
    raw = _np_weights(np.asarray(sim), 5.0, "official")
    assert raw.max() < 0.85
    expected = 0.05 * raw / (raw.sum() - raw[0])
    expected[0] = 0.95
    np.testing.assert_allclose(w, expected, rtol=1e-5)
    # Above the floor nothing changes; with T = 1 nothing changes.
    peaked = jnp.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(S.aggregation_weights(peaked, 5.0, "paper", 0.85)),
                               [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(S.aggregation_weights(jnp.array([0.3]), 5.0, "official",
                                                                0.85)), [1.0])


def test_route_matches_composition_and_float64():
    rng = np.random.default_rng(5)
    vs = np.stack([np.asarray(S.skill_subspace(jnp.asarray(_unit_rows(rng, 8, 16), jnp.float32)))
                   for _ in range(4)])
    e = rng.standard_normal(16)
    w32 = np.asarray(S.route(jnp.asarray(e, jnp.float32), jnp.asarray(vs)))
    with jax.enable_x64(True):
        w64 = np.asarray(S.route(jnp.asarray(e, jnp.float64), jnp.asarray(vs, jnp.float64)))
    np.testing.assert_allclose(w32, w64, atol=1e-4)
    sims = [np.linalg.norm(_proj(v) @ e) / np.linalg.norm(e) for v in vs]
    np.testing.assert_allclose(w32, _np_weights(sims, 5.0, "paper"), atol=1e-4)


def test_float32_float64_subspaces_agree():
    rng = np.random.default_rng(6)
    x = _unit_rows(rng, 40, 32)
    v32 = S.skill_subspace(jnp.asarray(x, jnp.float32))
    with jax.enable_x64(True):
        v64 = S.skill_subspace(jnp.asarray(x, jnp.float64))
        assert v64.dtype == jnp.float64
    np.testing.assert_allclose(_proj(v32), _proj(v64), atol=1e-4)
