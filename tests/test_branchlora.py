"""BranchLoRA (SPEC §8, `sc_jax.methods.branchlora`): the frozen branches and A, the per-skill
routers, the freezing rule, the task selector against NumPy, the agent's router selection and
the knowledge base round trip. Synthetic stage data on a tiny random base (test_sdlora's)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sdlora import tiny_stage_setup

import train as train_mod
from sc_jax import agent, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods import BranchLoRA, base
from sc_jax.methods import branchlora as bl
from tasks import obs as obs_lib

SKILLS = ("S13", "S1")


def _routed(tree):
    return jax.tree.leaves(tree, is_leaf=lambda x: isinstance(x, lora_lib.Routed))


@pytest.fixture(scope="module")
def setup():
    pc, params, encoder, data, tc = tiny_stage_setup(SKILLS)
    tc = dataclasses.replace(tc, ema=0.9)  # the `demo` preset's weight EMA on
    cfg = dataclasses.replace(train_mod.presets()["tiny"][1], train=tc, progress=False)
    m = train_mod.make_method("branchlora", cfg, params, pc, encoder)
    init = [jax.tree.map(np.asarray, l) for l in _routed(m.fresh_adapters(
        jax.random.split(train_mod.stage_key(cfg, "branchlora", 0), 3)[0]))]
    m.learn(0, data["S13"], train_mod.stage_key(cfg, "branchlora", 0))
    after0 = [jax.tree.map(np.asarray, l) for l in _routed(m.adapters)]
    masks0 = [np.asarray(x) for x in jax.tree.leaves(m.masks)]
    m.learn(1, data["S1"], train_mod.stage_key(cfg, "branchlora", 1))
    return pc, params, encoder, cfg, data, m, init, after0, masks0


def test_stage_one_trains_a_and_freezes_the_branch_it_changed_most(setup):
    *_, m, init, after0, masks0 = setup
    assert isinstance(m, BranchLoRA) and len(m.kb) == 2
    for l0, l1, mask in zip(init, after0, masks0, strict=True):
        assert l1.router.shape == (bl.T_MAX,) + l0.router.shape[1:] and l1.top_k == bl.TOP_K
        assert not np.array_equal(l0.A, l1.A)  # stage 0 trains the shared A
        assert not np.array_equal(l0.router[0], l1.router[0])  # and its own router
        np.testing.assert_array_equal(l0.router[1:], l1.router[1:])  # the others untouched
        # B starts at zero: ΔB is B; the frozen branch is the one of largest ‖B_i‖_F (NumPy)
        norms = np.linalg.norm(l1.B.reshape(l1.B.shape[0], -1), axis=1)
        want = np.zeros(bl.BRANCHES)
        want[np.argmax(norms)] = 1.0
        np.testing.assert_array_equal(mask, want)


def test_later_stages_keep_a_the_frozen_branches_and_the_old_routers(setup):
    *_, m, _, after0, masks0 = setup
    after1 = [jax.tree.map(np.asarray, l) for l in _routed(m.adapters)]
    masks1 = [np.asarray(x) for x in jax.tree.leaves(m.masks)]
    changed = 0
    for l0, l1, k0, k1 in zip(after0, after1, masks0, masks1, strict=True):
        np.testing.assert_array_equal(l0.A, l1.A)
        np.testing.assert_array_equal(l0.router[0], l1.router[0])
        np.testing.assert_array_equal(l0.B[k0 > 0], l1.B[k0 > 0])  # frozen: bit for bit
        assert not np.array_equal(l0.router[1], l1.router[1])
        changed += int(not np.array_equal(l0.B[k0 == 0], l1.B[k0 == 0]))
        # one more frozen branch: the free one stage 1 changed most
        assert k1.sum() == 2 and np.all(k1 >= k0)
        delta = np.linalg.norm((l1.B - l0.B).reshape(l1.B.shape[0], -1), axis=1)
        delta[k0 > 0] = -1.0
        assert k1[np.argmax(delta)] == 1.0
    assert changed > 0
    assert m.kb.entries[1].meta["frozen_branches"] == {"min": 2, "max": 2}


def test_frozen_branches_take_no_gradient(setup):
    pc, params, _, _, data, m, *_ = setup
    tree = m.adapters
    leaves = _routed(tree)
    masks = jax.tree.map(lambda l: jnp.zeros((bl.BRANCHES,)).at[3].set(1.0), tree,
                         is_leaf=lambda x: isinstance(x, lora_lib.Routed))
    part = {f: jax.tree.map(lambda l, f=f: getattr(l, f), tree,
                            is_leaf=lambda x: isinstance(x, lora_lib.Routed)) for f in "AB"}
    routers = jax.tree.map(lambda l: l.router[1], tree,
                           is_leaf=lambda x: isinstance(x, lora_lib.Routed))
    batch = training.gather(data["S1"].samples, jnp.arange(32))
    grads = jax.grad(lambda t: bl.branch_loss(pc)(t, {"base": params, "mask": masks,
                                                      "A": part["A"]}, batch, None)[0])(
        {"B": part["B"], "router": routers})
    g_b = jax.tree.leaves(grads["B"])
    assert len(g_b) == len(leaves)
    assert all(not np.any(np.asarray(g)[3]) for g in g_b)
    assert any(np.any(np.asarray(g)[np.arange(bl.BRANCHES) != 3]) for g in g_b)


def test_the_task_selector_picks_the_nearest_prototype(setup):
    pc, _, encoder, _, data, m, *_ = setup
    protos = m.prototypes()
    for t, e in enumerate(m.kb.entries):
        x = np.asarray(base.instruction_embeddings(encoder, e.embodiment, e.instructions),
                       np.float64)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        want = x.mean(0) / np.linalg.norm(x.mean(0))
        np.testing.assert_allclose(protos[t], want, rtol=1e-5, atol=1e-6)
        # a learned skill's own phrasings select its router
        assert np.all(m.select(np.asarray(base.instruction_embeddings(
            encoder, e.embodiment, e.instructions))) == t)
    q = np.random.default_rng(0).normal(size=(5, protos.shape[1]))
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_array_equal(m.select(q), np.argmax(qn @ protos.T, axis=1))
    assert np.all(m.select(q, upto=1) == 0)


def test_the_agent_acts_with_the_selected_skills_router(setup):
    pc, params, _, _, _, m, *_ = setup
    p = m.agent_params()
    rng = np.random.default_rng(2)
    obs = {"proprio": jnp.asarray(rng.normal(size=(3, obs_lib.PROPRIO_DIM)), jnp.float32),
           "objects": jnp.asarray(rng.normal(size=(3, 2, obs_lib.OBJECT_DIM)), jnp.float32),
           "mask": jnp.ones((3, 2))}
    instr = jnp.asarray(rng.normal(size=(3, pc.text_dim)), jnp.float32)
    outs = []
    for skill in (0, 1):
        adapters, gates = agent.resolve(p, {"skill": jnp.asarray(skill)})
        assert gates is None
        for got, full in zip(_routed(adapters), _routed(p["adapters"]), strict=True):
            np.testing.assert_array_equal(np.asarray(got.router), np.asarray(full.router[skill]))
        hand = jax.tree.map(lambda l, s=skill: lora_lib.Routed(l.A, l.B, l.router[s], l.top_k),
                            p["adapters"], is_leaf=lambda x: isinstance(x, lora_lib.Routed))
        a, _ = policy_lib.apply(params, adapters, None, obs, instr, config=pc)
        b, _ = policy_lib.apply(params, hand, None, obs, instr, config=pc)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        outs.append(np.asarray(a))
    assert np.abs(outs[0] - outs[1]).max() > 0  # the two routers give two models


def test_save_and_load_restore_the_mixture_and_the_masks(setup, tmp_path):
    pc, params, encoder, cfg, _, m, *_ = setup
    m.save(tmp_path / "kb")
    back = train_mod.make_method("branchlora", cfg, params, pc, encoder)
    back.load(tmp_path / "kb")
    for a, b in zip(jax.tree.leaves(back.adapters), jax.tree.leaves(m.adapters), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(back.masks), jax.tree.leaves(m.masks), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(back.prototypes(), m.prototypes())
    with pytest.raises(ValueError, match="stages go in order"):
        back.learn(5, None, jax.random.key(0))
