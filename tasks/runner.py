"""Closed-loop, vmapped, jitted rollouts of a policy in a skill, sharded over host devices.

A policy is a pair of pure functions (brax-style):
- `init(params, context, state) -> carry` at the start of an episode;
- `apply(params, context, carry, state, key) -> (action [5], carry)` every step.
Both are written for one episode and vmapped here. `context` is the per-episode conditioning
(a pytree with a leading episode axis: e.g. the instruction embedding and routing weights);
`params` are shared by all episodes. Learned policies read only `state.obs`; scripted experts
also read the privileged `state.data` / `state.info`.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from tasks import obs as obs_lib
from tasks.core import SkillEnv, tree_where


class Policy(NamedTuple):
    init: Callable[..., Any]
    apply: Callable[..., tuple[jax.Array, Any]]
    # A name for what the two functions compute (their code is hashed separately), for the
    # store of exported rollout programs (`_exported`); None keeps the policy out of it.
    cache_id: str | None = None
    # True: the policy reads only `state.obs` (and `state.done`), as a learned policy does; its
    # programs are then given the state without `data` and `info` (fewer arguments per step).
    obs_only: bool = False
    # True: the policy sees the scene's object slots only, `obs.trim_slots(obs,
    # env.num_objects)`: the padding slots cut off, for a policy that masks them out anyway
    # (fewer tokens per step). Recorded trajectories keep all MAX_OBJECTS slots.
    scene_slots: bool = False


class Episodes(NamedTuple):
    """Host-side description of a batch of episodes: what each is asked to do."""

    keys: jax.Array  # [N] reset keys
    variation: np.ndarray  # [N] int
    instruction: list[str]  # [N] phrasing of each episode's instruction


class RolloutResult(NamedTuple):
    success: np.ndarray  # [N] bool
    length: np.ndarray  # [N] int, steps until done (max_steps if never done)
    nan: np.ndarray  # [N] bool, the simulation diverged
    variation: np.ndarray  # [N]
    instruction: list[str]
    trajectory: dict[str, np.ndarray] | None  # [N, T, ...] when recorded


def sample_episodes(env: SkillEnv, key: jax.Array, num_episodes: int,
                    split: str = "test") -> Episodes:
    """Variations uniformly (balanced), and a phrasing of each from `split`, per episode."""
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}")
    k_keys, k_var, k_phr = jax.random.split(key, 3)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_var)).ravel())
    nv = env.num_variations
    variation = np.concatenate([rng.permutation(nv) for _ in range(-(-num_episodes // nv))])
    variation = variation[:num_episodes]
    rng_p = np.random.default_rng(np.asarray(jax.random.key_data(k_phr)).ravel())
    instr = []
    for v in variation:
        var = env.variations[int(v)]
        pool = var.phrasings if split == "all" else getattr(var, split)
        instr.append(pool[int(rng_p.integers(len(pool)))])
    keys = jax.random.split(k_keys, num_episodes)
    return Episodes(keys=keys, variation=variation.astype(np.int32), instruction=instr)


@functools.cache
def expert_policy(env: SkillEnv) -> Policy:
    """The skill's scripted expert, acting for `context["variation"]`."""
    def init(params, context, state):
        return env.expert_init(state, context["variation"])

    def apply(params, context, carry, state, key):
        return env.expert(state, carry, context["variation"])

    return Policy(init, apply, f"expert/{env.skill_id}")


@functools.cache
def relabelled(learner: Policy, labeller: Policy) -> Policy:
    """DAgger's data collection (Ross et al. 2011): `learner` acts, `labeller` labels.

    Every step both see the same state: the learner's action is executed, the labeller's is
    what a recorded rollout stores as `action` (so the trajectory holds the states the learner
    visits, labelled with what the labeller would do there). The labeller keeps its own carry,
    advanced on those states (a scripted expert's phase machine follows the learner's progress
    through its waypoints, and moves on after a phase's timeout as it does when it acts itself).
    `params` are the learner's; `context` must hold what both read (for the agent and an
    expert: `instruction` and `variation`). With `context["beta"]` (a float in [0, 1]), each
    step executes the labeller's action instead with probability beta (Ross et al.'s mixture
    policy β·expert + (1 − β)·learner; the draw uses its own key, `fold_in(key, 1)`, so the
    learner's and labeller's keys are those of the unmixed rollout). Cached: the same pair
    gives the same object (one compile per skill and context structure).
    """
    def init(params, context, state):
        return (learner.init(params, context, state), labeller.init(None, context, state))

    def apply(params, context, carry, state, key):
        k_learn, k_label = jax.random.split(key)
        action, c_learn = learner.apply(params, context, carry[0], state, k_learn)
        label, c_label = labeller.apply(None, context, carry[1], state, k_label)
        if "beta" in context:
            if "action_noise" in context:  # `rollout` draws the noise from fold_in(key, 1) too
                raise ValueError("relabelled: context['beta'] and context['action_noise'] "
                                 "share a key; use one of them")
            take = jax.random.uniform(jax.random.fold_in(key, 1)) < context["beta"]
            action = jnp.where(take, label, action)
        return (action, label), (c_learn, c_label)

    cache_id = None
    if learner.cache_id is not None and labeller.cache_id is not None:
        cache_id = f"relabelled/{learner.cache_id}/{labeller.cache_id}"
    return Policy(init, apply, cache_id)


@functools.cache
def phase_observer(env: SkillEnv) -> Policy:
    """The skill's scripted expert as an observer: its phase machine advanced on the states it
    is shown, acting as the expert would; for `relabelled(learner, phase_observer(env))` with
    `record=True`, the recorded `action [5]` is `(phase, reach, 0, 0, 0)` instead of a label.

    `phase` is the expert's waypoint index after the step (`tasks.expert.follow`; the number of
    waypoints once it has passed the last): how far through its own plan the expert judges the
    episode to be. The machine advances when the TCP holds at a waypoint or when that
    waypoint's timeout runs out, so a phase can be passed by waiting; a learner that never
    reaches a waypoint without a timeout leaves the observer there. `reach` (m) is the length
    of the arm displacement the expert commands there, `|a[:3]| · max_dpos`: for a
    `follow`-based phase the distance from the TCP to the phase's waypoint, exact below
    `max_dpos` (6 cm) per axis and a lower bound beyond (the action is clipped). For skills
    whose expert carry has a `phase` (every skill's expert)."""
    expert = expert_policy(env)

    def apply(params, context, carry, state, key):
        action, new = expert.apply(params, context, carry, state, key)
        reach = jnp.linalg.norm(action[:3]) * env.embodiment.max_dpos
        report = jnp.zeros((5,), jnp.float32).at[0].set(new["phase"].astype(jnp.float32))
        return report.at[1].set(reach), new

    return Policy(expert.init, apply, f"phase_observer/{env.skill_id}")


def _no_carry(params, context, state):
    return ()


def _zero_apply(params, context, carry, state, key):
    return jnp.zeros((5,)).at[4].set(-1.0), carry


def _random_apply(params, context, carry, state, key):
    return jax.random.uniform(key, (5,), minval=-1.0, maxval=1.0), carry


ZERO_POLICY = Policy(_no_carry, _zero_apply, "zero")  # holds still, gripper open
RANDOM_POLICY = Policy(_no_carry, _random_apply, "random")  # uniform actions in [-1, 1]

EXPERT, ZERO, RANDOM = 0, 1, 2

# XLA compile options for rollouts run once (`rollout(compiler_options=...)`): less compile,
# slower run.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@functools.cache
def scripted_policy(env: SkillEnv) -> Policy:
    """Expert, zero or random per episode, by `context["mode"]` (EXPERT / ZERO / RANDOM).

    One program serves every baseline of `tasks.check` (and the demonstrations), so a skill
    compiles once for all of them. The expert acts for `context["variation"]`.
    """
    def init(params, context, state):
        return env.expert_init(state, context["variation"])

    def apply(params, context, carry, state, key):
        a_exp, carry_exp = env.expert(state, carry, context["variation"])
        a_zero, _ = _zero_apply(params, context, carry, state, key)
        a_rand, _ = _random_apply(params, context, carry, state, key)
        action = jnp.stack([a_exp, a_zero, a_rand])[context["mode"]]
        return action, carry_exp

    return Policy(init, apply, f"scripted/{env.skill_id}")


def _mesh(n: int) -> jax.sharding.Mesh | None:
    devs = jax.devices()
    k = len(devs)
    while k > 1 and n % k:
        k -= 1
    if k <= 1:
        return None
    return jax.make_mesh((k,), ("batch",), axis_types=(jax.sharding.AxisType.Auto,),
                         devices=devs[:k])


@functools.lru_cache(maxsize=32)
def _replicated(env: SkillEnv, mesh: jax.sharding.Mesh):
    return jax.device_put(env.mjx_model, NamedSharding(mesh, P()))


def _batch_constraint(tree: Any, mesh: jax.sharding.Mesh | None) -> Any:
    """Pin every leaf (leading episode axis) to the batch sharding, so that each program's
    outputs enter the next program as its inputs were laid out (no reshard, no recompile)."""
    if mesh is None:
        return tree
    s = NamedSharding(mesh, P("batch"))
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, s), tree)


# ----- the rollout's programs ----------------------------------------------------------------
# A rollout is four programs, each vmapped over episodes, driven step by step from Python:
#   reset(model, keys, variation) -> (state, key, t)            per skill
#   init(params, context, state) -> carry                        per skill and policy
#   act(params, context, carry, state, key, t, max_steps)
#       -> {action, carry, key[, noise key][, recorded obs and action]}  per skill and policy
#   step(model, state, t, action, max_steps[, noise, noise key]) -> (state, t)   per skill
# The skill's MJX programs (reset, step: nearly all of a rollout's compile) do not depend on
# the policy, so a skill's scripted-expert rollouts (demonstrations) and every agent's
# rollouts (evaluation) share them; a new policy costs only its own small programs (measured
# 2026-12-19 on S6 / S11 / S13: 1.4–2.4 s of compile, against 25–48 s for the whole rollout
# compiled as one `while_loop` program as before). An episode that is done (or has run
# `max_steps` steps) is held: `step` keeps its state and count, `act` records zeros for it.
# For scripted policies the results equal the fused engine's (`rollout(engine="fused")`, one
# `while_loop` program) bit for bit: success, lengths, recorded trajectories
# (`tests/test_rollout_engine.py`). A learned policy's actions differ at rounding level, as XLA
# compiles the policy differently inside a loop; contacts can amplify that (S6 / S11 / S13
# oracle agents, 200 episodes each: the same successes and lengths in both engines).


@functools.lru_cache(maxsize=64)
def _env_fns(env: SkillEnv, mesh: jax.sharding.Mesh | None) -> dict[str, Callable]:
    """The skill's `reset` and `step` (unjitted, vmapped)."""

    def reset_one(model, key, variation):
        k_reset, k_run = jax.random.split(key)
        return env._reset(model, k_reset, variation), k_run, jnp.zeros((), jnp.int32)

    def step_one(model, state, t, action, max_steps, noise=None, noise_key=None):
        if noise is not None:  # DART noise (see `act_one`), added here as in one program
            eps = noise * jax.random.normal(noise_key, action.shape)
            action = action + eps.at[-1].set(0.0)
        active = (t < max_steps) & ~state.done
        new = env._step(model, state, action)
        return tree_where(active, new, state), jnp.where(active, t + 1, t)

    def reset(model, keys, variation):
        return _batch_constraint(jax.vmap(reset_one, (None, 0, 0))(model, keys, variation), mesh)

    def step(model, state, t, action, max_steps):
        out = jax.vmap(step_one, (None, 0, 0, 0, None))(model, state, t, action, max_steps)
        return _batch_constraint(out, mesh)

    def noisy_step(model, state, t, action, max_steps, noise, noise_key):
        out = jax.vmap(step_one, (None, 0, 0, 0, None, 0, 0))(model, state, t, action,
                                                               max_steps, noise, noise_key)
        return _batch_constraint(out, mesh)

    return {"reset": reset, "step": step, "noisy_step": noisy_step}


def _policy_view(env: SkillEnv, policy: Policy, state):
    """The state as `policy` sees it (`Policy.scene_slots`)."""
    if not policy.scene_slots:
        return state
    return state.replace(obs=obs_lib.trim_slots(state.obs, env.num_objects))


@functools.lru_cache(maxsize=64)
def _policy_fns(env: SkillEnv, policy: Policy, record: bool,
                mesh: jax.sharding.Mesh | None) -> dict[str, Callable]:
    """The policy's `init` and `act` on the skill's states (unjitted, vmapped)."""

    def act_one(params, context, carry, state, k, t, max_steps):
        k, k_act = jax.random.split(k)
        action, carry = policy.apply(params, context, carry, _policy_view(env, policy, state),
                                     k_act)
        label = action
        if isinstance(action, tuple):  # (executed, recorded): see `relabelled`
            action, label = action
        # DART-style noise injection (Laskey et al. 2017): with `context["action_noise"]` (σ
        # per episode) the arm commands executed are the policy's plus N(0, σ²) (the gripper
        # command is not perturbed), and the recorded action is the policy's own. The noise
        # is drawn and added in `noisy_step` from the key returned here: with the sum in the
        # same program as the step that consumes it, it rounds as in the fused engine.
        out = {"action": action, "carry": carry, "key": k}
        if isinstance(context, dict) and "action_noise" in context:
            out["noise_key"] = jax.random.fold_in(k_act, 1)
        if record:
            active = (t < max_steps) & ~state.done
            out["rec"] = {"obs": jax.tree.map(lambda x: jnp.where(active, x, jnp.zeros_like(x)),
                                              state.obs),
                          "action": jnp.where(active, label, jnp.zeros_like(label))}
        return out

    def init(params, context, state):
        return _batch_constraint(jax.vmap(policy.init, (None, 0, 0))(
            params, context, _policy_view(env, policy, state)), mesh)

    def act(params, context, carry, state, k, t, max_steps):
        out = jax.vmap(act_one, (None, 0, 0, 0, 0, 0, None))(params, context, carry, state, k,
                                                              t, max_steps)
        return _batch_constraint(out, mesh)

    return {"init": init, "act": act}


@functools.lru_cache(maxsize=64)
def _fused_program(env: SkillEnv, policy: Policy, max_steps: int, record: bool,
                   options: tuple = ()):
    """`rollout(engine="fused")`: the whole rollout as one jitted program per (skill, policy,
    horizon, record, XLA compile options) — the engine before 2026-12-19, kept as the reference
    the step-wise engine is tested and benchmarked against (`tests/test_rollout_engine.py`,
    `benchmarks/rollout_engine.py`). Not in the store of exported programs, and not locked.

    Each episode runs in a `lax.while_loop` that stops when it is done; under `vmap` the loop
    runs until every episode of the batch is done and freezes the finished ones, so a batch
    costs as many steps as its longest episode, not always `max_steps`.
    """

    def one(model, params, context, key, variation):
        k_reset, k_run = jax.random.split(key)
        state = env._reset(model, k_reset, variation)
        carry = policy.init(params, context, _policy_view(env, policy, state))
        buf = None
        if record:
            zeros = lambda x: jnp.zeros((max_steps,) + x.shape, x.dtype)  # noqa: E731
            buf = {"obs": jax.tree.map(zeros, state.obs),
                   "action": jnp.zeros((max_steps, env.action_size))}

        def cond(c):
            state, _, t, _, _ = c
            return (t < max_steps) & ~state.done

        # DART-style noise injection (Laskey et al. 2017): with `context["action_noise"]` (σ
        # per episode) the arm commands executed are the policy's plus N(0, σ²) (the gripper
        # command is not perturbed), and the recorded action is the policy's own.
        noise = context.get("action_noise") if isinstance(context, dict) else None

        def body(c):
            state, carry, t, k, buf = c
            k, k_act = jax.random.split(k)
            action, carry = policy.apply(params, context, carry,
                                         _policy_view(env, policy, state), k_act)
            label = action
            if isinstance(action, tuple):  # (executed, recorded): see `relabelled`
                action, label = action
            if record:
                buf = {"obs": jax.tree.map(lambda b, x: b.at[t].set(x), buf["obs"], state.obs),
                       "action": buf["action"].at[t].set(label)}
            executed = action
            if noise is not None:
                eps = noise * jax.random.normal(jax.random.fold_in(k_act, 1), action.shape)
                executed = action + eps.at[-1].set(0.0)
            return env._step(model, state, executed), carry, t + 1, k, buf

        final, _, length, _, buf = jax.lax.while_loop(
            cond, body, (state, carry, jnp.zeros((), jnp.int32), k_run, buf))
        res = {"success": final.metrics["success"], "nan": final.metrics["nan"],
               "length": length}
        if record:
            res["trajectory"] = buf
        return res

    batched = jax.vmap(one, in_axes=(None, None, 0, 0, 0))
    return jax.jit(batched, compiler_options=dict(options) or None)


@functools.lru_cache(maxsize=256)
def _jitted(fn: Callable, options: tuple = (), donate: tuple = ()) -> Callable:
    return jax.jit(fn, compiler_options=dict(options) or None, donate_argnums=donate)


def lock_dir(cache: str | Path) -> Path:
    """Where `_first_call_lock` keeps its lock files: beside the cache directory (not in it,
    which belongs to JAX)."""
    cache = Path(cache)
    return cache.with_name(cache.name + ".locks")


_called: set = set()  # (program, argument shapes) this process has already run


@contextlib.contextmanager
def _first_call_lock(skill_id: str, fn, args):
    """Across processes sharing the persistent compilation cache, one compiles a skill's
    rollout programs at a time, the first rollout of each (skill, policy, argument shapes)
    holding the skill's exclusive lock while it finds or compiles its programs.

    `train.py --method-processes 2` runs two methods' streams side by side, in step: without
    the lock both compile the same programs at once (a skill's MJX programs cost 20–50 s of
    compile, and two compiles on 2 cores take as long as the stage saved). With it the second
    process waits, then loads the programs from the cache. Since the step-wise engine
    (2026-12-19) a skill's MJX programs are usually compiled once, by its demonstrations, and an
    agent's first rollout of the skill compiles only the policy's two small programs. Calls
    after the first, and processes without a cache directory, do not lock.
    """
    sig = (id(fn), tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(args)
                         if hasattr(x, "shape")))
    cache = jax.config.jax_compilation_cache_dir
    if sig in _called or not cache:
        yield
        return
    import fcntl

    locks = lock_dir(cache)
    locks.mkdir(parents=True, exist_ok=True)
    fd = os.open(locks / f"rollout-{skill_id}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:  # free: no wait to count
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # another process is compiling it: wait, and count the wait
            t0 = time.perf_counter()
            fcntl.flock(fd, fcntl.LOCK_EX)
            from sc_jax import runtime

            runtime.add_lock_wait(time.perf_counter() - t0)
        yield
        _called.add(sig)
    finally:
        os.close(fd)  # releases the lock


# ----- exported programs: a cached rollout without tracing ---------------------------------
# A persistent-cache hit still traces and lowers a program to form its key: 10–18 s for an MJX
# skill's fused rollout (`sc_jax.runtime.compile_clock`; the S13 expert rollout: 15.7 s in a
# fresh process with the program in the cache, 2.7 s from its exported form). So the first
# process to run one of a rollout's programs also stores it exported (`jax.export`, StableHLO)
# under a key of everything the trace depends on, and later processes load that and go
# straight to the (cached) XLA compile.
# A new code version makes every stored program unreachable (the key hashes the source), so the
# store is bounded: loading a program marks it used (mtime), and storing one removes the least
# recently used beyond `exports_budget()` (`SC_JAX_EXPORTS_MAX_MB`, default 512; the `make demo`
# programs take 21 MB).
_programs: dict[str, Callable] = {}
EXPORTS_MAX_MB = 512.0  # default budget of the store


def exports_budget() -> int:
    """The store's budget in bytes: `SC_JAX_EXPORTS_MAX_MB` megabytes, else 512."""
    raw = os.environ.get("SC_JAX_EXPORTS_MAX_MB", "").strip()
    try:
        mb = float(raw) if raw else EXPORTS_MAX_MB
    except ValueError:
        raise ValueError(
            f"SC_JAX_EXPORTS_MAX_MB must be a number of megabytes, not {raw!r}") from None
    if not mb >= 0 or mb == float("inf"):
        raise ValueError(f"SC_JAX_EXPORTS_MAX_MB must be finite and ≥ 0, not {raw!r}")
    return int(mb * 2**20)


def prune_exports(directory: str | Path, max_bytes: int | None = None,
                  keep: Path | None = None) -> list[Path]:
    """Delete the least recently used `*.jaxexport` files of `directory` until the rest fit in
    `max_bytes` (default `exports_budget()`; `keep`, the file just stored, stays); returns
    what was deleted."""
    max_bytes = exports_budget() if max_bytes is None else max_bytes
    entries = []
    for f in Path(directory).glob("*.jaxexport"):
        try:
            st = f.stat()
        except FileNotFoundError:  # another process pruned it
            continue
        entries.append((st.st_mtime, f.name, f, st.st_size))
    total = sum(e[3] for e in entries)
    removed = []
    for _, _, f, size in sorted(entries):
        if total <= max_bytes:
            break
        if keep is not None and f == keep:
            continue
        f.unlink(missing_ok=True)
        total -= size
        removed.append(f)
    return removed


def exports_dir(cache: str | Path) -> Path:
    """Where exported rollout programs are kept: beside the compilation cache directory."""
    cache = Path(cache)
    return cache.with_name(cache.name + ".exports")


@functools.cache
def _code_digest() -> str:
    """sha256 of what a traced rollout depends on besides its arguments: the source of `tasks`
    and `sc_jax`, the versions of jax, jaxlib, mujoco and MJX, XLA flags and JAX's numerics."""
    import hashlib
    import importlib.metadata as md

    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for pkg in ("tasks", "sc_jax"):
        for f in sorted((root / pkg).rglob("*")):
            if f.is_file() and "__pycache__" not in f.parts:
                h.update(str(f.relative_to(root)).encode())
                h.update(f.read_bytes())
    for dist in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            h.update(f"{dist}={md.version(dist)}".encode())
        except md.PackageNotFoundError:
            h.update(f"{dist}=?".encode())
    h.update(os.environ.get("XLA_FLAGS", "").encode())
    h.update(f"x64={jax.config.jax_enable_x64} "
             f"precision={jax.config.jax_default_matmul_precision}".encode())
    return h.hexdigest()


@functools.lru_cache(maxsize=64)
def _scene_digest(skill: SkillEnv) -> str:
    import hashlib

    return hashlib.sha256(skill.build_xml().encode()).hexdigest()


_EXPORT_MAGIC = b"SCJX2\n"  # file layout: magic, 8-byte length, pickled output tree, StableHLO


def _exported(skill: SkillEnv, name: str, fn: Callable, call: tuple, options: tuple = (),
              donate: tuple = ()):
    """The program `fn` (one of a rollout's four, named `name`: which program, and for the
    policy's, the policy's `cache_id`) loaded from its exported form for arguments like
    `call`, stored on first use; None where that is off: no compilation cache directory, or no
    `flatbuffers` (which `jax.export` serialisation needs). The stored form takes and returns
    flat leaves (an MJX state is a custom pytree, which export does not serialise); the
    output's tree structure is stored beside it, pickled. A stored form that does not load is
    made again. `options` (XLA compile options) apply to the compile of the loaded form only:
    the stored form is traced without them (`jax.jit` refuses options on a nested jit), so it
    is one for any options. Returns a function of the same arguments as `fn`.
    """
    cache = jax.config.jax_compilation_cache_dir
    if not cache:
        return None
    try:
        import flatbuffers  # noqa: F401 - what `jax.export` serialisation needs
        from jax import export
    except ImportError:
        return None
    import hashlib
    import pickle
    import re

    leaves, tree = jax.tree.flatten(call)
    spec = [(x.shape, str(x.dtype), str(getattr(x, "sharding", None))) for x in leaves]
    # The tree's text holds the model's static fields, its NumPy arrays as wrapper objects
    # named by address: those differ between processes, and the arrays are the model's, which
    # the scene's MJCF (hashed) determines.
    structure = re.sub(r" at 0x[0-9a-f]+", "", str(tree))
    key = hashlib.sha256(repr((_code_digest(), skill.skill_id, _scene_digest(skill), name,
                               structure, spec)).encode()).hexdigest()[:32]
    prog = _programs.get((key, options, donate))
    if prog is not None:
        return prog
    path = exports_dir(cache) / f"{skill.skill_id}-{key}.jaxexport"
    exp = out_tree = None
    if path.exists():
        try:
            raw = path.read_bytes()
            if not raw.startswith(_EXPORT_MAGIC):
                raise ValueError("not an exported rollout program")
            at = len(_EXPORT_MAGIC)
            size = int.from_bytes(raw[at:at + 8], "little")
            out_tree = pickle.loads(raw[at + 8:at + 8 + size])
            exp = export.deserialize(bytearray(raw[at + 8 + size:]))
        except Exception:  # noqa: BLE001 - a torn or stale file (or pruned): export again
            exp = None
        else:
            try:
                os.utime(path)  # used now: what `prune_exports` removes last
            except OSError:
                pass
    if exp is None:
        trees = []

        def flat_fn(*xs):
            out, out_def = jax.tree.flatten(fn(*jax.tree.unflatten(tree, xs)))
            trees.append(out_def)
            return out

        blob = export.export(jax.jit(flat_fn))(
            *[jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None))
              for x in leaves]).serialize()
        out_tree = trees[0]
        tree_blob = pickle.dumps(out_tree)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(_EXPORT_MAGIC + len(tree_blob).to_bytes(8, "little") + tree_blob + blob)
        os.replace(tmp, path)
        prune_exports(path.parent, keep=path)
        # Run what a later process will load, so that both compile the same module (and the
        # second finds it in the compilation cache).
        exp = export.deserialize(bytearray(blob))
    # Called with `fn`'s arguments, flattened inside the jit (its C++ dispatch, not Python).
    prog = jax.jit(lambda *args: jax.tree.unflatten(out_tree, exp.call(*jax.tree.leaves(args))),
                   compiler_options=dict(options) or None, donate_argnums=donate)
    _programs[(key, options, donate)] = prog
    return prog


def rollout(
    policy: Policy,
    skill: SkillEnv,
    key: jax.Array,
    num_episodes: int,
    max_steps: int = 150,
    *,
    params: Any = None,
    context: Any | Callable[[Episodes], Any] | None = None,
    split: str = "test",
    episodes: Episodes | None = None,
    record: bool = False,
    compiler_options: dict[str, Any] | None = None,
    engine: str = "steps",
    fast_reset: bool = True,
) -> RolloutResult:
    """Run `num_episodes` episodes of `skill` under `policy`, vmapped, for `max_steps` steps.

    Args:
      policy: `Policy(init, apply)`.
      skill: the environment (`tasks.make(...)`).
      key: PRNG key; the same key gives the same episodes and results.
      num_episodes: batch size.
      max_steps: episode cap (paper: 150).
      params: policy parameters shared by every episode (a jit argument: new values of the
        same shapes do not recompile).
      context: per-episode conditioning pytree `[N, ...]`, or a function of the sampled
        `Episodes` returning it; default `{"variation": [N]}` (enough for experts).
      split: instruction phrasings to sample (`test` = held out, `train`, `all`).
      episodes: explicit episodes (overrides `key`-based sampling).
      record: also return the trajectory: `obs` and `action`, each `[N, max_steps, ...]`, valid
        for the first `length[i]` steps of episode i (the step that ended it included). A
        policy whose `apply` returns `((executed, recorded), carry)` (`relabelled`) executes
        the first and records the second.
      compiler_options: XLA compile options of the program (`jax.jit(compiler_options=...)`);
        a new set of options is a new compile. `FAST_COMPILE` (backend optimisation level 0)
        halves the backend compile and runs slower (2026-12-18, S11's 16 recorded expert
        episodes: backend 42 → 21 s, run 1.2 → 5.5 s): for short rollouts run once, as in
        tests. Results agree with the default level's to rounding, amplified by contacts.
      engine: `"steps"` (default): the rollout's four programs (the skill's reset and step, the
        policy's init and act; see above) driven step by step from Python, every 4 steps
        stopping once no episode runs, so that a skill's MJX programs serve every policy.
        `"fused"`: the rollout as one `while_loop` program per skill and policy (the engine
        before 2026-12-19; the reference of `tests/test_rollout_engine.py` and
        `benchmarks/rollout_engine.py`). Scripted policies give the same numbers bit for bit
        in both; a learned policy's actions differ at rounding level (XLA compiles it
        differently inside the loop), which contacts can amplify.
      fast_reset: (`"steps"` engine) compile the skill's `reset` program with `FAST_COMPILE`
        whatever `compiler_options` say: it runs once per rollout. Measured 2026-12-20 (S6 / S13,
        200 episodes): backend compile 12.7 / 11.8 s → 4.3 / 3.6 s, run 7 / 9 ms → 18 / 22 ms;
        the initial states agree with the default level's to rounding (at most 8.4e-6), not
        bit for bit. False compiles it as the other programs (`tests/test_rollout_engine.py`
        compares the engines bit for bit with it).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be at least 1, got {max_steps}")
    if episodes is None:
        episodes = sample_episodes(skill, key, num_episodes, split)
    n = len(episodes.variation)
    if callable(context):
        context = context(episodes)
    if context is None:
        context = {"variation": jnp.asarray(episodes.variation)}
    variation = jnp.asarray(episodes.variation)
    keys = episodes.keys
    model = skill.mjx_model
    mesh = _mesh(n)
    if mesh is not None:
        shard, rep = NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())
        keys = jax.device_put(keys, shard)
        context = jax.tree.map(lambda x: jax.device_put(jnp.asarray(x), shard), context)
        variation = jax.device_put(variation, shard)
        model = _replicated(skill, mesh)
        params = jax.device_put(params, rep)
    options = tuple(sorted((compiler_options or {}).items()))
    if engine == "fused":
        out = jax.device_get(_fused_program(skill, policy, max_steps, record, options)(
            model, params, context, keys, variation))
    elif engine == "steps":
        reset_options = (tuple(sorted({**dict(options), **FAST_COMPILE}.items()))
                         if fast_reset else options)
        out = _steps_rollout(skill, policy, mesh, model, params, context, keys, variation,
                             max_steps, record, options, reset_options)
    else:
        raise ValueError(f"engine must be 'steps' or 'fused', not {engine!r}")
    return RolloutResult(
        success=np.asarray(out["success"]),
        length=np.asarray(out["length"]),
        nan=np.asarray(out["nan"]),
        variation=episodes.variation,
        instruction=episodes.instruction,
        trajectory=out.get("trajectory"),
    )


def _steps_rollout(skill: SkillEnv, policy: Policy, mesh, model, params, context, keys,
                   variation, max_steps: int, record: bool, options: tuple,
                   reset_options: tuple) -> dict:
    """`rollout(engine="steps")` on placed arguments: `{success, nan, length[, trajectory]}`
    on the host."""
    env_fns, pol_fns = _env_fns(skill, mesh), _policy_fns(skill, policy, record, mesh)
    horizon = jnp.asarray(max_steps, jnp.int32)
    if mesh is not None:
        horizon = jax.device_put(horizon, NamedSharding(mesh, P()))
    pol_id = None if policy.cache_id is None else f"{policy.cache_id}/record={record}"

    progs: dict[str, Callable] = {}  # found once: every step's arguments have the same shapes

    def run(name, fns, cache_id, *call, donate=(), opts=options):
        prog = progs.get(name)
        if prog is None:
            if cache_id is not None:
                prog = _exported(skill, f"{name}/{cache_id}", fns[name], call, opts, donate)
            if prog is None:
                prog = _jitted(fns[name], opts, donate)
            progs[name] = prog
        return prog(*call)

    with _first_call_lock(skill.skill_id, _jitted(pol_fns["act"], options), (params, context)):
        state, k, t = run("reset", env_fns, "env", model, keys, variation, opts=reset_options)
        seen = (lambda s: s.replace(data=None, info={})) if policy.obs_only else (lambda s: s)
        carry = run("init", pol_fns, pol_id, params, context, seen(state))
        recorded = []
        for i in range(max_steps):
            out = run("act", pol_fns, pol_id, params, context, carry, seen(state), k, t, horizon)
            carry, k = out["carry"], out["key"]
            if record:
                recorded.append(out["rec"])
            if "noise_key" in out:
                state, t = run("noisy_step", env_fns, "env", model, state, t, out["action"],
                               horizon, context["action_noise"], out["noise_key"],
                               donate=(1, 2))
            else:
                state, t = run("step", env_fns, "env", model, state, t, out["action"], horizon,
                               donate=(1, 2))
            # Every 4 steps, stop once no episode is running (a finished batch costs no more
            # steps; the held episodes would not change).
            if i % 4 == 3 and not np.any(jax.device_get((t < max_steps) & ~state.done)):
                break
    out = jax.device_get({"success": state.metrics["success"], "nan": state.metrics["nan"],
                          "length": t})
    if record:
        steps = jax.device_get(recorded)

        def stack(*xs):
            a = np.stack(xs, axis=1)  # [N, steps run, ...]
            pad = np.zeros((a.shape[0], max_steps - a.shape[1]) + a.shape[2:], a.dtype)
            return np.concatenate([a, pad], axis=1)

        out["trajectory"] = jax.tree.map(stack, *steps)
    return out
