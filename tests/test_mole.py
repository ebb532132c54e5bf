"""The mixture-of-LoRA-experts baselines (SPEC §8, `sc_jax.methods.mole`, `lora.Routed`)
against independent NumPy computations: the router (dense softmax and renormalised top-k), the
routed map with own and shared A, the four layouts, the policy plumbing, learning and the
knowledge base round trip. Synthetic data on a tiny random base: the arithmetic, not how well
they learn."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sdlora import tiny_stage_setup

import train as train_mod
from sc_jax import knowledge, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods import MoLE, mole
from tasks import obs as obs_lib


def _np_route(x, router, top_k):
    logits = x.astype(np.float64) @ router.astype(np.float64)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    if top_k and top_k < p.shape[-1]:
        out = np.zeros_like(p)
        for i, row in enumerate(p):
            keep = np.argsort(-row, kind="stable")[:top_k]
            out[i, keep] = row[keep] / row[keep].sum()
        p = out
    return p


@pytest.mark.parametrize("top_k", [0, 1, 2, 5])
def test_router_is_the_softmax_or_its_renormalised_top_k(top_k):
    rng = np.random.default_rng(top_k)
    x = rng.normal(size=(7, 6)).astype(np.float32)
    router = rng.normal(size=(6, 5)).astype(np.float32)
    got = np.asarray(lora_lib.route(jnp.asarray(x), jnp.asarray(router), top_k))
    np.testing.assert_allclose(got, _np_route(x, router, top_k), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.sum(-1), 1.0, rtol=1e-6)
    if top_k and top_k < 5:
        assert np.all((got > 0).sum(-1) == top_k)


@pytest.mark.parametrize("shared_a", [False, True])
@pytest.mark.parametrize("top_k", [0, 2])
def test_routed_map_is_the_router_weighted_sum_of_expert_updates(shared_a, top_k):
    rng = np.random.default_rng(3)
    n, r, d_in, d_out, rows = 4, 3, 6, 5, 9
    a = rng.normal(size=(r, d_in) if shared_a else (n, r, d_in)).astype(np.float32)
    b = rng.normal(size=(n, d_out, r)).astype(np.float32)
    router = rng.normal(size=(d_in, n)).astype(np.float32)
    kernel = rng.normal(size=(d_in, d_out)).astype(np.float32)
    x = rng.normal(size=(rows, d_in)).astype(np.float32)
    scale, gate = 2.0, 0.5
    ad = lora_lib.Routed(jnp.asarray(a), jnp.asarray(b), jnp.asarray(router), top_k=top_k)
    got = np.asarray(lora_lib.apply(jnp.asarray(x), jnp.asarray(kernel), ad, scale, gate))
    g = _np_route(x, router, top_k)
    want = x.astype(np.float64) @ kernel
    for i in range(n):
        a_i = (a if shared_a else a[i]).astype(np.float64)
        want += scale * gate * g[:, i:i + 1] * (x @ (b[i].astype(np.float64) @ a_i).T)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
    assert ad.experts == n and ad.shared_a == shared_a


def test_the_four_layouts_and_a_fresh_mixture_is_the_base_model():
    pc = policy_lib.PRESETS["tiny"]  # 2 layers
    table = mole.variants(pc.num_layers)
    assert set(table) == set(mole.VARIANTS) == {"dense_mole", "sparse_mole", "mola", "hydralora"}
    assert mole.by_depth_quarter(4) == (2, 4, 6, 8)
    assert mole.by_depth_quarter(8) == (2, 2, 4, 4, 6, 6, 8, 8)
    assert mole.by_depth_quarter(2) == (2, 6)
    params = policy_lib.init_params(jax.random.key(0), pc)
    rng = np.random.default_rng(0)
    mask = (np.arange(4) < 3).astype(np.float32)[None].repeat(5, 0)
    obs = {"proprio": jnp.asarray(rng.normal(size=(5, obs_lib.PROPRIO_DIM)), jnp.float32),
           "objects": jnp.asarray(rng.normal(size=(5, 4, obs_lib.OBJECT_DIM)), jnp.float32),
           "mask": jnp.asarray(mask)}
    instr = jnp.asarray(rng.normal(size=(5, pc.text_dim)), jnp.float32)
    ref, _ = policy_lib.apply(params, None, None, obs, instr, config=pc)
    for layout in table.values():
        tree = mole.init_routed_adapters(jax.random.key(1), pc, layout)
        per = layout.per_layer(pc.num_layers)
        for l, layer in enumerate(tree):
            assert set(layer) == set(policy_lib.ADAPTED) | ({policy_lib.HEAD} if l == 1 else set())
            for key, ad in layer.items():
                d_in, d_out = (pc.head_shape if key == policy_lib.HEAD
                               else pc.adapted_shapes()[key])
                assert ad.B.shape == (per[l], d_out, pc.lora_rank)
                assert ad.A.shape == ((pc.lora_rank, d_in) if layout.shared_a
                                      else (per[l], pc.lora_rank, d_in))
                assert ad.router.shape == (d_in, per[l])
                assert ad.top_k == min(layout.top_k, per[l])
                assert not np.any(np.asarray(ad.B))
        got, _ = policy_lib.apply(params, tree, None, obs, instr, config=pc)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    assert table["mola"].per_layer(2) == (2, 6) and table["sparse_mole"].top_k == 2
    with pytest.raises(ValueError, match="top_k"):
        lora_lib.init_routed(jax.random.key(0), 4, 4, 2, experts=2, top_k=3)


def test_identical_experts_act_as_their_one_lora_in_the_policy():
    """With every expert a copy of one LoRA the router weights sum to 1, so each map's update
    is that LoRA's whatever the routing: the policy's output must be the plain LoRA's — every
    adapted map (head included) goes through the routed path."""
    pc = policy_lib.PRESETS["tiny"]
    params = policy_lib.init_params(jax.random.key(0), pc)
    plain = jax.tree.map(lambda x: x + 0.05, policy_lib.init_adapters(jax.random.key(1), pc))
    keys = iter(jax.random.split(jax.random.key(2), 64))

    def routed(l, n=3, top_k=2):
        router = jax.random.normal(next(keys), (l.A.shape[1], n))
        return lora_lib.Routed(jnp.stack([l.A] * n), jnp.stack([l.B] * n), router, top_k)

    tree = jax.tree.map(routed, plain, is_leaf=lambda x: isinstance(x, lora_lib.LoRA))
    shared = jax.tree.map(lambda l: lora_lib.Routed(l.A, jnp.stack([l.B] * 4),
                                                    jnp.ones((l.A.shape[1], 4))),
                          plain, is_leaf=lambda x: isinstance(x, lora_lib.LoRA))
    rng = np.random.default_rng(1)
    obs = {"proprio": jnp.asarray(rng.normal(size=(4, obs_lib.PROPRIO_DIM)), jnp.float32),
           "objects": jnp.asarray(rng.normal(size=(4, 2, obs_lib.OBJECT_DIM)), jnp.float32),
           "mask": jnp.ones((4, 2))}
    instr = jnp.asarray(rng.normal(size=(4, pc.text_dim)), jnp.float32)
    want, _ = policy_lib.apply(params, plain, None, obs, instr, config=pc)
    base_out, _ = policy_lib.apply(params, None, None, obs, instr, config=pc)
    assert np.abs(np.asarray(want) - np.asarray(base_out)).max() > 1e-3  # the LoRA acts
    for t in (tree, shared):
        got, _ = policy_lib.apply(params, t, None, obs, instr, config=pc)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def learned():
    pc, params, encoder, data, tc = tiny_stage_setup(("S13", "S1"))
    cfg = dataclasses.replace(train_mod.presets()["tiny"][1], train=tc, progress=False)
    m = train_mod.make_method("sparse_mole", cfg, params, pc, encoder)
    first = m.learn(0, data["S13"], train_mod.stage_key(cfg, "sparse_mole", 0))
    after_first = jax.tree.map(np.asarray, m.adapters)
    second = m.learn(1, data["S1"], train_mod.stage_key(cfg, "sparse_mole", 1))
    return pc, params, encoder, cfg, data, m, (first, second), after_first


def test_learning_fine_tunes_one_routed_mixture_through_the_stream(learned):
    pc, params, _, cfg, data, m, (first, second), after_first = learned
    assert isinstance(m, MoLE) and m.name == "sparse_mole" and len(m.kb) == 2
    assert m.describe()["mole"] == {"experts": [16, 16], "top_k": 2, "shared_a": False}
    # Seq-FT's: the second stage starts from the first's mixture and changes it (router too)
    leaves = jax.tree.leaves(m.adapters, is_leaf=lambda x: isinstance(x, lora_lib.Routed))
    assert all(isinstance(x, lora_lib.Routed) and x.top_k == 2 for x in leaves)
    for a, b in zip(jax.tree.leaves(after_first), jax.tree.leaves(m.adapters), strict=True):
        assert a.shape == b.shape and not np.array_equal(a, np.asarray(b))
    # Learning lowers the NLL of the skill just learned below the fresh (= base) mixture's
    ev = training.make_evaluate(training.bc_loss(pc))
    fresh = mole.init_routed_adapters(jax.random.key(0), pc, m.mole)
    before = float(ev(fresh, params, data["S1"].samples, jax.random.key(0))["nll"])
    after = float(ev(m.adapters, params, data["S1"].samples, jax.random.key(0))["nll"])
    assert after < before - 0.05
    assert m.agent_params()["adapters"] is m.adapters and m.agent_params()["gates"] is None


def test_save_and_load_restore_the_same_mixture(learned, tmp_path):
    pc, params, encoder, cfg, _, m, _, _ = learned
    m.save(tmp_path / "kb")
    back = train_mod.make_method("sparse_mole", cfg, params, pc, encoder)
    back.load(tmp_path / "kb")
    assert len(back.kb) == 2
    got = jax.tree.leaves(back.adapters, is_leaf=lambda x: isinstance(x, lora_lib.Routed))
    want = jax.tree.leaves(m.adapters, is_leaf=lambda x: isinstance(x, lora_lib.Routed))
    for a, b in zip(got, want, strict=True):
        assert isinstance(a, lora_lib.Routed) and a.top_k == b.top_k
        for f in ("A", "B", "router"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    # Another method cannot load it (HydraLoRA's shapes differ, Dense MoLE's top-k only): the
    # manifest names the method, and a knowledge base of this name but another layout is
    # refused too.
    with pytest.raises(knowledge.KnowledgeError, match="of method 'sparse_mole', not of "
                                                       "'hydralora'"):
        train_mod.make_method("hydralora", cfg, params, pc, encoder).load(tmp_path / "kb")
    with pytest.raises(knowledge.KnowledgeError, match="of method 'sparse_mole', not of "
                                                       "'dense_mole'"):
        train_mod.make_method("dense_mole", cfg, params, pc, encoder).load(tmp_path / "kb")
    version, raw = knowledge.read_manifest(tmp_path / "kb")
    raw["config"]["mole"]["top_k"] = 0
    (version / knowledge.MANIFEST).write_text(json.dumps(raw))
    with pytest.raises(knowledge.KnowledgeError, match="of 'sparse_mole'.*top_k': 0.*not of "
                                                       "'sparse_mole'"):
        train_mod.make_method("sparse_mole", cfg, params, pc, encoder).load(tmp_path / "kb")
    with pytest.raises(ValueError, match="unknown MoLE variant"):
        MoLE(pc, params, cfg.train, encoder, variant="moe")
