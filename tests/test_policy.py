"""sc_jax.policy: exactness of the LoRA/gate hooks, aggregation, action tokens, invariances."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc_jax import lora as L
from sc_jax import policy as P

CFG = P.PRESETS["tiny"]


def _obs(key, n_valid=3):
    k1, k2 = jax.random.split(key)
    mask = (jnp.arange(8) < n_valid).astype(jnp.float32)
    objects = jax.random.normal(k2, (8, P.obs_lib.OBJECT_DIM)) * mask[:, None]
    return {"proprio": jax.random.normal(k1, (P.obs_lib.PROPRIO_DIM,)), "objects": objects,
            "mask": mask}


def _random_adapters(key, cfg, rank=8, scale=0.3):
    """Adapters with non-zero B (init_adapters has B = 0)."""
    ad = P.init_adapters(key, cfg, rank)
    leaves, tree = jax.tree.flatten(ad)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    return jax.tree.unflatten(tree, [scale * jax.random.normal(k, x.shape)
                                     for k, x in zip(keys, leaves, strict=True)])


@pytest.fixture(scope="module")
def setup():
    params = P.init_params(jax.random.key(0), CFG)
    return params, _obs(jax.random.key(1)), jax.random.normal(jax.random.key(2), (384,))


def _same_as(variant):
    """Bitwise equality op by op; under jit, float rounding (≤ 1e-5).

    Exactness is a property of the arithmetic, which op-by-op execution shows bitwise. Two
    *compiled* programs are fused differently by XLA (FMA contraction, merged dots), and jit of
    the very same base program already differs from its op-by-op result by ~2e-6.
    """
    if variant.type == chex.ChexVariantType.WITH_JIT:
        return lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    return np.testing.assert_array_equal


class ExactnessTest(chex.TestCase):
    @chex.all_variants(with_pmap=False)
    def test_zero_adapters_and_zero_gates_reproduce_base_exactly(self):
        params = P.init_params(jax.random.key(0), CFG)
        obs, emb = _obs(jax.random.key(1)), jax.random.normal(jax.random.key(2), (384,))
        fwd = self.variant(lambda a, g: P.apply(params, a, g, obs, emb, config=CFG)[0])
        base = fwd(None, None)
        same = _same_as(self.variant)
        zero = P.init_adapters(jax.random.key(3), CFG)  # B = 0
        # x W0 + s·g·(x Aᵀ)·0 adds an exact 0.0 to every output: bitwise equal.
        same(fwd(zero, None), base)
        nonzero = _random_adapters(jax.random.key(4), CFG)
        same(fwd(nonzero, jnp.zeros(CFG.num_layers)), base)
        assert not np.array_equal(fwd(nonzero, jnp.ones(CFG.num_layers)), base)

    @chex.all_variants(with_pmap=False)
    def test_gate_nets_that_skip_reproduce_base_and_that_inject_match_ones(self):
        params = P.init_params(jax.random.key(0), CFG)
        obs, emb = _obs(jax.random.key(1)), jax.random.normal(jax.random.key(2), (384,))
        ad = _random_adapters(jax.random.key(4), CFG)
        fwd = self.variant(lambda a, g: P.apply(params, a, g, obs, emb, config=CFG))
        n, d = CFG.num_layers, CFG.d_model
        skip = P.GateNets(jnp.zeros((n, d, 2)), jnp.tile(jnp.array([5.0, 0.0]), (n, 1)))
        inject = P.GateNets(jnp.zeros((n, d, 2)), jnp.tile(jnp.array([0.0, 5.0]), (n, 1)))
        same = _same_as(self.variant)
        out, aux = fwd(ad, skip)
        np.testing.assert_array_equal(aux["gates"], np.zeros(n))
        same(out, fwd(None, None)[0])
        out, aux = fwd(ad, inject)
        np.testing.assert_array_equal(aux["gates"], np.ones(n))
        same(out, fwd(ad, jnp.ones(n))[0])


def test_gate_nets_read_the_hidden_mean_entering_each_layer(setup):
    params, obs, emb = setup
    ad = _random_adapters(jax.random.key(4), CFG)
    g = P.init_gate_nets(jax.random.key(5), CFG, inject_bias=0.0)
    g = P.GateNets(g.w * 50.0, g.b)  # decisive logits, some layers skip
    _, aux = P.apply(params, ad, g, obs, emb, config=CFG)
    em = aux["hidden_means"]  # [L, d]
    e = jnp.einsum("ld,ldc->lc", em, g.w) + g.b
    np.testing.assert_array_equal(aux["gates"], (e[:, 1] > e[:, 0]).astype(np.float32))
    # em_0 is the masked token mean of the embeddings: recompute it from the parameters.
    def dense(x, name):
        return x @ params[name]["kernel"] + params[name]["bias"]

    e_std = (emb - emb.mean()) / np.sqrt(emb.var() + CFG.layer_norm_eps)  # ln_instruction
    film = 1.0 + dense(e_std, "condition_object")
    tok = jnp.concatenate([dense(e_std, "embed_instruction")[None],
                           dense(obs["proprio"], "embed_proprio")[None],
                           dense(obs["objects"][:3], "embed_object") * film,
                           params["action_queries"]])
    np.testing.assert_allclose(em[0], tok.mean(0), rtol=1e-5, atol=1e-6)


def _np_forward(params, adapters, gates, obs, emb, cfg):
    """The policy's forward pass for one sample in float64 NumPy, from the architecture as
    documented (every token through every layer; `policy.py` prunes the last layer)."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    ad = jax.tree.map(lambda x: np.asarray(x, np.float64), adapters)
    s, eps = cfg.lora_scale, cfg.layer_norm_eps

    def ln(x, q=None):
        y = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + eps)
        return y if q is None else y * q["scale"] + q["bias"]

    def dense(x, q, lora=None, g=1.0):
        out = x @ q["kernel"] + q["bias"]
        if lora is not None:
            out = out + s * g * (x @ lora.A.T) @ lora.B.T
        return out

    gelu = lambda x: 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3)))  # noqa: E731
    e = ln(np.asarray(emb, np.float64))
    m = np.asarray(obs["mask"], np.float64)
    x = np.concatenate([dense(e, p["embed_instruction"])[None],
                        dense(np.asarray(obs["proprio"], np.float64), p["embed_proprio"])[None],
                        dense(np.asarray(obs["objects"], np.float64), p["embed_object"])
                        * (1 + dense(e, p["condition_object"])),
                        p["action_queries"]])
    valid = np.concatenate([np.ones(2), m, np.ones(cfg.chunk)])
    h, dh = cfg.num_heads, cfg.d_model // cfg.num_heads
    for l in range(cfg.num_layers):
        q_l, a_l, g = p[f"layer_{l}"], ad[l], float(gates[l])
        y = ln(x, q_l["ln_attn"])
        q, k, v = (dense(y, q_l[n], a_l[n], g).reshape(-1, h, dh) for n in ("q", "k", "v"))
        att = np.einsum("qhc,khc->hqk", q, k) / np.sqrt(dh)
        att = np.where(valid[None, None] > 0, att, -np.inf)
        att = np.exp(att - att.max(-1, keepdims=True))
        att = att / att.sum(-1, keepdims=True)
        x = x + dense(np.einsum("hqk,khc->qhc", att, v).reshape(len(x), -1), q_l["o"], a_l["o"], g)
        y = gelu(dense(ln(x, q_l["ln_mlp"]), q_l["mlp_in"], a_l["mlp_in"], g))
        x = x + dense(y, q_l["mlp_out"], a_l["mlp_out"], g)
    out = ln(x[-cfg.chunk:], p["ln_out"])
    logits = dense(out, p["action_head"], ad[-1].get(P.HEAD), float(gates[-1]))
    return logits.reshape(cfg.chunk, 5, cfg.num_bins), dense(out, p["trace_head"])


@pytest.mark.parametrize("n_valid", [3, 8])
def test_forward_matches_a_numpy_float64_reference(setup, n_valid):
    params, _, emb = setup
    obs = _obs(jax.random.key(9), n_valid)
    ad = _random_adapters(jax.random.key(10), CFG)
    gates = jnp.array([1.0, 0.0])  # layer 1 skips its adapter
    logits, aux = P.apply(params, ad, gates, obs, emb, config=CFG)
    ref_logits, ref_trace = _np_forward(params, ad, gates, obs, emb, CFG)
    np.testing.assert_allclose(logits, ref_logits, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(aux["trace"], ref_trace, rtol=1e-4, atol=1e-4)
    # The reference is not trivially close: without the adapters it is far off.
    assert np.abs(P.apply(params, None, None, obs, emb, config=CFG)[0] - ref_logits).max() > 1e-2


def test_steps_predicts_the_first_action_steps_only(setup):
    params, obs, emb = setup
    ad = _random_adapters(jax.random.key(11), CFG)
    full, aux = P.apply(params, ad, None, obs, emb, config=CFG)
    for k in range(1, CFG.chunk + 1):
        part, aux_k = P.apply(params, ad, None, obs, emb, config=CFG, steps=k)
        assert part.shape == (k, 5, CFG.num_bins) and aux_k["trace"].shape == (k, 3)
        np.testing.assert_allclose(part, full[:k], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(aux_k["trace"], aux["trace"][:k], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(aux_k["hidden_means"], aux["hidden_means"])
    for bad in (0, CFG.chunk + 1):
        with pytest.raises(ValueError, match="steps"):
            P.apply(params, ad, None, obs, emb, config=CFG, steps=bad)


def test_noisy_gates_need_a_key_and_are_straight_through(setup):
    params, obs, emb = setup
    ad = _random_adapters(jax.random.key(4), CFG)
    g = P.init_gate_nets(jax.random.key(5), CFG, inject_bias=1.0)
    with pytest.raises(ValueError, match="gate_key"):
        P.apply(params, ad, g, obs, emb, config=CFG, gate_noise=True)

    def total_gate(b):
        _, aux = P.apply(params, ad, P.GateNets(g.w, b), obs, emb, config=CFG, gate_noise=True,
                         gate_key=jax.random.key(6))
        return aux["gates"].sum()

    val, grad = jax.value_and_grad(total_gate)(g.b)
    assert float(val) == float(jnp.round(val))  # hard 0/1 values in the forward pass
    # ∂G_inject/∂e_inject = G(1−G) > 0 and ∂G_inject/∂e_skip < 0 (softmax of two logits).
    assert np.all(np.asarray(grad[:, 1]) > 0) and np.all(np.asarray(grad[:, 0]) < 0)


def _dense_params(params, stacked, weights, scale):
    """Kernels W0 + s·Σ_t ω_t (B_t A_t)ᵀ (Flax [in, out] layout): the dense Eq. 12."""
    out = jax.tree.map(lambda x: x, params)
    for l in range(CFG.num_layers):
        for name in P.ADAPTED:
            lo = stacked[l][name]
            dw = jnp.einsum("t,tor,tri->io", weights, lo.B, lo.A)
            layer = dict(out[f"layer_{l}"])
            layer[name] = {**layer[name], "kernel": layer[name]["kernel"] + scale * dw}
            out = {**out, f"layer_{l}": layer}
    if P.HEAD in stacked[-1]:  # the action head's adapter (PolicyConfig.adapt_head)
        lo = stacked[-1][P.HEAD]
        dw = jnp.einsum("t,tor,tri->io", weights, lo.B, lo.A)
        head = out["action_head"]
        out = {**out, "action_head": {**head, "kernel": head["kernel"] + scale * dw}}
    return out


def test_aggregated_and_mixture_adapters_equal_the_dense_sum(setup):
    params, obs, emb = setup
    skills = [_random_adapters(jax.random.key(10 + t), CFG, scale=0.2) for t in range(3)]
    stacked = L.stack(skills)
    w = jnp.array([0.6, 0.3, 0.1])
    dense = P.apply(_dense_params(params, stacked, w, CFG.lora_scale), None, None, obs, emb,
                    config=CFG)[0]
    agg = P.apply(params, L.aggregate_tree(stacked, w), None, obs, emb, config=CFG)[0]
    mix = P.apply(params, L.mixture_tree(stacked, w), None, obs, emb, config=CFG)[0]
    np.testing.assert_allclose(agg, dense, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(mix, dense, rtol=1e-4, atol=1e-4)
    # A one-hot mixture is that skill's own adapter.
    one = P.apply(params, L.mixture_tree(stacked, jnp.array([0.0, 1.0, 0.0])), None, obs, emb,
                  config=CFG)[0]
    np.testing.assert_allclose(one, P.apply(params, skills[1], None, obs, emb, config=CFG)[0],
                               rtol=1e-5, atol=1e-5)


def test_per_episode_mixture_weights_under_vmap(setup):
    params, _, _ = setup
    stacked = L.stack([_random_adapters(jax.random.key(20 + t), CFG) for t in range(2)])
    obs = jax.vmap(_obs)(jax.random.split(jax.random.key(3), 4))
    emb = jax.random.normal(jax.random.key(4), (4, 384))
    w = jax.nn.softmax(jax.random.normal(jax.random.key(5), (4, 2)))
    out = jax.vmap(lambda o, e, wi: P.apply(params, L.mixture_tree(stacked, wi), None, o, e,
                                            config=CFG)[0])(obs, emb, w)
    for i in range(4):
        oi = jax.tree.map(lambda x, i=i: x[i], obs)
        ref = P.apply(params, L.aggregate_tree(stacked, w[i]), None, oi, emb[i], config=CFG)[0]
        np.testing.assert_allclose(out[i], ref, rtol=1e-4, atol=1e-4)


def test_batch_equals_per_sample_and_vmap(setup):
    params, _, _ = setup
    obs = jax.vmap(_obs)(jax.random.split(jax.random.key(3), 3))
    emb = jax.random.normal(jax.random.key(4), (3, 384))
    ad = _random_adapters(jax.random.key(5), CFG)
    out, aux = P.apply(params, ad, None, obs, emb, config=CFG)
    assert out.shape == (3, CFG.chunk, 5, CFG.num_bins) and aux["gates"].shape == (3, 2)
    assert aux["hidden_means"].shape == (3, 2, CFG.d_model) and aux["trace"].shape == (3, 4, 3)
    # The three ways differ only in float32 summation order (the kernels XLA picks per shape:
    # 1.6e-5 on logits of magnitude ~10 on one CPU), so the tolerance is 1e-4 as in the mixture
    # test above; a batching bug that mixed samples would differ by the spread between samples,
    # checked here to be far above it.
    tol = 1e-4
    assert float(jnp.max(jnp.abs(out[0] - out[1]))) > 100 * tol
    vm = jax.vmap(lambda o, e: P.apply(params, ad, None, o, e, config=CFG)[0])(obs, emb)
    np.testing.assert_allclose(vm, out, rtol=tol, atol=tol)
    for i in range(3):
        oi = jax.tree.map(lambda x, i=i: x[i], obs)
        np.testing.assert_allclose(out[i], P.apply(params, ad, None, oi, emb[i], config=CFG)[0],
                                   rtol=tol, atol=tol)


def test_gate_nets_per_sample_in_a_batch(setup):
    params, _, _ = setup
    obs = jax.vmap(_obs)(jax.random.split(jax.random.key(3), 4))
    emb = jax.random.normal(jax.random.key(4), (4, 384))
    ad = _random_adapters(jax.random.key(5), CFG)
    g = P.init_gate_nets(jax.random.key(6), CFG, inject_bias=0.0)
    g = P.GateNets(g.w * 200.0, g.b)
    out, aux = P.apply(params, ad, g, obs, emb, config=CFG)
    for i in range(4):  # each sample's output is the one-sample call with its own gates
        oi = jax.tree.map(lambda x, i=i: x[i], obs)
        ref, aux_i = P.apply(params, ad, g, oi, emb[i], config=CFG)
        np.testing.assert_array_equal(aux["gates"][i], aux_i["gates"])
        np.testing.assert_allclose(out[i], ref, rtol=1e-5, atol=1e-5)
    # Noise: one key for the batch, drawn per sample and layer.
    _, noisy = P.apply(params, ad, g.replace(w=g.w * 0), obs, emb, config=CFG, gate_noise=True,
                       gate_key=jax.random.key(7))
    assert noisy["gates"].shape == (4, 2) and len(np.unique(np.asarray(noisy["gates"]))) == 2


def test_object_slots_are_permutation_invariant_and_padding_is_ignored(setup):
    params, obs, emb = setup
    base = P.apply(params, None, None, obs, emb, config=CFG)[0]
    perm = jnp.array([2, 0, 1, 3, 4, 5, 6, 7])
    shuffled = {**obs, "objects": obs["objects"][perm], "mask": obs["mask"][perm]}
    np.testing.assert_allclose(P.apply(params, None, None, shuffled, emb, config=CFG)[0], base,
                               rtol=1e-5, atol=1e-5)
    junk = {**obs, "objects": obs["objects"].at[5:].set(7.0)}  # masked slots
    np.testing.assert_allclose(P.apply(params, None, None, junk, emb, config=CFG)[0], base,
                               rtol=1e-6, atol=1e-6)


def test_cutting_padding_slots_keeps_the_outputs(setup):
    # `obs.trim_slots` drops object slots that only pad (the training sets and the closed-loop
    # agent do): the outputs are those of the padded observation, with adapters and gates,
    # one sample or a batch; a cut through a real object changes them.
    params, obs, emb = setup  # 3 real objects of 8 slots
    ad = _random_adapters(jax.random.key(11), CFG)
    gates = P.init_gate_nets(jax.random.key(12), CFG, inject_bias=0.5)
    full, aux = P.apply(params, ad, gates, obs, emb, config=CFG)
    for n in (3, 4, 7):
        cut = P.obs_lib.trim_slots(obs, n)
        assert cut["objects"].shape == (n, P.obs_lib.OBJECT_DIM) and cut["mask"].shape == (n,)
        got, aux_n = P.apply(params, ad, gates, cut, emb, config=CFG)
        np.testing.assert_allclose(got, full, rtol=0, atol=1e-5)
        np.testing.assert_allclose(aux_n["hidden_means"], aux["hidden_means"], rtol=0, atol=1e-5)
        np.testing.assert_allclose(aux_n["gates"], aux["gates"], rtol=0, atol=1e-6)
    batch = jax.tree.map(lambda *x: jnp.stack(x), obs, _obs(jax.random.key(13), n_valid=2))
    embs = jnp.stack([emb, -emb])
    full_b = P.apply(params, ad, gates, batch, embs, config=CFG)[0]
    np.testing.assert_allclose(P.apply(params, ad, gates, P.obs_lib.trim_slots(batch, 3), embs,
                                       config=CFG)[0], full_b, rtol=0, atol=1e-5)
    np.testing.assert_allclose(full_b[0], full, rtol=0, atol=1e-5)
    assert np.abs(P.apply(params, ad, gates, P.obs_lib.trim_slots(obs, 2), emb,
                          config=CFG)[0] - full).max() > 1e-3
    with pytest.raises(ValueError, match="slots"):
        P.obs_lib.trim_slots(obs, 0)
    with pytest.raises(ValueError, match="slots"):
        P.apply(params, None, None, {**obs, "objects": obs["objects"][:0],
                                     "mask": obs["mask"][:0]}, emb, config=CFG)


def test_bad_shapes_are_rejected(setup):
    params, obs, emb = setup
    with pytest.raises(AssertionError):
        P.apply(params, None, None, obs, emb[:100], config=CFG)
    with pytest.raises(AssertionError):  # objects and mask disagree on the slots
        P.apply(params, None, None, {**obs, "mask": obs["mask"][:4]}, emb, config=CFG)
    with pytest.raises(ValueError, match="layers"):
        P.apply(params, P.init_adapters(jax.random.key(0), CFG)[:1], None, obs, emb, config=CFG)
    with pytest.raises(ValueError, match="divisible"):
        P.PolicyConfig(d_model=30, num_heads=4)


def test_discretize_and_decode_by_hand():
    # 256 bins of width 2/256 = 1/128: a ↦ floor((a + 1)·128), clipped to [0, 255].
    a = jnp.array([-1.0, -0.99, 0.0, 0.004, 0.5, 1.0, 3.0])
    np.testing.assert_array_equal(P.discretize(a), [0, 1, 128, 128, 192, 255, 255])
    c = P.bin_centres()
    np.testing.assert_allclose(c[jnp.array([0, 128, 255])], [-1 + 1 / 256, 1 / 256, 1 - 1 / 256])
    # decode ∘ discretize is within half a bin (1/256) of the (clipped) action; grip is ±1.
    x = jax.random.uniform(jax.random.key(0), (100, 5), minval=-1, maxval=1)
    back = P.decode(P.discretize(x))
    assert np.max(np.abs(back[:, :4] - x[:, :4])) <= 1 / 256 + 1e-7
    np.testing.assert_array_equal(back[:, 4], np.where(x[:, 4] >= 0, 1.0, -1.0))


def test_action_nll_uniform_logits_and_mask():
    # Uniform logits: −log p = log 256 for every token, whatever the targets and mask.
    logits = jnp.zeros((4, 5, 256))
    act = jax.random.uniform(jax.random.key(0), (4, 5), minval=-1, maxval=1)
    np.testing.assert_allclose(P.action_nll(logits, act, jnp.array([1, 1, 0, 0])), np.log(256),
                               rtol=1e-6)
    # Confident right answer on step 0 only, step 1 masked: loss is step 0's alone (≈ 0).
    tok = P.discretize(act)
    sharp = 50.0 * jax.nn.one_hot(tok, 256)
    mixed = sharp.at[1].set(0.0)
    assert float(P.action_nll(mixed, act, jnp.array([1, 0, 0, 0]))) < 1e-6
    np.testing.assert_allclose(P.action_nll(mixed, act, jnp.array([0, 1, 0, 0])), np.log(256),
                               rtol=1e-6)
    assert float(P.token_accuracy(sharp, act, jnp.ones(4))) == 1.0


def test_soft_labels_match_a_numpy_gaussian_histogram():
    from math import erf, sqrt

    nb, sigma = 16, 1.5
    a = np.array([-1.0, -0.93, -0.2, 0.0, 0.41, 0.999])
    edges = -1 + np.arange(nb + 1) * 2 / nb
    w = sigma * 2 / nb
    cdf = np.array([[0.5 * (1 + erf((e - x) / (w * sqrt(2)))) for e in edges] for x in a])
    cdf[:, 0], cdf[:, -1] = 0.0, 1.0  # the tails beyond ±1 belong to the end bins
    ref = np.diff(cdf, axis=1)
    got = P.soft_labels(jnp.asarray(a, jnp.float32), nb, sigma)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    np.testing.assert_allclose(got.sum(-1), 1.0, atol=1e-6)
    # σ = 0 is the one-hot of Eq. 4's token, and the loss then equals −log p of that token.
    np.testing.assert_array_equal(P.soft_labels(jnp.asarray(a), nb, 0.0),
                                  np.eye(nb)[np.asarray(P.discretize(jnp.asarray(a), nb))])
    logits = jax.random.normal(jax.random.key(3), (4, 5, nb))
    act = jax.random.uniform(jax.random.key(4), (4, 5), minval=-1, maxval=1)
    logp = np.asarray(jax.nn.log_softmax(logits, -1))
    tok = np.asarray(P.discretize(act, nb))
    hard = -np.take_along_axis(logp, tok[..., None], -1)[..., 0].mean()
    np.testing.assert_allclose(P.action_nll(logits, act, jnp.ones(4), sigma=0.0), hard, rtol=1e-5)
    q = np.asarray(P.soft_labels(act, nb, sigma))
    np.testing.assert_allclose(P.action_nll(logits, act, jnp.ones(4), sigma=sigma),
                               -(q * logp).sum(-1).mean(), rtol=1e-5)


def test_mean_decoding_is_the_expected_bin_centre():
    nb = 8
    logits = jax.random.normal(jax.random.key(5), (2, 5, nb))
    p = np.exp(np.asarray(logits)) / np.exp(np.asarray(logits)).sum(-1, keepdims=True)
    centres = -1 + (np.arange(nb) + 0.5) * 2 / nb
    ref = (p * centres).sum(-1)
    got = np.asarray(P.decode_logits(logits, "mean"))
    np.testing.assert_allclose(got[:, :4], ref[:, :4], atol=1e-6)
    np.testing.assert_array_equal(got[:, 4], np.where(ref[:, 4] > 0, 1.0, -1.0))
    np.testing.assert_array_equal(P.decode_logits(logits, "argmax"), P.greedy_actions(logits))
    with pytest.raises(ValueError, match="decode"):
        P.decode_logits(logits, "sample")


def test_local_decoding_averages_the_argmax_mode_only():
    # NumPy reference: softmax, then the probability-weighted centre of the bins within
    # LOCAL_WINDOW of the argmax (renormalised), the grip snapped by the sign.
    nb, w = 64, P.LOCAL_WINDOW
    logits = np.asarray(jax.random.normal(jax.random.key(7), (3, 2, 5, nb)))
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    centres = -1 + (np.arange(nb) + 0.5) * 2 / nb
    near = np.abs(np.arange(nb) - logits.argmax(-1)[..., None]) <= w
    ref = (p * near * centres).sum(-1) / (p * near).sum(-1)
    got = np.asarray(P.decode_logits(jnp.asarray(logits), "local"))
    np.testing.assert_allclose(got[..., :4], ref[..., :4], atol=1e-6)
    np.testing.assert_array_equal(got[..., 4], np.where(ref[..., 4] > 0, 1.0, -1.0))

    # Two equal-width modes, the right one taller: the mean lands between them, "local" at
    # the taller mode's centre (by symmetry: bin 48's centre), "argmax" on its peak bin.
    x = np.full((nb,), -30.0)
    x[14:19] = [0.0, 1.0, 2.0, 1.0, 0.0]  # mode at bin 16
    x[46:51] = [0.5, 1.5, 2.5, 1.5, 0.5]  # mode at bin 48
    lg = jnp.asarray(np.broadcast_to(x, (5, nb)))
    assert abs(float(P.decode_logits(lg, "local")[0]) - centres[48]) < 1e-6
    assert abs(float(P.decode_logits(lg, "argmax")[0]) - centres[48]) < 1e-6
    mean = float(P.decode_logits(lg, "mean")[0])
    assert centres[16] + 0.1 < mean < centres[48] - 0.1
    with pytest.raises(ValueError, match="decode"):
        P.PolicyConfig(decode="median")

    # "hybrid": the arm's dimensions from the local mode, the grip from the full mean. Grip
    # logits with a sharp opening peak at bin 0 and a larger closing mass spread over 40 bins
    # near +1: the argmax opens, the full mean closes.
    g = np.full((nb,), -30.0)
    g[0] = 2.0
    g[24:64] = 0.0  # 40·e^0 = 40 against e^2 ≈ 7.4
    lg2 = np.array(np.broadcast_to(x, (5, nb)))
    lg2[4] = g
    lg2 = jnp.asarray(lg2)
    assert float(P.decode_logits(lg2, "local")[4]) == -1.0
    assert float(P.decode_logits(lg2, "mean")[4]) == 1.0
    hyb = np.asarray(P.decode_logits(lg2, "hybrid"))
    assert hyb[4] == 1.0
    np.testing.assert_array_equal(hyb[:4], np.asarray(P.decode_logits(lg2, "local"))[:4])


def test_flops_count_matches_a_hand_count_for_tiny():
    # tiny: d 32, mlp 64, 14 tokens, 2 layers, chunk 4, 32 bins; proprio 11 (tasks.obs).
    d, m, t = 32, 64, 14
    # text (token + object modulation), proprio (11), object slots (56)
    embed = 2 * (2 * 384 * d + 11 * d + 8 * 56 * d)
    layer = 2 * t * (4 * d * d + 2 * d * m) + 4 * t * t * d
    # the last layer: keys and values of the 14 tokens, the rest for the 4 action queries
    last = 2 * t * 2 * d * d + 2 * 4 * (2 * d * d + 2 * d * m) + 4 * 4 * t * d
    head = 2 * 4 * d * (5 * 32 + 3)
    assert P.flops_per_sample(CFG) == embed + layer + last + head
    lora = 2 * 8 * (t * 2 * 2 * d + 4 * 2 * 2 * d + 4 * 2 * (d + m))  # rank 8, last layer
    assert P.flops_per_sample(CFG, 8) - P.flops_per_sample(CFG) == (
        2 * 8 * t * (4 * 2 * d + 2 * (d + m)) + lora + 2 * 4 * 8 * (d + 5 * 32))


# ----- the closed-loop agent (without MJX: a stand-in state with `obs`) ----------------------
class _State:
    def __init__(self, obs):
        self.obs = obs


def test_agent_executes_chunks_with_the_chosen_replanning(setup):
    from sc_jax import agent

    params, _, emb = setup
    obs = [_obs(jax.random.key(30 + i)) for i in range(5)]
    ap = agent.agent_params(params, _random_adapters(jax.random.key(4), CFG))
    ctx = {"instruction": emb}
    plans = [P.decode_logits(P.apply(params, ap["adapters"], None, o, emb, config=CFG)[0],
                             CFG.decode)
             for o in obs]
    for every in (1, 2, 4):
        pol = agent.make_agent(CFG, every)
        assert agent.make_agent(CFG, every) is pol  # cached: one compiled rollout per skill
        assert agent.make_agent(CFG, every, ensemble=None) is pol
        carry = pol.init(ap, ctx, _State(obs[0]))
        for t in range(5):
            a, carry = pol.apply(ap, ctx, carry, _State(obs[t]), jax.random.key(0))
            start = t - t % every  # the step whose observation planned this action
            np.testing.assert_allclose(a, plans[start][t - start], atol=1e-5)
    with pytest.raises(ValueError, match="replan_every"):
        agent.make_agent(CFG, CFG.chunk + 1)


def test_agent_temporal_ensembling_is_the_weighted_mean_of_overlapping_predictions(setup):
    from sc_jax import agent

    params, _, emb = setup
    z = CFG.chunk
    obs = [_obs(jax.random.key(50 + i)) for i in range(z + 3)]
    ap = agent.agent_params(params, _random_adapters(jax.random.key(6), CFG))
    ctx = {"instruction": emb}
    plans = [np.asarray(P.decode_logits(P.apply(params, ap["adapters"], None, o, emb,
                                                config=CFG)[0], CFG.decode)) for o in obs]
    for m in (0.0, -0.5, 0.7):
        pol = agent.make_agent(CFG, 1, ensemble=m)
        assert agent.make_agent(CFG, 1, ensemble=m) is pol  # cached like the default
        carry = pol.init(ap, ctx, _State(obs[0]))
        for t in range(len(obs)):
            a, carry = pol.apply(ap, ctx, carry, _State(obs[t]), jax.random.key(0))
            # By hand: the chunk planned j steps ago predicted step t in its row j.
            ages = range(min(t, z - 1) + 1)
            w = np.array([np.exp(m * j) for j in ages])
            want = sum(wj * plans[t - j][j] for wj, j in zip(w, ages, strict=True)) / w.sum()
            np.testing.assert_allclose(a, want, atol=1e-5)
    with pytest.raises(ValueError, match="replan_every must be 1"):
        agent.make_agent(CFG, 2, ensemble=0.0)
    with pytest.raises(ValueError, match="finite"):
        agent.make_agent(CFG, 1, ensemble=float("nan"))


def test_agent_context_selects_mixture_weights_and_top1_gates(setup):
    from sc_jax import agent

    params, obs, emb = setup
    skills = [_random_adapters(jax.random.key(40 + t), CFG) for t in range(3)]
    gates = jnp.array([[1.0, 1.0], [0.0, 1.0], [0.0, 0.0]])  # per skill, per layer
    ap = agent.agent_params(params, L.stack(skills), gates)
    w = jnp.array([0.2, 0.5, 0.3])
    ad, g = agent.resolve(ap, {"instruction": emb, "weights": w, "skill": jnp.asarray(1)})
    np.testing.assert_array_equal(g, gates[1])
    out = P.apply(params, ad, g, obs, emb, config=CFG)[0]
    ref = P.apply(params, L.aggregate_tree(L.stack(skills), w), gates[1], obs, emb, config=CFG)[0]
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)


def test_primitive_instructions_are_disjoint_from_every_skill():
    from tasks import primitives as prim

    prim.check_disjoint()  # raises on a shared phrasing
    skills, _ = prim.skill_phrasings()
    assert skills, "no skill phrasings found to compare against"
    assert not prim.primitive_phrasings() & set(skills)
    import tasks

    ids = [p.skill_id for p in prim.PRIMITIVES]
    assert len(set(ids)) == 6 and not set(ids) & {s.skill_id for s in tasks.SKILLS}
    assert {p.embodiment for p in prim.PRIMITIVES} == {"franka", "ur5"}
    for p in prim.PRIMITIVES:
        assert len(p.cls.variations) == len(p.cls.tasks) >= 10
    with pytest.raises(KeyError, match="unknown primitive"):
        prim.make_primitive("P9")
