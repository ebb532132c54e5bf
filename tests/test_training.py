"""sc_jax.training and sc_jax.checkpoint: targets, fixed-shape epochs, overfitting, round trips."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sc_jax import checkpoint as C
from sc_jax import policy as P
from sc_jax import training as T
from tasks import dataset
from tasks import obs as obs_lib

CFG = P.PRESETS["tiny"]


class _Encoder:
    """Deterministic stand-in for the text encoder: one random unit vector per text."""

    def encode(self, texts):
        out = []
        for t in texts:
            v = np.random.default_rng(abs(hash(t)) % 2**32).standard_normal(384)
            out.append(v / np.linalg.norm(v))
        return np.asarray(out, np.float32)


def _demos(lengths=(3, 5), seed=0):
    """A `tasks.dataset.Demos` with episodes of the given lengths and recognisable actions."""
    rng = np.random.default_rng(seed)
    s = sum(lengths)
    start = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    proprio = rng.standard_normal((s, obs_lib.PROPRIO_DIM)).astype(np.float32)
    proprio[:, :3] = np.arange(s)[:, None] * np.array([1.0, 10.0, 100.0])  # tcp = row-coded
    mask = np.zeros((s, obs_lib.MAX_OBJECTS), np.float32)
    mask[:, :2] = 1
    objects = rng.standard_normal((s, obs_lib.MAX_OBJECTS, obs_lib.OBJECT_DIM)) * mask[..., None]
    action = rng.uniform(-1, 1, (s, 5)).astype(np.float32)
    action[:, 0] = np.arange(s) / 100.0  # row index, to check the chunk targets
    return dataset.Demos(
        skill_id="X", meta={"embodiment": "ur5"}, proprio=proprio,
        objects=objects.astype(np.float32), mask=mask, action=action,
        episode_start=start.astype(np.int64), episode_length=np.asarray(lengths, np.int64),
        variation=np.zeros(len(lengths), np.int32),
        instruction=[f"do thing {i % 2}" for i in range(len(lengths))])


def test_episode_samples_chunks_stop_at_the_episode_end():
    d = _demos((3, 5))
    t = T.episode_samples(d, chunk=4)
    # Row 1 of episode 0 (rows 0–2): targets rows 1, 2 then clamped to 2; valid 1, 1, 0, 0.
    np.testing.assert_allclose(t["actions"][1, :, 0], np.array([1, 2, 2, 2]) / 100.0)
    np.testing.assert_array_equal(t["valid"][1], [1, 1, 0, 0])
    # Trace of row 1: p_{2} − p_{1} is recorded; p_{3} is the next episode's, so masked.
    np.testing.assert_array_equal(t["trace_valid"][1], [1, 0, 0, 0])
    np.testing.assert_allclose(t["trace"][1, 0], [1.0, 10.0, 100.0])
    # First row of episode 1 (row 3): all four steps inside (rows 3–6 of 3–7).
    np.testing.assert_allclose(t["actions"][3, :, 0], np.array([3, 4, 5, 6]) / 100.0)
    np.testing.assert_array_equal(t["valid"][3], [1, 1, 1, 1])
    np.testing.assert_array_equal(t["episode"], [0, 0, 0, 1, 1, 1, 1, 1])


def test_host_samples_and_padding():
    host = T.host_samples([_demos((3, 5))], _Encoder(), CFG.chunk)
    assert host["embeddings"].shape == (2, 384)  # two distinct templated instructions
    np.testing.assert_array_equal(host["instruction"], [0, 0, 0, 1, 1, 1, 1, 1])
    data = T.to_device(host, capacity=16)
    assert data.capacity == 16 and int(data.count) == 8
    assert data.embeddings.shape == (16, 384)
    np.testing.assert_array_equal(np.asarray(data.weight), [1] * 8 + [0] * 8)
    assert T.bucket(1) == 1024 and T.bucket(1025) == 2048 and T.bucket(3, 2) == 4
    with pytest.raises(ValueError, match="capacity"):
        T.to_device(host, capacity=4)
    # Object slots: the demos' objects fill slots 0–1 of 8, so 2 are kept (the padding slots
    # cut off, a power of two), or as many as asked, never fewer than the objects need.
    assert data.objects.shape == (16, 2, obs_lib.OBJECT_DIM) and data.mask.shape == (16, 2)
    np.testing.assert_array_equal(np.asarray(data.objects[:8]), host["objects"][:, :2])
    assert T.used_slots(host["mask"]) == 2
    assert T.to_device(host, capacity=16, slots=8).objects.shape[1] == 8
    with pytest.raises(ValueError, match="slots"):
        T.to_device(host, capacity=16, slots=1)
    late = {**host, "mask": host["mask"].copy()}
    late["mask"][5, 4] = 1.0  # one row with an object in slot 4: slots 0–4 are kept, as 8
    assert T.used_slots(late["mask"]) == 5 and T.to_device(late).objects.shape[1] == 8
    for used, kept in enumerate([1, 1, 2, 4, 4, 8, 8, 8, 8]):  # the slots kept per slots used
        m = np.zeros((1, obs_lib.MAX_OBJECTS), np.float32)
        m[0, :used] = 1.0
        assert T.to_device({**host, "mask": np.repeat(m, 8, 0)}, capacity=16
                           ).objects.shape[1] == kept


def _tiny_data(capacity=64, n=40, seed=0, table_rows=16):
    """n synthetic samples whose target chunk is a function of the instruction only."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, 4, n).astype(np.int32)
    table = rng.uniform(-1, 1, (4, CFG.chunk, 5)).astype(np.float32)
    host = {
        "proprio": rng.standard_normal((n, obs_lib.PROPRIO_DIM)).astype(np.float32),
        "objects": np.zeros((n, 8, obs_lib.OBJECT_DIM), np.float32),
        "mask": np.zeros((n, 8), np.float32),
        "instruction": ids,
        "embeddings": _Encoder().encode([f"t{i}" for i in range(4)]),
        "actions": table[ids],
        "valid": np.ones((n, CFG.chunk), np.float32),
        "trace": np.zeros((n, CFG.chunk, 3), np.float32),
        "trace_valid": np.ones((n, CFG.chunk), np.float32),
    }
    return T.to_device(host, capacity=capacity, table_rows=table_rows)


@pytest.mark.parametrize("sigma", [0.0, 2.0])
def test_tiny_policy_overfits_a_tiny_dataset(sigma):
    cfg = CFG.replace(label_sigma=sigma)
    data = _tiny_data()
    params = P.init_params(jax.random.key(0), cfg)
    opt = optax.adam(3e-3)
    epoch = T.make_train_epoch(T.bc_loss(cfg, train="base"), opt, 8)
    state = T.init_state(params, opt)
    state, hist = T.fit(epoch, state, None, data, jax.random.key(1), 60, progress=False)
    # 40 samples, 4 distinct targets of 20 tokens each; chance accuracy is 1/32. With soft
    # labels the loss is bounded below by the labels' entropy H(q), not 0.
    q = P.soft_labels(jnp.asarray(data.actions[:40]), cfg.num_bins, sigma)
    floor = float(-jnp.sum(q * jnp.log(jnp.maximum(q, 1e-30)), -1).mean())
    assert hist[0]["token_acc"] < 0.3
    assert hist[-1]["nll"] - floor < 0.1
    if sigma == 0.0:
        assert hist[-1]["token_acc"] > 0.99
    # The decoded actions reproduce the targets: within a bin (2 / 32) of each one away from
    # ±1; near ±1 the soft label's tail is folded into the end bin, which biases the mean
    # inwards by at most σ_w·φ(0) ≈ 0.4·σ_w (σ_w = σ·bin width) — plus the bin.
    logits, _ = P.apply(state.trainable, None, None, {"proprio": data.proprio[:40],
                        "objects": data.objects[:40], "mask": data.mask[:40]},
                        data.embeddings[data.instruction[:40]], config=cfg)
    act = np.asarray(P.decode_logits(logits, cfg.decode))[..., :4]
    tgt = np.asarray(data.actions[:40, ..., :4])
    bin_w, sigma_w = 2 / cfg.num_bins, sigma * 2 / cfg.num_bins
    inner = np.abs(tgt) < 1 - 3 * sigma_w
    assert np.max(np.abs(act - tgt)[inner]) < bin_w
    assert np.max(np.abs(act - tgt)) < bin_w + 0.4 * sigma_w
    assert int(state.step) == 60 * 5  # ceil(40 / 8) = 5 active steps per epoch
    ev = T.make_evaluate(T.bc_loss(cfg, train="base"), 16)(state.trainable, None, data,
                                                            jax.random.key(0))
    assert float(ev["nll"]) - floor < 0.1
    if sigma == 0.0:
        assert float(ev["token_acc"]) > 0.99


def test_adapters_train_and_the_base_stays_frozen():
    data = _tiny_data()
    params = P.init_params(jax.random.key(0), CFG)
    before = jax.tree.map(np.asarray, params)
    ad = P.init_adapters(jax.random.key(1), CFG)
    opt = optax.adam(3e-3)
    epoch = T.make_train_epoch(T.bc_loss(CFG, train="adapters"), opt, 8)
    state, hist = T.fit(epoch, T.init_state(ad, opt), params, data, jax.random.key(2), 20,
                        progress=False)
    assert hist[-1]["nll"] < hist[0]["nll"] - 0.5
    assert float(jnp.abs(state.trainable[0]["q"].B).max()) > 0  # B left zero
    chex.assert_trees_all_equal(before, jax.tree.map(np.asarray, params))


def test_epoch_traces_once_across_skills_of_one_bucket():
    opt = optax.adam(1e-3)
    epoch = T.make_train_epoch(T.bc_loss(CFG, train="base"), opt, 8, max_traces=1,
                               mesh=T.host_mesh())
    state = T.init_state(P.init_params(jax.random.key(0), CFG), opt)
    # Different sample counts and values, same capacity: one trace.
    for seed, n in ((0, 40), (1, 17), (2, 64)):
        state, m = epoch(state, None, _tiny_data(n=n, seed=seed), jax.random.key(seed))
        assert float(m["active"].sum()) == -(-n // 8)
    with pytest.raises(AssertionError):  # a new capacity is a new shape: traced again
        epoch(state, None, _tiny_data(capacity=128), jax.random.key(3))


def test_training_is_deterministic_for_a_seed_and_shards_match_one_device():
    data = _tiny_data()

    def run(mesh, opt):
        epoch = T.make_train_epoch(T.bc_loss(CFG, train="base"), opt, 8, mesh=mesh)
        state = T.init_state(P.init_params(jax.random.key(0), CFG), opt)
        state, hist = T.fit(epoch, state, None, data, jax.random.key(5), 2, progress=False)
        return jax.tree.map(np.asarray, state.trainable), hist

    adam = optax.adam(1e-3)
    (a, ha), (b, hb) = run(T.host_mesh(), adam), run(T.host_mesh(), adam)
    chex.assert_trees_all_equal(a, b)
    assert [h["loss"] for h in ha] == [h["loss"] for h in hb]
    # Sharding the minibatch changes the order of float sums only. (With SGD: Adam turns
    # rounding-level differences of near-zero gradients into lr-sized steps.)
    sgd = optax.sgd(0.1)
    chex.assert_trees_all_close(run(T.host_mesh(), sgd)[0], run(None, sgd)[0], rtol=1e-4,
                                atol=1e-5)


def test_an_unsharded_stage_epoch_runs_on_one_device_with_the_same_numbers():
    """`train.shard = False`: the stage epoch moves its replicated inputs to one device
    (`training.on_one_device`) and gives what the same epoch gives on them replicated, up to
    rounding (one device's program is compiled apart from the replicated one: 1.5e-8 here)."""
    data = _tiny_data()
    train = T.TrainConfig(lr=1e-3, epochs=1, batch_size=8, shard=False, ema=0.9)
    params = P.init_params(jax.random.key(0), CFG)

    def run(epoch):
        state = T.init_state(P.init_adapters(jax.random.key(1), CFG), T.make_optimizer(train))
        for e in range(2):
            state, m = epoch(state, params, data, jax.random.key(e))
        return state, m

    one, m1 = run(T.stage_epoch(T.bc_loss(CFG), train))
    replicated, m2 = run(T.make_train_epoch(T.bc_loss(CFG), T.make_optimizer(train), 8))
    chex.assert_trees_all_close(jax.device_get(one.trainable),
                                jax.device_get(replicated.trainable), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m1["loss"]), np.asarray(m2["loss"]), rtol=1e-6)
    devices = {d for x in jax.tree.leaves(one) for d in x.sharding.device_set}
    assert devices == {jax.local_devices()[0]}
    if len(jax.local_devices()) > 1:  # what the inputs were: every device
        assert len({d for x in jax.tree.leaves(replicated)
                    for d in x.sharding.device_set}) == len(jax.local_devices())


def test_weight_ema_is_the_bias_corrected_moving_average_of_the_iterates():
    """`with_ema` against the recurrence written out in NumPy: plain SGD on a quadratic, whose
    iterates p_t = p_{t-1} − η·2(p_{t-1} − c) are known in closed form, and their EMA
    m_t = d·m_{t−1} + (1 − d)·p_t, m_0 = 0, read as m_t / (1 − d^t)."""
    c, eta, d, steps = np.array([1.0, -2.0, 0.5]), 0.1, 0.9, 7
    opt = T.with_ema(optax.sgd(eta), d)
    p = jnp.zeros(3)
    state = opt.init(p)
    grad = jax.grad(lambda x: jnp.sum((x - c) ** 2))
    for _ in range(steps):
        u, state = opt.update(grad(p), state, p)
        p = optax.apply_updates(p, u)
    ps, m, want_p = [], np.zeros(3), np.zeros(3)
    for _ in range(steps):
        want_p = want_p - eta * 2 * (want_p - c)
        ps.append(want_p)
        m = d * m + (1 - d) * want_p
    np.testing.assert_allclose(np.asarray(p), want_p, rtol=1e-6)  # the iterates: SGD's own
    ts = T.TrainState(p, state, jnp.asarray(steps))
    got = np.asarray(T.ema_params(ts, d))
    np.testing.assert_allclose(got, m / (1 - d ** steps), rtol=1e-6)
    # The same as the explicit weighted mean of the iterates, weights ∝ d^(t−k).
    w = np.array([d ** (steps - k) for k in range(1, steps + 1)])
    np.testing.assert_allclose(got, (w[:, None] * np.array(ps)).sum(0) / w.sum(), rtol=1e-6)
    # Decay 0 is the optimiser itself and the last iterate.
    sgd = optax.sgd(eta)
    assert T.with_ema(sgd, 0.0) is sgd
    assert T.ema_params(T.TrainState(p, sgd.init(p), jnp.asarray(1)), 0.0) is p
    with pytest.raises(ValueError, match="EMA decay"):
        T.with_ema(sgd, 1.0)
    with pytest.raises(ValueError, match="TrainConfig.ema"):
        T.TrainConfig(ema=-0.1)


def test_the_ema_trains_the_same_iterates_inside_the_jitted_epoch():
    """In `make_train_epoch` the wrapped optimiser takes the same steps as the plain one (the
    iterate is bit for bit Adam's), and its EMA is a different, averaged result; a skipped
    (padding) step does not count."""
    data = _tiny_data()  # 40 samples, batch 8: five real steps per epoch
    params = P.init_params(jax.random.key(0), CFG)
    out = {}
    for d in (0.0, 0.8):
        opt = T.with_ema(optax.adam(3e-3), d)
        epoch = T.make_train_epoch(T.bc_loss(CFG, train="adapters"), opt, 8)
        state = T.init_state(P.init_adapters(jax.random.key(1), CFG), opt)
        state, _ = T.fit(epoch, state, params, data, jax.random.key(2), 2, progress=False)
        out[d] = state
    chex.assert_trees_all_equal(jax.tree.map(np.asarray, out[0.0].trainable),
                                jax.tree.map(np.asarray, out[0.8].trainable))
    assert int(out[0.8].opt_state[1][0]) == 10  # 2 epochs × 5 real steps, padding skipped
    ema = T.ema_params(out[0.8], 0.8)
    b_last = np.asarray(out[0.8].trainable[0]["q"].B)
    b_ema = np.asarray(ema[0]["q"].B)
    assert np.abs(b_ema).max() > 0 and not np.allclose(b_ema, b_last)


def test_a_larger_padding_trains_exactly_the_same():
    """What `sc_jax.methods.base.stream_shapes` relies on: the same samples padded to a larger
    capacity and instruction table give the same minibatches and the same trained adapters,
    bit for bit (the shuffle's key per row comes from its index, and the steps past the real
    samples are skipped)."""
    u = np.asarray(jax.random.uniform(jax.random.key(7), (256,)))
    np.testing.assert_array_equal(np.asarray(jax.random.uniform(jax.random.key(7), (64,))),
                                  u[:64])  # partitionable threefry: a prefix of the longer draw
    params = P.init_params(jax.random.key(0), CFG)
    opt = optax.adam(3e-3)
    epoch = T.make_train_epoch(T.bc_loss(CFG, train="adapters"), opt, 8, mesh=T.host_mesh())
    out = []
    for capacity, rows in ((64, 16), (256, 32)):
        state = T.init_state(P.init_adapters(jax.random.key(1), CFG), opt)
        state, hist = T.fit(epoch, state, params, _tiny_data(capacity, table_rows=rows),
                            jax.random.key(2), 3, progress=False)
        out.append((jax.tree.map(np.asarray, state.trainable), [h["loss"] for h in hist],
                    int(state.step)))
    (a, la, sa), (b, lb, sb) = out
    assert sa == sb == 3 * 5  # 40 samples, batch 8: five real steps per epoch either way
    assert la == lb
    chex.assert_trees_all_equal(a, b)


def test_stream_shapes_are_the_largest_buckets_of_the_skills():
    from sc_jax.methods import base

    small = _demos((3, 5))  # 8 steps, 2 distinct instructions
    big = _demos((700, 700, 100))  # 1500 steps
    big.instruction[:] = [f"say {i}" for i in range(3)]
    many = _demos((2,) * 20)  # 40 steps, 20 distinct instructions
    many.instruction[:] = [f"word {i}" for i in range(20)]
    assert base.stream_shapes([small]) == {"capacity": 1024, "table_rows": 16}
    assert base.stream_shapes(iter([small, big, many])) == {"capacity": 2048, "table_rows": 32}
    with pytest.raises(ValueError, match="at least one"):
        base.stream_shapes([])


def test_padding_does_not_change_the_evaluated_loss():
    params = P.init_params(jax.random.key(0), CFG)
    ev = T.make_evaluate(T.bc_loss(CFG, train="base"), 16)
    small, big = _tiny_data(capacity=64), _tiny_data(capacity=256)
    a = ev(params, None, small, jax.random.key(0))
    b = ev(params, None, big, jax.random.key(0))
    chex.assert_trees_all_close(a, b, rtol=1e-5)


def test_checkpoint_round_trip_restores_identical_outputs(tmp_path):
    params = P.init_params(jax.random.key(0), CFG)
    ad = jax.tree.map(lambda x: x + 0.1, P.init_adapters(jax.random.key(1), CFG))
    gates = P.init_gate_nets(jax.random.key(2), CFG, inject_bias=1.0)
    obs = {"proprio": jnp.ones(obs_lib.PROPRIO_DIM),
           "objects": jnp.ones((8, obs_lib.OBJECT_DIM)) * 0.1,
           "mask": jnp.array([1.0, 1, 0, 0, 0, 0, 0, 0])}
    emb = jnp.ones(384) / 20
    out = P.apply(params, ad, gates, obs, emb, config=CFG)[0]
    d = tmp_path / "ck"
    cfg = {"policy": {"d_model": CFG.d_model}}
    C.save(d, {"params": params, "adapters": ad, "gates": gates}, kind="policy", config=cfg)
    items, meta = C.restore(d, kind="policy", expect_config=cfg,
                            templates={"params": params, "adapters": ad, "gates": gates})
    assert isinstance(items["gates"], P.GateNets) and isinstance(items["adapters"], tuple)
    again = P.apply(items["params"], items["adapters"], items["gates"], obs, emb, config=CFG)[0]
    np.testing.assert_array_equal(np.asarray(again), np.asarray(out))
    assert meta["config"] == cfg and meta["kind"] == "policy"


def test_checkpoint_errors_are_clear(tmp_path):
    params = P.init_params(jax.random.key(0), CFG)
    d = tmp_path / "ck"
    with pytest.raises(C.CheckpointError, match="does not exist"):
        C.restore(d)
    C.save(d, {"params": params}, kind="policy", config={"policy": {"d_model": 32}})
    with pytest.raises(C.CheckpointError, match="overwrite=True"):
        C.save(d, {"params": params}, kind="policy", config={})
    C.save(d, {"params": params}, kind="policy", config={"policy": {"d_model": 32}},
           overwrite=True)
    with pytest.raises(C.CheckpointError, match="d_model: 32 != 64"):
        C.restore(d, expect_config={"policy": {"d_model": 64}})
    with pytest.raises(C.CheckpointError, match="not 'adapter'"):
        C.restore(d, kind="adapter")
    with pytest.raises(C.CheckpointError, match="no item"):
        C.restore(d, items=["adapters"])
    # Damage every stored array file: restoring must fail with CheckpointError, not garbage.
    for f in (d / "0").rglob("*"):
        if f.is_file() and f.stat().st_size > 100:
            f.write_bytes(b"\0" * 64)
    with pytest.raises(C.CheckpointError, match="corrupt"):
        C.restore(d, templates={"params": params})
    (d / C.CONFIG).unlink()
    with pytest.raises(C.CheckpointError, match="no config.json"):
        C.restore(d)


@pytest.mark.slow
# One xdist group per primitive (tests/conftest.py): a compile each, spread over the workers.
# P1 and P4 are checked in test_pretrain_data.py, from the demonstrations it generates anyway
# (one compile fewer each).
@pytest.mark.parametrize("pid", [pytest.param(p, marks=pytest.mark.xdist_group(f"primitive-{p}"))
                                 for p in ("P2", "P3", "P5", "P6")])
def test_primitive_experts_succeed(pid):
    """The other pretraining primitives: jit reset/step, shapes, no NaN, the expert mostly
    succeeds."""
    from tasks import primitives as prim
    from tasks import runner

    env = prim.make_primitive(pid)
    n = 16
    ep = runner.sample_episodes(env, jax.random.key(0), n, split="all")
    ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(n, jnp.int32)}
    # Backend optimisation level 0, as test_tasks.py's skill rollouts (less compile).
    res = runner.rollout(runner.scripted_policy(env), env, jax.random.key(0), n, episodes=ep,
                         context=ctx, record=True, compiler_options=runner.FAST_COMPILE)
    assert not res.nan.any()
    assert res.trajectory["obs"]["objects"].shape[2:] == obs_lib.spec()["objects"]
    assert np.all(res.trajectory["obs"]["mask"][:, 0].sum(-1) == env.num_objects)
    # Pushing a free cube is the least reliable expert (~80%); failed demos are dropped.
    assert res.success.mean() >= 0.6, f"{pid}: expert {res.success.mean():.2f}"


def test_translate_is_the_observation_of_the_moved_scene():
    """`obs.translate` against the features built from moved positions: object positions and
    the TCP move by δ, every relative position (computed from the moved ones by
    `object_features`) stays, padded slots stay 0."""
    rng = np.random.default_rng(3)
    k = 3
    pos = rng.uniform(-0.3, 0.3, (k, 3))
    tcp = rng.uniform(-0.3, 0.3, 3)
    args = dict(kind=jnp.asarray([0, 4, 7]), color=jnp.asarray(rng.uniform(0, 1, (k, 3))),
                yaw=jnp.asarray(rng.uniform(-3, 3, k)),
                size=jnp.asarray(rng.uniform(0, 0.05, (k, 3))),
                joint=jnp.asarray(rng.uniform(0, 1, k)), latch=jnp.asarray([0.0, 1.0, 0.0]))
    delta = np.array([0.04, -0.025, 0.0])
    rest = rng.standard_normal(obs_lib.PROPRIO_DIM - 3)  # the proprioception after the TCP

    def observation(p, t):
        objects, mask = obs_lib.pad_objects(obs_lib.object_features(
            pos=jnp.asarray(p), tcp=jnp.asarray(t), **args))
        proprio = np.concatenate([t, rest])
        return {"proprio": jnp.asarray(proprio, jnp.float32), "objects": objects, "mask": mask}

    moved = obs_lib.translate(observation(pos, tcp), jnp.asarray(delta, jnp.float32))
    want = observation(pos + delta, tcp + delta)
    for name in ("proprio", "objects", "mask"):
        np.testing.assert_allclose(np.asarray(moved[name]), np.asarray(want[name]), atol=2e-6)
    assert not np.asarray(moved["objects"])[k:].any()  # padding untouched
    # The relative positions are the same numbers as before the move.
    np.testing.assert_array_equal(np.asarray(moved["objects"])[:, obs_lib.F_REL],
                                  np.asarray(observation(pos, tcp)["objects"])[:, obs_lib.F_REL])


def test_shift_scenes_draws_one_planar_offset_per_sample_within_range():
    """`shift_scenes`: per-sample offsets uniform in [−s, s]² (z 0), the same offset for the TCP
    and every real object of a sample, read back from the moved arrays; reproducible for a key;
    `shifted_loss` hands the loss the moved batch and the step's own key, and is the loss
    itself at 0."""
    b, s = 64, 0.05
    rng = np.random.default_rng(0)
    mask = np.zeros((b, obs_lib.MAX_OBJECTS), np.float32)
    mask[:, :3] = 1
    obs = {"proprio": jnp.asarray(rng.standard_normal((b, obs_lib.PROPRIO_DIM)), jnp.float32),
           "objects": jnp.asarray(rng.standard_normal((b, obs_lib.MAX_OBJECTS,
                                                       obs_lib.OBJECT_DIM)) * mask[..., None],
                                  jnp.float32),
           "mask": jnp.asarray(mask)}
    key = jax.random.key(7)
    out = T.shift_scenes(obs, key, s)
    d_tcp = np.asarray(out["proprio"] - obs["proprio"])[:, :3]
    d_obj = np.asarray(out["objects"] - obs["objects"])[:, :, obs_lib.F_POS] / obs_lib.POS_SCALE
    assert np.abs(d_tcp[:, :2]).max() <= s and np.abs(d_tcp[:, :2]).max() > 0.8 * s
    np.testing.assert_array_equal(d_tcp[:, 2], 0.0)
    np.testing.assert_allclose(d_obj[:, :3], np.broadcast_to(d_tcp[:, None], (b, 3, 3)), atol=1e-5)
    np.testing.assert_array_equal(d_obj[:, 3:], 0.0)
    assert len(np.unique(np.round(d_tcp[:, 0], 6))) == b  # independent per sample
    np.testing.assert_array_equal(np.asarray(T.shift_scenes(obs, key, s)["proprio"]),
                                  np.asarray(out["proprio"]))
    # The rest of the proprioception and the other object features are untouched.
    np.testing.assert_array_equal(np.asarray(out["proprio"])[:, 3:],
                                  np.asarray(obs["proprio"])[:, 3:])
    keep = np.ones(obs_lib.OBJECT_DIM, bool)
    keep[obs_lib.F_POS] = False
    np.testing.assert_array_equal(np.asarray(out["objects"])[..., keep],
                                  np.asarray(obs["objects"])[..., keep])

    seen = {}

    def loss_fn(trainable, frozen, batch, k):
        seen["obs"], seen["key"] = batch.obs, k
        return jnp.zeros(()), {}

    batch = T.Batch(obs=obs, instruction=jnp.zeros((b, 4)), instruction_id=jnp.zeros(b, jnp.int32),
                    actions=jnp.zeros((b, 4, 5)), valid=jnp.ones((b, 4)),
                    trace=jnp.zeros((b, 4, 3)), trace_valid=jnp.ones((b, 4)), weight=jnp.ones(b))
    T.shifted_loss(loss_fn, s)(None, None, batch, key)
    want = T.shift_scenes(obs, jax.random.fold_in(key, T.SHIFT_SALT), s)
    np.testing.assert_array_equal(np.asarray(seen["obs"]["proprio"]), np.asarray(want["proprio"]))
    assert jnp.array_equal(jax.random.key_data(seen["key"]), jax.random.key_data(key))
    assert T.shifted_loss(loss_fn, 0.0) is loss_fn
    for bad in (-0.01, 0.5):
        with pytest.raises(ValueError, match="shift"):
            T.shifted_loss(loss_fn, bad)
        with pytest.raises(ValueError, match="TrainConfig.shift"):
            T.TrainConfig(shift=bad)
