"""The skill knowledge base: round trip, atomic versions, corruption and base-model checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc_jax import knowledge as K
from sc_jax import lora as L
from sc_jax import subspace as S


def _entry(i, rng, d=16):
    adapters = {"layer_0": {"q": L.LoRA(jnp.asarray(rng.standard_normal((2, 6)), jnp.float32),
                                        jnp.asarray(rng.standard_normal((5, 2)), jnp.float32))},
                "layer_1": {"o": L.LoRA(jnp.asarray(rng.standard_normal((2, 5)), jnp.float32),
                                        jnp.asarray(rng.standard_normal((6, 2)), jnp.float32))}}
    gates = {"w": jnp.asarray(rng.standard_normal((2, 6, 2)), jnp.float32),
             "b": jnp.zeros((2, 2))}
    centre = np.zeros(d)
    centre[i] = 1.0
    x = centre + 0.05 * rng.standard_normal((8, d))
    v = np.asarray(S.skill_subspace(jnp.asarray(x, jnp.float32), r_s=4))
    return K.SkillEntry(f"S{i + 1}", f"skill-{i}", "franka", adapters, gates, v,
                        [f"do thing {i} {j}" for j in range(3)], {"demos": 10 + i})


@pytest.fixture
def kb():
    rng = np.random.default_rng(0)
    kb = K.KnowledgeBase("base123", {"rank": 2})
    for i in range(3):
        kb.add(_entry(i, rng))
    return kb


def _templates(kb):
    return kb.entries[0].adapters, kb.entries[0].gates


def test_round_trip_restores_everything(tmp_path, kb):
    kb.save(tmp_path)
    back = K.KnowledgeBase.load(tmp_path, *_templates(kb), base_hash="base123")
    assert back.skill_ids == kb.skill_ids and back.config == {"rank": 2}
    for a, b in zip(kb.entries, back.entries, strict=True):
        for x, y in zip(jax.tree.leaves(a.adapters), jax.tree.leaves(b.adapters), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        np.testing.assert_array_equal(a.subspace, b.subspace)
        assert a.instructions == b.instructions and a.meta == b.meta
    assert isinstance(back.entries[0].adapters["layer_0"]["q"], L.LoRA)


def test_method_state_round_trips_and_its_absence_fails_clearly(tmp_path, kb):
    """An entry's optional `state` (a method's own arrays, e.g. EWC's Fisher) is saved beside
    its adapters and restored given a template; without a template it loads as None; asking
    for it from a knowledge base saved without one is a clear `KnowledgeError`."""
    kb.save(tmp_path / "plain")
    rng = np.random.default_rng(5)
    for e in kb.entries:
        e.state = jax.tree.map(lambda x: jnp.asarray(rng.random(x.shape), jnp.float32),
                               e.adapters)
    kb.save(tmp_path / "with")
    template = kb.entries[0].adapters
    back = K.KnowledgeBase.load(tmp_path / "with", *_templates(kb), state_template=template)
    for a, b in zip(kb.entries, back.entries, strict=True):
        for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert isinstance(back.entries[1].state["layer_0"]["q"], L.LoRA)
    assert all(e.state is None for e in K.KnowledgeBase.load(tmp_path / "with",
                                                             *_templates(kb)).entries)
    with pytest.raises(K.KnowledgeError, match="no method state"):
        K.KnowledgeBase.load(tmp_path / "plain", *_templates(kb), state_template=template)


def test_each_save_is_a_new_version_and_latest_moves(tmp_path, kb):
    kb.save(tmp_path)
    kb.add(_entry(3, np.random.default_rng(1)))
    kb.save(tmp_path)
    assert K.versions(tmp_path) == ["v0001", "v0002"]
    assert len(K.KnowledgeBase.load(tmp_path, *_templates(kb))) == 4
    assert len(K.KnowledgeBase.load(tmp_path, *_templates(kb), version="v0001")) == 3


def test_crash_mid_save_keeps_previous_version(tmp_path, kb, monkeypatch):
    kb.save(tmp_path)
    kb.add(_entry(3, np.random.default_rng(1)))
    calls = {"n": 0}
    real = K.save_file

    def failing(arrays, path):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        return real(arrays, path)

    monkeypatch.setattr(K, "save_file", failing)
    with pytest.raises(OSError, match="simulated"):
        kb.save(tmp_path)
    assert K.versions(tmp_path) == ["v0001"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".v")]  # no temp left
    assert len(K.KnowledgeBase.load(tmp_path, *_templates(kb))) == 3


def test_corrupt_file_and_other_base_fail_clearly(tmp_path, kb):
    path = kb.save(tmp_path)
    with pytest.raises(K.KnowledgeError, match="another base|not on the given base"):
        K.KnowledgeBase.load(tmp_path, *_templates(kb), base_hash="other")
    f = path / "skill_01.safetensors"
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0x55
    f.write_bytes(bytes(raw))
    with pytest.raises(K.KnowledgeError, match="checksum"):
        K.KnowledgeBase.load(tmp_path, *_templates(kb))
    with pytest.raises(K.KnowledgeError, match="no knowledge base"):
        K.KnowledgeBase.load(tmp_path / "nowhere", *_templates(kb))


def test_another_methods_knowledge_base_fails_clearly(tmp_path, kb):
    """Seq-FT, LwF and EWC store adapters of the same shapes: the method named in the config
    is what tells their knowledge bases apart. One without a method name (the fixture's, or
    one written before the name was stored) loads for any method."""
    kb.save(tmp_path / "unnamed")
    assert len(K.KnowledgeBase.load(tmp_path / "unnamed", *_templates(kb), method="lwf")) == 3
    named = K.KnowledgeBase("base123", {"method": "seqft", "rank": 2}, kb.entries)
    named.save(tmp_path / "seqft")
    back = K.KnowledgeBase.load(tmp_path / "seqft", *_templates(kb), method="seqft")
    assert back.config["method"] == "seqft" and len(back) == 3
    assert len(K.KnowledgeBase.load(tmp_path / "seqft", *_templates(kb))) == 3  # no check
    with pytest.raises(K.KnowledgeError, match="of method 'seqft', not of 'lwf'"):
        K.KnowledgeBase.load(tmp_path / "seqft", *_templates(kb), method="lwf")


def test_wrong_template_shape_fails_clearly(tmp_path, kb):
    kb.save(tmp_path)
    bad = {"layer_0": {"q": L.LoRA(jnp.zeros((3, 6)), jnp.zeros((5, 3)))},
           "layer_1": kb.entries[0].adapters["layer_1"]}
    with pytest.raises(K.KnowledgeError, match="shape"):
        K.KnowledgeBase.load(tmp_path, bad, kb.entries[0].gates)


def test_route_prefers_own_skill_and_aggregate_matches_dense(kb):
    rng = np.random.default_rng(2)
    for i in range(3):
        q = np.zeros(16)
        q[i] = 1.0
        q += 0.05 * rng.standard_normal(16)
        w = np.asarray(kb.route(jnp.asarray(q, jnp.float32)))
        assert np.argmax(w) == i and abs(w.sum() - 1) < 1e-5
    w = jnp.array([0.2, 0.5, 0.3])
    agg = kb.aggregate(w)["layer_0"]["q"]
    dense = sum(float(w[i]) * np.asarray(L.delta(kb.entries[i].adapters["layer_0"]["q"]))
                for i in range(3))
    np.testing.assert_allclose(np.asarray(L.delta(agg)), dense, rtol=1e-5, atol=1e-5)
    assert isinstance(kb.mixture(w)["layer_1"]["o"], L.Mixture)
    w2 = np.asarray(kb.route(jnp.ones(16), upto=2))
    assert w2.shape == (2,)


def test_add_rejects_duplicates_and_mismatched_structure(kb):
    with pytest.raises(ValueError, match="already"):
        kb.add(_entry(0, np.random.default_rng(3)))
    e = _entry(5, np.random.default_rng(3))
    e.adapters = {"layer_0": e.adapters["layer_0"]}
    with pytest.raises(ValueError, match="structure"):
        kb.add(e)


def test_tree_hash_changes_with_any_value():
    t = {"a": jnp.ones(3), "b": {"c": jnp.zeros((2, 2))}}
    h = K.tree_hash(t)
    assert h == K.tree_hash({"a": jnp.ones(3), "b": {"c": jnp.zeros((2, 2))}})
    assert h != K.tree_hash({"a": jnp.ones(3).at[1].set(2.0), "b": {"c": jnp.zeros((2, 2))}})
