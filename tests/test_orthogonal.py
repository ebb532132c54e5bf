"""sc_jax.orthogonal (Eq. 2) against NumPy, and its invariances."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sc_jax import lora as L
from sc_jax import orthogonal as O


def _np_penalty(b_prev, b_t, eps, mode):
    def norm(b):
        return b / (np.sqrt((b**2).sum()) + eps) if np.any(b) else b

    terms = [np.trace(norm(bi).T @ norm(b_t)) for bi in b_prev]
    f = {"abs": np.abs, "square": np.square, "signed": lambda v: v}[mode]
    return float(sum(f(t) for t in terms))


class PenaltyTest(chex.TestCase):
    @chex.all_variants(with_pmap=False)
    def test_matches_numpy_every_mode(self):
        rng = np.random.default_rng(0)
        b_prev, b_t = rng.standard_normal((4, 12, 3)), rng.standard_normal((12, 3))
        for mode in ("abs", "square", "signed"):
            out = self.variant(lambda p, c, m=mode: O.orthogonal_penalty(p, c, 0.01, m))(
                jnp.asarray(b_prev, jnp.float32), jnp.asarray(b_t, jnp.float32))
            np.testing.assert_allclose(float(out), _np_penalty(b_prev, b_t, 0.01, mode),
                                       rtol=1e-4, atol=1e-5)


def test_zero_for_orthogonal_columns():
    q, _ = np.linalg.qr(np.random.default_rng(1).standard_normal((10, 10)))
    b_prev = np.stack([q[:, :3], q[:, 3:6]]).astype(np.float32)
    b_t = q[:, 6:9].astype(np.float32)
    assert abs(float(O.orthogonal_penalty(jnp.asarray(b_prev), jnp.asarray(b_t)))) < 1e-6


def test_zero_for_zero_B_and_gradient_finite_there():
    b_prev = jnp.asarray(np.random.default_rng(2).standard_normal((3, 8, 2)), jnp.float32)
    zero = jnp.zeros((8, 2))
    assert float(O.orthogonal_penalty(b_prev, zero)) == 0.0
    assert float(O.orthogonal_penalty(jnp.zeros((3, 8, 2)), b_prev[0])) == 0.0
    for mode in ("abs", "square", "signed"):
        g = jax.grad(lambda b, m=mode: O.orthogonal_penalty(b_prev, b, 0.01, m))(zero)
        assert np.all(np.isfinite(np.asarray(g)))
    # With ε = 0 a zero B is still defined (no 0/0).
    assert float(O.orthogonal_penalty(b_prev, zero, eps=0.0)) == 0.0


def test_no_previous_skills_gives_zero():
    assert float(O.orthogonal_penalty(jnp.zeros((0, 5, 2)), jnp.ones((5, 2)))) == 0.0


@given(c_prev=st.floats(1e-2, 1e2), c_t=st.floats(1e-2, 1e2), seed=st.integers(0, 2**16))
def test_invariant_to_rescaling_B_without_eps(c_prev, c_t, seed):
    rng = np.random.default_rng(seed)
    b_prev, b_t = rng.standard_normal((2, 6, 3)), rng.standard_normal((6, 3))
    base = O.orthogonal_penalty(jnp.asarray(b_prev), jnp.asarray(b_t), eps=0.0, mode="abs")
    scaled = O.orthogonal_penalty(jnp.asarray(c_prev * b_prev), jnp.asarray(c_t * b_t), eps=0.0,
                                  mode="abs")
    np.testing.assert_allclose(float(scaled), float(base), rtol=1e-4, atol=1e-6)


def test_eps_scales_each_term_by_norm_over_norm_plus_eps():
    # tr(B̃_pᵀB̃_t) = tr(B_pᵀB_t) / ((‖B_p‖+ε)(‖B_t‖+ε)), so against the ε = 0 value each term is
    # multiplied by ‖B_p‖/(‖B_p‖+ε) · ‖B_t‖/(‖B_t‖+ε): ≈ 1 for large B, ≈ ‖B_t‖/ε for tiny B.
    rng = np.random.default_rng(3)
    b_prev, b_t = rng.standard_normal((1, 6, 3)), rng.standard_normal((6, 3))
    ref = float(O.orthogonal_penalty(jnp.asarray(b_prev), jnp.asarray(b_t), eps=0.0))
    n_p = np.linalg.norm(b_prev[0])
    for c in (100.0, 1.0, 1e-5):
        n_t = c * np.linalg.norm(b_t)
        out = float(O.orthogonal_penalty(jnp.asarray(b_prev), jnp.asarray(c * b_t), eps=0.01))
        np.testing.assert_allclose(out, ref * n_p / (n_p + 0.01) * n_t / (n_t + 0.01), rtol=1e-4)


def test_unknown_mode_raises():
    with pytest.raises(ValueError, match="abs"):
        O.orthogonal_penalty(jnp.ones((1, 2, 2)), jnp.ones((2, 2)), mode="cosine")


def test_tree_version_sums_over_layers():
    rng = np.random.default_rng(4)

    def lo(*shape_b):
        return L.LoRA(A=jnp.zeros(shape_b[:-2] + (shape_b[-1], 3)),
                      B=jnp.asarray(rng.standard_normal(shape_b), jnp.float32))

    prev = {"l0": lo(2, 5, 2), "l1": {"q": lo(2, 7, 2)}}
    cur = {"l0": lo(5, 2), "l1": {"q": lo(7, 2)}}
    total = O.orthogonal_penalty_tree(prev, cur)
    expected = (_np_penalty(np.asarray(prev["l0"].B), np.asarray(cur["l0"].B), 0.01, "abs")
                + _np_penalty(np.asarray(prev["l1"]["q"].B), np.asarray(cur["l1"]["q"].B), 0.01,
                              "abs"))
    np.testing.assert_allclose(float(total), expected, rtol=1e-4)
    with pytest.raises(ValueError, match="differ"):
        O.orthogonal_penalty_tree({"l0": prev["l0"]}, cur)


def test_olora_a_penalty_matches_numpy_and_sums_over_the_tree():
    """O-LoRA's penalty (SPEC §8): Σ_i Σ_jk |(A_i A_tᵀ)_jk| per adapted map, summed over the
    adapter tree; zero against zero (padding) slots and for A's with orthogonal rows."""
    rng = np.random.default_rng(5)
    a_prev, a_t = rng.standard_normal((3, 4, 9)), rng.standard_normal((4, 9))
    want = sum(np.abs(a_i @ a_t.T).sum() for a_i in a_prev)
    got = O.a_overlap_penalty(jnp.asarray(a_prev, jnp.float32), jnp.asarray(a_t, jnp.float32))
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    padded = np.concatenate([a_prev, np.zeros((2, 4, 9))])
    np.testing.assert_allclose(float(O.a_overlap_penalty(jnp.asarray(padded, jnp.float32),
                                                         jnp.asarray(a_t, jnp.float32))),
                               want, rtol=1e-5)
    eye = np.eye(9)
    assert float(O.a_overlap_penalty(jnp.asarray(eye[None, :4]), jnp.asarray(eye[4:8]))) == 0.0

    def lo(a):
        return L.LoRA(A=jnp.asarray(a, jnp.float32), B=jnp.zeros(a.shape[:-2] + (5, a.shape[-2])))

    a2_prev, a2_t = rng.standard_normal((3, 2, 6)), rng.standard_normal((2, 6))
    prev = {"l0": lo(a_prev), "l1": {"q": lo(a2_prev)}}
    cur = {"l0": lo(a_t), "l1": {"q": lo(a2_t)}}
    np.testing.assert_allclose(
        float(O.a_overlap_penalty_tree(prev, cur)),
        want + sum(np.abs(a_i @ a2_t.T).sum() for a_i in a2_prev), rtol=1e-5)
    with pytest.raises(ValueError, match="differ"):
        O.a_overlap_penalty_tree({"l0": prev["l0"]}, cur)
