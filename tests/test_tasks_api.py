"""The tasks/ API beyond the per-skill smoke test: NaN fallback, latency, dataset format, CLIs."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tasks
from tasks import dataset, generate
from tasks import obs as obs_lib

SKILL = "S13"  # a cheap skill; UR5, so it also has latency and observation noise


@pytest.fixture(scope="module")
def env():
    return tasks.make(SKILL)


@pytest.fixture(scope="module")
def jitted(env):
    return jax.jit(env.reset), jax.jit(env.step)


def test_unbatched_reset_step_shapes(env, jitted):
    reset, step = jitted
    s = reset(jax.random.key(0))
    for k, shape in obs_lib.spec().items():
        assert s.obs[k].shape == shape
    s2 = step(s, jnp.zeros(5))
    assert int(s2.info["step"]) == 1 and not bool(s2.done)


def test_latency_delays_the_command_by_one_step(env, jitted):
    assert env.embodiment.latency == 1
    reset, step = jitted
    s = reset(jax.random.key(1))
    t0 = np.asarray(s.info["target"])
    a = jnp.array([1.0, 0.0, 0.0, 0.0, -1.0])
    s1 = step(s, a)
    np.testing.assert_allclose(np.asarray(s1.info["target"]), t0)  # the queued zero ran
    s2 = step(s1, jnp.zeros(5))
    # The executed action moved the setpoint from the measured TCP of that step (not from the
    # previous setpoint): exactly max_dpos ahead along x, level in y and z.
    tcp1 = np.asarray(env.tcp(s1.data))
    lead = np.asarray(s2.info["target"])[:3] - tcp1
    np.testing.assert_allclose(lead, [env.embodiment.max_dpos, 0.0, 0.0], atol=1e-6)
    s3 = step(s2, jnp.zeros(5))  # the queued zero: the setpoint falls back onto the TCP
    np.testing.assert_allclose(np.asarray(s3.info["target"])[:3], np.asarray(env.tcp(s2.data)),
                               atol=1e-6)


def test_diverged_simulation_ends_episode_without_nan(env, jitted):
    reset, step = jitted
    s = reset(jax.random.key(2))
    blown = s.replace(data=s.data.replace(qvel=jnp.full_like(s.data.qvel, 1e38)))
    s2 = step(blown, jnp.zeros(5))
    assert bool(s2.metrics["nan"]) and bool(s2.done) and not bool(s2.metrics["success"])
    for k in obs_lib.spec():
        assert np.all(np.isfinite(np.asarray(s2.obs[k])))
    assert np.all(np.isfinite(np.asarray(s2.data.qpos)))


def test_generate_writes_loadable_dataset(tmp_path, env):
    arrays, lens, var, instr, stats = generate.generate_demos(env, 12, seed=3, batch=16,
                                                              progress=False)
    assert stats["episodes"] == 12 and len(lens) == 12 and stats["attempted"] == 16
    from sc_jax import runtime  # the generation's compile account, for the caller to keep apart

    assert stats["compile"].keys() == runtime.compile_delta(runtime.compile_clock()).keys()
    assert arrays["action"].shape == (int(lens.sum()), 5)
    train = {p for v in env.variations for p in v.train}
    assert set(instr) <= train  # demonstrations use training phrasings only
    path = dataset.write(tmp_path, env.skill_id, arrays, lens, var, instr, {"seed": 3})
    d = dataset.load(tmp_path, env.skill_id)
    assert d.num_episodes == 12 and d.num_steps == int(lens.sum())
    np.testing.assert_array_equal(d.action, arrays["action"])
    np.testing.assert_array_equal(d.episode_length, lens)
    np.testing.assert_array_equal(d.episode_start, np.concatenate([[0], np.cumsum(lens)[:-1]]))
    assert d.instruction == instr
    # every episode's variation matches its instruction's variation
    for v, p in zip(d.variation, d.instruction, strict=True):
        assert p in env.variations[int(v)].phrasings
    # overwriting keeps one directory, and the meta records counts
    dataset.write(tmp_path, env.skill_id, arrays, lens, var, instr, {"seed": 3})
    assert sorted(x.name for x in tmp_path.iterdir()) == [env.skill_id]
    meta = json.loads((path / dataset.META).read_text())
    assert meta["version"] == dataset.FORMAT_VERSION and meta["episodes"] == 12


def test_dataset_errors(tmp_path):
    with pytest.raises(dataset.DatasetMissing, match="tasks.generate --skill S5"):
        dataset.load(tmp_path, "S5")
    assert issubclass(dataset.DatasetMissing, dataset.DatasetError)
    arrays = {"proprio": np.zeros((3, obs_lib.PROPRIO_DIM)),
              "objects": np.zeros((3, 8, obs_lib.OBJECT_DIM)),
              "mask": np.zeros((3, 8)), "action": np.zeros((3, 5))}
    p = dataset.write(tmp_path, "S5", arrays, np.array([3]), np.array([0]), ["x"], {})
    raw = bytearray((p / dataset.ARRAYS).read_bytes())
    raw[-1] ^= 0xFF
    (p / dataset.ARRAYS).write_bytes(bytes(raw))
    with pytest.raises(dataset.DatasetError, match="checksum") as corrupt:
        dataset.load(tmp_path, "S5")
    assert not isinstance(corrupt.value, dataset.DatasetMissing)  # reported as corrupt
    meta = json.loads((p / dataset.META).read_text())
    meta["version"] = 99
    (p / dataset.META).write_text(json.dumps(meta))
    with pytest.raises(dataset.DatasetError, match="v99"):
        dataset.load(tmp_path, "S5")
    (p / dataset.META).write_text("{not json")
    with pytest.raises(dataset.DatasetError, match="JSON"):
        dataset.load(tmp_path, "S5")


def test_first_and_selected_episodes_slice_whole_episodes(tmp_path):
    lens = np.array([3, 1, 2])  # rows 0-2, 3, 4-5
    rows = int(lens.sum())
    arrays = {"proprio": np.arange(rows * obs_lib.PROPRIO_DIM, dtype=float).reshape(rows, -1),
              "objects": np.zeros((rows, 8, obs_lib.OBJECT_DIM)),
              "mask": np.zeros((rows, 8)), "action": np.arange(rows * 5.0).reshape(rows, 5)}
    dataset.write(tmp_path, "S5", arrays, lens, np.array([2, 0, 1]), ["a", "b", "c"], {})
    d = dataset.load(tmp_path, "S5")
    two = dataset.first_episodes(d, 2)
    assert two.num_episodes == 2 and two.num_steps == 4
    np.testing.assert_array_equal(two.action, arrays["action"][:4])
    np.testing.assert_array_equal(two.proprio, arrays["proprio"][:4])
    np.testing.assert_array_equal(two.episode_length, [3, 1])
    np.testing.assert_array_equal(two.variation, [2, 0])
    assert two.instruction == ["a", "b"]
    assert dataset.first_episodes(d, 3) is d and dataset.first_episodes(d, 10) is d
    # Episodes 0 and 2 (rows 0-2 and 4-5), re-indexed from row 0.
    odd = dataset.select_episodes(d, np.array([True, False, True]))
    np.testing.assert_array_equal(odd.action, arrays["action"][[0, 1, 2, 4, 5]])
    np.testing.assert_array_equal(odd.proprio, arrays["proprio"][[0, 1, 2, 4, 5]])
    np.testing.assert_array_equal(odd.episode_start, [0, 3])
    np.testing.assert_array_equal(odd.episode_length, [3, 2])
    np.testing.assert_array_equal(odd.variation, [2, 1])
    assert odd.instruction == ["a", "c"]
    none = dataset.select_episodes(d, np.zeros(3, bool))
    assert none.num_episodes == 0 and none.num_steps == 0
    with pytest.raises(ValueError, match="shape"):
        dataset.select_episodes(d, np.ones(2, bool))


def test_sample_episodes_balanced_and_deterministic(env):
    a = tasks.sample_episodes(env, jax.random.key(4), 40, split="test")
    b = tasks.sample_episodes(env, jax.random.key(4), 40, split="test")
    np.testing.assert_array_equal(a.variation, b.variation)
    assert a.instruction == b.instruction
    counts = np.bincount(a.variation, minlength=env.num_variations)
    assert counts.max() - counts.min() <= 1
    test = {p for v in env.variations for p in v.test}
    assert set(a.instruction) <= test
    with pytest.raises(ValueError):
        tasks.sample_episodes(env, jax.random.key(0), 0)


def _constant_policy(action):
    def init(params, context, state):
        return ()

    def apply(params, context, carry, state, key):
        return jnp.asarray(action), carry

    return tasks.runner.Policy(init, apply)


def test_action_noise_perturbs_the_executed_arm_commands_not_the_labels(env):
    """DART noise injection (`context["action_noise"]`): the recorded actions are the policy's,
    the executed arm commands are not (the arm moves under a zero command), σ = 0 changes
    nothing, and the gripper command is left alone (the fingers do what the zero run's do)."""
    still = _constant_policy([0.0, 0.0, 0.0, 0.0, -1.0])
    n, steps = 8, 12
    ep = tasks.runner.sample_episodes(env, jax.random.key(4), n)
    base = {"variation": jnp.asarray(ep.variation)}

    def run(ctx):
        return tasks.runner.rollout(still, env, jax.random.key(4), n, steps, episodes=ep,
                                    context=ctx, record=True,
                                    compiler_options=tasks.runner.FAST_COMPILE)

    clean = run(base)
    zero = run({**base, "action_noise": jnp.zeros(n)})
    noisy = run({**base, "action_noise": jnp.full(n, 0.5)})
    for k in clean.trajectory["obs"]:
        np.testing.assert_array_equal(zero.trajectory["obs"][k], clean.trajectory["obs"][k])
    labels = noisy.trajectory["action"][:, :steps]
    np.testing.assert_array_equal(labels, np.broadcast_to([0.0, 0.0, 0.0, 0.0, -1.0],
                                                          labels.shape))
    tcp_clean = clean.trajectory["obs"]["proprio"][:, -1, :3]
    tcp_noisy = noisy.trajectory["obs"]["proprio"][:, -1, :3]
    moved = np.linalg.norm(tcp_noisy - tcp_clean, axis=-1)
    assert np.all(moved > 1e-3), moved  # every episode's arm went somewhere else
    finger = slice(5, None)  # after TCP (3) and yaw (sin, cos): the finger state
    np.testing.assert_allclose(noisy.trajectory["obs"]["proprio"][:, -1, finger],
                               clean.trajectory["obs"]["proprio"][:, -1, finger], atol=2e-3)


def test_relabelled_executes_the_learner_and_records_the_labeller(env):
    """DAgger collection (`tasks.runner.relabelled`): the states are those the learner (here:
    holding still) visits — the same as its own rollout's — and the recorded actions are the
    expert's on them: at the first step, where both rollouts share the reset state, exactly
    the expert's own first command; and not the learner's command."""
    from tasks import runner

    n, steps = 8, 12
    ep = runner.sample_episodes(env, jax.random.key(6), n)

    def run(policy, mode):
        ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.full((n,), mode, jnp.int32)}
        return runner.rollout(policy, env, jax.random.key(6), n, steps, episodes=ep,
                              context=ctx, record=True, compiler_options=runner.FAST_COMPILE)

    scripted = runner.scripted_policy(env)
    dagger = run(runner.relabelled(runner.ZERO_POLICY, scripted), runner.EXPERT)
    still = run(scripted, runner.ZERO)
    expert = run(scripted, runner.EXPERT)
    assert runner.relabelled(runner.ZERO_POLICY, scripted) is runner.relabelled(
        runner.ZERO_POLICY, scripted)  # one object: one compiled program per skill
    for k in still.trajectory["obs"]:
        np.testing.assert_allclose(dagger.trajectory["obs"][k], still.trajectory["obs"][k],
                                   atol=1e-5, err_msg=k)
    labels = dagger.trajectory["action"][:, :steps]
    np.testing.assert_allclose(labels[:, 0], expert.trajectory["action"][:, 0], atol=1e-6)
    zero = np.broadcast_to([0.0, 0.0, 0.0, 0.0, -1.0], labels.shape)
    np.testing.assert_array_equal(still.trajectory["action"][:, :steps], zero)
    arm_speed = np.abs(labels[..., :3]).max(axis=-1)
    assert np.all(arm_speed > 0.05), arm_speed  # the expert asks to move where the learner won't
    # where the expert does move the arm, the states part from the learner's at once
    assert not np.allclose(expert.trajectory["obs"]["proprio"][:, 1:steps, :3],
                           still.trajectory["obs"]["proprio"][:, 1:steps, :3], atol=1e-4)
    # β = 1 (Ross et al.'s first round): every step executes the labeller, so the rollout is
    # the expert's own — its states and its actions
    ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.full((n,), runner.EXPERT, jnp.int32),
           "beta": jnp.ones((n,))}
    mixed = runner.rollout(runner.relabelled(runner.ZERO_POLICY, scripted), env,
                           jax.random.key(6), n, steps, episodes=ep, context=ctx, record=True,
                           compiler_options=runner.FAST_COMPILE)
    for k in expert.trajectory["obs"]:
        np.testing.assert_allclose(mixed.trajectory["obs"][k], expert.trajectory["obs"][k],
                                   atol=1e-5, err_msg=k)
    np.testing.assert_allclose(mixed.trajectory["action"][:, :steps],
                               expert.trajectory["action"][:, :steps], atol=1e-6)
    with pytest.raises(ValueError, match="share a key"):  # β's draw and DART's noise
        runner.rollout(runner.relabelled(runner.ZERO_POLICY, scripted), env, jax.random.key(6),
                       n, steps, episodes=ep, record=True, compiler_options=runner.FAST_COMPILE,
                       context={**ctx, "action_noise": jnp.full((n,), 0.1)})


def test_phase_observer_follows_the_expert_plan_by_its_timeouts_on_a_still_arm(env):
    """`tasks.runner.phase_observer`: a learner holding still never reaches a waypoint, so the
    observer's phase machine advances by timeouts only. S13's plan (`s13_grab_dolls.py`):
    waypoint 0 has the default timeout of 60 steps, waypoint 1 a timeout of 40, waypoint 2 one
    of 60 — by hand, the phase after step i is 0 for i < 59, 1 for 59 ≤ i < 99, and 2 from
    step 99 to the end of the 150 steps. `benchmarks/failure_phases.py`'s read-outs of that
    record: the last phase, the first step of each phase, and the closest approach."""
    import importlib.util

    from tasks import runner

    n, steps = 4, 150
    ep = runner.sample_episodes(env, jax.random.key(8), n)
    observer = runner.phase_observer(env)
    assert runner.phase_observer(env) is observer  # cached: one program per skill
    res = runner.rollout(runner.relabelled(runner.ZERO_POLICY, observer), env,
                         jax.random.key(8), n, steps, episodes=ep,
                         context={"variation": jnp.asarray(ep.variation)}, record=True,
                         compiler_options=runner.FAST_COMPILE)
    phase = res.trajectory["action"][..., 0]
    want = np.where(np.arange(steps) < 59, 0, np.where(np.arange(steps) < 99, 1, 2))
    np.testing.assert_array_equal(phase, np.broadcast_to(want, (n, steps)))
    np.testing.assert_array_equal(res.trajectory["action"][..., 2:], 0.0)
    assert not res.success.any()
    # `reach`, the distance to the phase's waypoint: once the scene is still it stays put
    # within a phase, and the still arm is never within waypoint 0's tolerance of 3 cm (it
    # would have left phase 0 early). Phase 0 is not checked for constancy: the scene can
    # settle in it (on a 2-core AVX2 EPYC a doll of episode 1 moved its waypoint by 2.5 cm
    # between steps 30 and 45, float rounding in the contacts; on the AVX-512 one it did not).
    reach = res.trajectory["action"][..., 1]
    for lo, hi in ((60, 99), (100, steps)):
        np.testing.assert_allclose(reach[:, lo:hi], reach[:, lo:lo + 1].repeat(hi - lo, 1),
                                   atol=2e-3)
    assert np.all(reach[:, 1:59] > 0.03), reach[:, 1]

    spec = importlib.util.spec_from_file_location(
        "failure_phases", Path(__file__).resolve().parents[1] / "benchmarks/failure_phases.py")
    fp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fp)
    np.testing.assert_array_equal(fp.end_phases(phase, res.length), [2] * n)
    np.testing.assert_array_equal(fp.entry_steps(phase, res.length, 3), [[0, 59, 99, -1]] * n)
    # an episode that ended (succeeded) at step 70: its last phase is the one at step 69, and
    # it never entered phase 2
    short = np.asarray([70, steps])
    np.testing.assert_array_equal(fp.end_phases(phase[:2], short), [1, 2])
    np.testing.assert_array_equal(fp.entry_steps(phase[:2], short, 2), [[0, 59, -1], [0, 59, 99]])
    assert fp.shares([0, 2, 2, 1], 3) == [0.25, 0.25, 0.5, 0.0]
    # closest approach per phase: the minimum of `reach` over the steps taken in each phase
    # (step i acts in the phase before it: phase 0 for steps 0 … 59, 1 for 60 … 99)
    closest = fp.closest_per_phase(phase, reach, res.length, 3)
    np.testing.assert_allclose(closest[:, 0], reach[:, :60].min(1), rtol=1e-6)
    np.testing.assert_allclose(closest[:, 1], reach[:, 60:100].min(1), rtol=1e-6)
    np.testing.assert_allclose(closest[:, 2], reach[:, 100:].min(1), rtol=1e-6)
    assert np.all(np.isnan(closest[:, 3]))  # never entered
