"""SD-LoRA + SkSA (SPEC §8, `sc_jax.methods.sdlora`) against independent NumPy computations.

Synthetic stage data (random observations and actions, the real phrasings and encoder) on a
tiny random base: what is tested is the method's arithmetic — the normalised directions, the
stage model, the frozen earlier skills, the learned magnitudes and the per-map weights that
give each skill its own model in the agent — not how well it learns.
"""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tasks
import train as train_mod
from sc_jax import agent, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods import SDLoRA, SkillsCrafterConfig, base
from sc_jax.methods.sdlora import ALPHA_INIT, map_norms, normalised, sdlora_loss
from sc_jax.text import TextEncoder
from tasks import obs as obs_lib

SKILLS = ("S13", "S1")


def _stage_data(skill: str, encoder, pc, rows: int = 96, seed: int = 0) -> base.StageData:
    env = tasks.make(skill)
    rng = np.random.default_rng(seed)
    phrasings = [p for v in env.variations for p in v.train]
    texts = [f"{p}" for p in phrasings[:4]]
    mask = np.zeros((rows, obs_lib.MAX_OBJECTS), np.float32)
    mask[:, :3] = 1
    host = {
        "proprio": rng.normal(size=(rows, obs_lib.PROPRIO_DIM)).astype(np.float32),
        "objects": (rng.normal(size=(rows, obs_lib.MAX_OBJECTS, obs_lib.OBJECT_DIM))
                    * mask[..., None]).astype(np.float32),
        "mask": mask,
        "instruction": rng.integers(0, len(texts), rows).astype(np.int32),
        "actions": rng.uniform(-0.5, 0.5, (rows, pc.chunk, 5)).astype(np.float32),
        "valid": np.ones((rows, pc.chunk), np.float32),
        "trace": np.zeros((rows, pc.chunk, 3), np.float32),
        "trace_valid": np.zeros((rows, pc.chunk), np.float32),
        "embeddings": np.asarray(base.instruction_embeddings(encoder, env.embodiment.name,
                                                             texts), np.float32),
    }
    return base.StageData(skill, env.name, env.embodiment.name,
                          training.to_device(host, capacity=128, table_rows=16),
                          phrasings, {}, 8)


def tiny_stage_setup(skills=SKILLS):
    """The tiny random base, the encoder, synthetic stage data of `skills` and a short
    training config: what the method tests (this file's, test_mole's, test_branchlora's)
    learn two stages with."""
    pc = policy_lib.PRESETS["tiny"]
    params = policy_lib.init_params(jax.random.key(7), pc)
    encoder = TextEncoder()
    data = {s: _stage_data(s, encoder, pc, seed=i) for i, s in enumerate(skills)}
    tc = dataclasses.replace(train_mod.TrainConfig(), lr=3e-3, epochs=3, batch_size=32)
    return pc, params, encoder, data, tc


@pytest.fixture(scope="module")
def setup():
    pc, params, encoder, data, tc = tiny_stage_setup()
    m = SDLoRA(SkillsCrafterConfig(), pc, params, tc, encoder, progress=False)
    first = m.learn(0, data["S13"], jax.random.key(1))
    entry0 = jax.tree.map(np.asarray, m.kb.entries[0].adapters)
    second = m.learn(1, data["S1"], jax.random.key(2))
    return pc, params, encoder, data, tc, m, (first, second), entry0


def _np_maps(tree):
    """(A, B) of every adapted map of an adapter tree, in tree order, as float64 NumPy."""
    leaves = jax.tree.leaves(tree, is_leaf=lambda x: isinstance(x, lora_lib.LoRA))
    return [(np.asarray(l.A, np.float64), np.asarray(l.B, np.float64)) for l in leaves]


def test_normalised_directions_match_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 4, 6)), rng.normal(size=(2, 5, 4))
    b[1] = 0.0  # a map that never trained: its direction is 0, not NaN
    tree = {"q": lora_lib.LoRA(A=jnp.asarray(a, jnp.float32), B=jnp.asarray(b, jnp.float32))}
    got = normalised(tree)["q"]
    norms = np.asarray(map_norms(tree)["q"])
    for i in range(2):
        n = np.linalg.norm(a[i]) * np.linalg.norm(b[i])  # Frobenius norms
        assert norms[i] == pytest.approx(n, rel=1e-5)
        want = b[i] @ a[i] / n if n > 0 else np.zeros((5, 6))
        np.testing.assert_allclose(np.asarray(got.B[i]) @ np.asarray(got.A[i]), want,
                                   rtol=1e-5, atol=1e-7)
    assert np.all(np.isfinite(np.asarray(got.B)))


def test_stage_loss_is_the_nll_of_the_dense_sd_lora_model(setup):
    """Stage 2's loss equals the plain NLL of one adapter built in NumPy as
    [α_1 B_1/(‖B_1‖‖A_1‖), α_2 B_2] · [A_1; A_2] per map (rank 2r)."""
    pc, params, _, data, _, m, _, _ = setup
    rng = np.random.default_rng(5)
    current = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape) * 0.1, jnp.float32),
                           policy_lib.init_adapters(jax.random.key(3), pc))
    alpha = jnp.asarray(rng.uniform(0.3, 1.2, 16), jnp.float32)
    first = m.kb.entries[0].adapters
    frozen = {"base": params, "prev": base.pad_stack([normalised(first)], 16,
                                                     base.zero_adapters(pc)),
              "t": jnp.asarray(1, jnp.int32)}
    batch = training.gather(data["S1"].samples, jnp.arange(32))
    loss, metrics = sdlora_loss(pc)({"adapters": current, "alpha": alpha}, frozen, batch,
                                    jax.random.key(0))
    dense = []
    for (a1, b1), (a2, b2) in zip(_np_maps(first), _np_maps(current), strict=True):
        n1 = np.linalg.norm(a1) * np.linalg.norm(b1)
        bb = np.concatenate([float(alpha[0]) * b1 / n1, float(alpha[1]) * b2], axis=1)
        dense.append(lora_lib.LoRA(A=jnp.asarray(np.concatenate([a1, a2]), jnp.float32),
                                   B=jnp.asarray(bb, jnp.float32)))
    treedef = jax.tree.structure(first, is_leaf=lambda x: isinstance(x, lora_lib.LoRA))
    want, _ = training.bc_loss(pc)(jax.tree.unflatten(treedef, dense), params, batch, None)
    np.testing.assert_allclose(float(loss), float(want), rtol=1e-5)
    assert float(metrics["alpha_new"]) == pytest.approx(float(alpha[1]))


def test_learning_keeps_earlier_skills_and_trains_the_magnitudes(setup):
    _, _, _, _, _, m, (first, second), entry0 = setup
    # Skill 1's A and B are frozen through stage 2 (the knowledge base's copy is unchanged).
    for got, want in zip(jax.tree.leaves(m.kb.entries[0].adapters), jax.tree.leaves(entry0),
                         strict=True):
        np.testing.assert_array_equal(np.asarray(got), want)
    assert len(first["alpha"]) == 1 and len(second["alpha"]) == 2
    # Every α starts at 0.8 and is trained: the earlier skill's magnitude at stage 2 moved too.
    assert first["alpha"][0] != ALPHA_INIT and second["alpha"][0] != ALPHA_INIT
    assert second["alpha"][1] != ALPHA_INIT
    np.testing.assert_array_equal(m.alphas()[:2, :2], [[first["alpha"][0], 0.0],
                                                       second["alpha"]])
    assert m.cfg.top and m.cfg.no_ggm and m.cfg.no_ina and m.cfg.no_sot


def test_agent_acts_with_the_routed_skills_own_model(setup):
    """Through the agent's context, each routed skill's per-map mixture over the normalised
    stack is, map by map, that skill's model as its stage ended (dense, in NumPy):
    skill 1: α^{(1)}_1 B_1 A_1; skill 2: α^{(2)}_1 B_1 A_1/(‖B_1‖‖A_1‖) + α^{(2)}_2 B_2 A_2."""
    pc, params, encoder, _, _, m, (first, second), _ = setup
    ent = [_np_maps(e.adapters) for e in m.kb.entries]
    want = {0: [first["alpha"][0] * b @ a for a, b in ent[0]],
            1: [second["alpha"][0] * b1 @ a1 / (np.linalg.norm(a1) * np.linalg.norm(b1))
                + second["alpha"][1] * b2 @ a2
                for (a1, b1), (a2, b2) in zip(ent[0], ent[1], strict=True)]}
    params_a = m.agent_params()
    assert params_a["gates"] is None  # every layer injects
    for k, sid in enumerate(SKILLS):
        env = tasks.make(sid)
        held_out = [p for v in env.variations for p in v.test][:3]
        episodes = types.SimpleNamespace(instruction=held_out)
        ctx = m.episode_context(env, episodes)
        w = np.asarray(ctx["weights"])
        assert w.shape == (3, 16) and np.all(w.argmax(1) == k) and np.all(w.max(1) == 1.0)
        for e in range(3):
            one = jax.tree.map(lambda x, e=e: x[e], ctx)
            adapters, _ = agent.resolve(params_a, one)
            mixtures = jax.tree.leaves(adapters, is_leaf=lambda x: isinstance(x, lora_lib.Mixture))
            for mix, dense in zip(mixtures, want[k], strict=True):
                got = np.einsum("t,tor,tri->oi", np.asarray(mix.weights, np.float64),
                                np.asarray(mix.stacked.B, np.float64),
                                np.asarray(mix.stacked.A, np.float64))
                np.testing.assert_allclose(got, dense, rtol=2e-4, atol=1e-6)


def test_save_and_load_restore_the_same_agent(setup, tmp_path):
    pc, params, encoder, _, tc, m, _, _ = setup
    m.save(tmp_path / "kb")
    cfg = dataclasses.replace(train_mod.presets()["tiny"][1], train=tc)
    back = train_mod.make_method("sdlora", cfg, params, pc, encoder)
    back.load(tmp_path / "kb")
    np.testing.assert_array_equal(back.alphas(), m.alphas())
    for a, b in zip(jax.tree.leaves(back.agent_params()["adapters"]),
                    jax.tree.leaves(m.agent_params()["adapters"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="stages go in order"):
        back.learn(5, None, jax.random.key(0))
