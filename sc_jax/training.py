"""Jit-compiled behaviour cloning: on-device sample sets, one jitted epoch, a generic loss.

An epoch is ONE jitted call: a `lax.scan` over the minibatches of a fresh shuffle (the key is
threaded explicitly), each an optax update of the *trainable* pytree only — the frozen pytree
(the backbone) is an argument that is never differentiated. The loss is the caller's:

    loss_fn(trainable, frozen, batch: Batch, key) -> (loss, metrics: dict of scalars)

so the per-skill oracle (`bc_loss`: trainable = adapters), pretraining (trainable = the base
parameters) and the SkillsCrafter trainer (trainable = (A_t, B_t, H_t), loss CE + λ·SOT +
λ_s·L_s) share one epoch function.

Fixed shapes: a `Samples` set is padded to a `capacity` (a power of two ≥ 1024 samples by
default), and the scan runs `capacity // batch_size` steps of which only the first
`ceil(count / batch_size)` update (`lax.cond`; the others cost nothing), so every skill whose
sample count falls in the same bucket reuses one compiled epoch. Padded samples have weight 0.
The object slots are cut to the ones the skill's objects fill (`to_device`, bucketed to 1, 2, 4
or 8): the policy masks padded slots out, so only the work changes. The minibatch is sharded
over the host devices (`jax.sharding`) when that divides it.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sc_jax import policy as policy_lib
from sc_jax import text as text_lib
from tasks import obs as obs_lib

MIN_CAPACITY = 1024


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation of one training run (SPEC §7: Adam, lr 1e-4, 4 epochs)."""

    lr: float = 1e-4
    epochs: int = 4
    batch_size: int = 128
    trace_weight: float = 0.0  # weight of the auxiliary end-effector trace loss
    seed: int = 0
    shard: bool = True  # split each minibatch over the host devices
    # Decay d of an exponential moving average of the trainable weights, taken as the stage's
    # result instead of the last iterate (`with_ema`); 0: the last iterate (SPEC §7, this
    # default and the `paper` preset's). A departure from SPEC that the `demo` preset takes
    # (0.99, `train.presets`): measured in `reports/ema_oracle.md`.
    ema: float = 0.0
    # Half-range (m) of a random rigid shift of each training sample's scene in the table
    # plane (`shift_scenes`); 0: none (SPEC §7 has no augmentation; a departure when set).
    shift: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"TrainConfig.ema must be in [0, 1), got {self.ema}")
        check_shift(self.shift, "TrainConfig.shift")


@struct.dataclass
class Samples:
    """A behaviour-cloning sample set, on device. `N` = capacity, `M` = instruction table rows.

    Sample i is the observation of one demonstration step t, its instruction, and the targets
    a_t … a_{t+z−1} (`valid` masks steps past the episode end) and the trace
    p_{t+1} … p_{t+z} − p_t (`trace_valid`).
    """

    proprio: jax.Array  # [N, 12]
    objects: jax.Array  # [N, S, OBJECT_DIM]: S ≤ MAX_OBJECTS slots (`to_device`'s `slots`)
    mask: jax.Array  # [N, S]
    instruction: jax.Array  # [N] int32 row of `embeddings`
    embeddings: jax.Array  # [M, text_dim] templated-instruction embeddings
    actions: jax.Array  # [N, z, 5]
    valid: jax.Array  # [N, z]
    trace: jax.Array  # [N, z, 3] metres
    trace_valid: jax.Array  # [N, z]
    weight: jax.Array  # [N] 1 for a real sample, 0 for padding
    count: jax.Array  # [] int32 number of real samples (they come first)

    @property
    def capacity(self) -> int:
        return int(self.weight.shape[0])


@struct.dataclass
class Batch:
    """A minibatch `[B, ...]`: what a loss function sees."""

    obs: dict[str, jax.Array]
    instruction: jax.Array  # [B, text_dim] embeddings
    instruction_id: jax.Array  # [B] row of Samples.embeddings
    actions: jax.Array  # [B, z, 5]
    valid: jax.Array  # [B, z]
    trace: jax.Array  # [B, z, 3]
    trace_valid: jax.Array  # [B, z]
    weight: jax.Array  # [B]


@struct.dataclass
class TrainState:
    trainable: Any
    opt_state: Any
    step: jax.Array  # [] int32 optimiser steps taken


# ----- building sample sets ------------------------------------------------------------------
def episode_samples(demos, chunk: int) -> dict[str, np.ndarray]:
    """Targets of every row of a `tasks.dataset.Demos`: `actions [S, z, 5]`, `valid [S, z]`,
    `trace [S, z, 3]`, `trace_valid [S, z]`, and `episode [S]`."""
    ep = demos.episode_of_step()
    s = demos.num_steps
    start = demos.episode_start[ep]
    end = start + demos.episode_length[ep]  # one past the episode's last row
    rows = np.arange(s)[:, None] + np.arange(chunk)[None, :]  # [S, z]: t … t+z−1
    valid = rows < end[:, None]
    actions = demos.action[np.minimum(rows, end[:, None] - 1)]
    nxt = rows + 1  # p_{t+1} … p_{t+z}; the observation after the last step is not recorded
    trace_valid = nxt < end[:, None]
    tcp = demos.proprio[:, :3]
    trace = tcp[np.minimum(nxt, end[:, None] - 1)] - tcp[:, None, :]
    return {"actions": actions.astype(np.float32), "valid": valid.astype(np.float32),
            "trace": trace.astype(np.float32), "trace_valid": trace_valid.astype(np.float32),
            "episode": ep}


def instruction_texts(demos) -> list[str]:
    """Per-episode templated instructions (SPEC §1) of a dataset."""
    emb = demos.meta.get("embodiment")
    if emb is None:
        raise ValueError(f"{demos.skill_id}: dataset meta has no 'embodiment'; regenerate it")
    return [text_lib.prompt(emb, i) for i in demos.instruction]


def host_samples(datasets: list, encoder, chunk: int) -> dict[str, np.ndarray]:
    """Concatenated host arrays of `Samples` (unpadded) from one or more `Demos`.

    `encoder` is a `TextEncoder` (or anything with `encode(list[str]) -> [N, D]`).
    """
    texts: dict[str, int] = {}
    parts = []
    for d in datasets:
        if d.num_steps == 0:
            raise ValueError(f"{d.skill_id}: the dataset has no steps")
        tgt = episode_samples(d, chunk)
        ids = np.array([texts.setdefault(t, len(texts)) for t in instruction_texts(d)])
        parts.append({"proprio": d.proprio, "objects": d.objects, "mask": d.mask,
                      "instruction": ids[tgt.pop("episode")].astype(np.int32), **tgt})
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["embeddings"] = np.asarray(encoder.encode(list(texts)), np.float32)
    return out


def bucket(n: int, minimum: int = MIN_CAPACITY) -> int:
    """The smallest power of two ≥ max(n, minimum): sample-set capacities and table sizes."""
    return max(minimum, 1 << max(0, math.ceil(math.log2(max(n, 1)))))


def used_slots(mask: np.ndarray) -> int:
    """1 + the last object slot that holds a real object in any row of `mask [N, S]` (0: none)."""
    used = np.flatnonzero(np.any(np.asarray(mask) > 0, axis=0))
    return int(used[-1]) + 1 if used.size else 0


def to_device(host: dict[str, np.ndarray], capacity: int | None = None,
              table_rows: int | None = None, sharding: NamedSharding | None = None,
              slots: int | None = None) -> Samples:
    """Pad host arrays (`host_samples`) to `capacity` rows and put them on device(s).

    Args:
      host: the arrays of `host_samples`.
      capacity: padded sample count (default `bucket(count)`); must be ≥ the count.
      table_rows: padded instruction-table rows (default `bucket(M, 16)`).
      sharding: where the arrays live (default: replicated over all local devices).
      slots: object slots kept (default `bucket(used_slots(mask), 1)`, at most MAX_OBJECTS:
        1, 2, 4 or 8, so that the skills share a few compiled shapes; a skill with four
        objects trains on 4 of the 8 slots); must cover every slot holding a real object. The
        policy masks padded slots out, so the cut changes nothing but the work: a LoRA epoch
        on 4-object samples ran 1.24× as fast in 4 slots as in 8
        (`benchmarks/train_variants.py`, `reports/train_variants.json`).
    """
    used = used_slots(host["mask"])
    slots = min(obs_lib.MAX_OBJECTS, bucket(used, 1)) if slots is None else slots
    if not used <= slots <= host["mask"].shape[1]:
        raise ValueError(f"slots {slots}: the samples hold objects in slots 0 … {used - 1} "
                         f"of {host['mask'].shape[1]}")
    host = {**host, "objects": host["objects"][:, :slots], "mask": host["mask"][:, :slots]}
    n = int(host["proprio"].shape[0])
    capacity = bucket(n) if capacity is None else capacity
    if capacity < n:
        raise ValueError(f"capacity {capacity} < {n} samples")
    m = host["embeddings"].shape[0]
    table_rows = bucket(m, 16) if table_rows is None else table_rows
    if table_rows < m:
        raise ValueError(f"table_rows {table_rows} < {m} instructions")

    def pad(x, rows):
        return np.concatenate([x, np.zeros((rows - x.shape[0],) + x.shape[1:], x.dtype)])

    arrays = {k: pad(v, capacity) for k, v in host.items() if k != "embeddings"}
    arrays["embeddings"] = pad(host["embeddings"], table_rows)
    arrays["weight"] = pad(np.ones((n,), np.float32), capacity)
    arrays["count"] = np.asarray(n, np.int32)
    if sharding is None:
        sharding = NamedSharding(host_mesh(), P())
    return Samples(**jax.device_put(arrays, sharding))


def host_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A 1-D `("batch",)` mesh over the first `num_devices` local devices (default all)."""
    devs = jax.local_devices()[: num_devices or None]
    return jax.sharding.Mesh(np.array(devs), ("batch",))


# ----- the epoch -----------------------------------------------------------------------------
def gather(data: Samples, idx: jax.Array) -> Batch:
    """Rows `idx [B]` of a sample set as a `Batch`."""
    take = lambda x: x[idx]  # noqa: E731
    return Batch(
        obs={"proprio": take(data.proprio), "objects": take(data.objects),
             "mask": take(data.mask)},
        instruction=data.embeddings[take(data.instruction)],
        instruction_id=take(data.instruction),
        actions=take(data.actions), valid=take(data.valid), trace=take(data.trace),
        trace_valid=take(data.trace_valid), weight=take(data.weight),
    )


def weighted_mean(x: jax.Array, w: jax.Array) -> jax.Array:
    """`Σ w x / max(Σ w, 1)`: the mean over real samples of a minibatch `[B]`."""
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


LossFn = Callable[[Any, Any, Batch, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


def make_train_epoch(loss_fn: LossFn, optimizer: optax.GradientTransformation,
                     batch_size: int, *, mesh: jax.sharding.Mesh | None = None,
                     donate: bool = True, max_traces: int | None = None,
                     compiler_options: dict[str, Any] | None = None):
    """A jitted `epoch(state, frozen, data, key) -> (state, metrics)`.

    Args:
      loss_fn: `(trainable, frozen, batch, key) -> (loss, metrics)`; metrics a dict of scalars.
      optimizer: updates the trainable pytree only.
      batch_size: minibatch rows B (sharded over `mesh` when its size divides B).
      mesh: `("batch",)` mesh to shard each minibatch over (None: no constraint).
      donate: donate the input `TrainState` buffers (the caller must use the returned state).
      max_traces: if set, `chex.assert_max_traces` guard: tracing the epoch more often raises
        (a silent recompile — new shapes, dtypes or pytree structure — becomes an error).
      compiler_options: XLA options for this program only (`jax.jit(compiler_options=…)`),
        e.g. `{"xla_cpu_use_fusion_emitters": True}`, which `sc_jax.runtime` turns off for the
        whole process (MJX's hinge chains). None: the process's flags. Measured candidates:
        `benchmarks/train_variants.py`, `benchmarks/lora_fit.py --xla-option`.

    Returns:
      `epoch`; its metrics are `[capacity // B]` per-step arrays with `"active"` (1 for the
      steps that updated) — `summarize` averages them.
    """
    batch_sharding = None
    if mesh is not None and mesh.size > 1 and batch_size % mesh.size == 0:
        batch_sharding = NamedSharding(mesh, P("batch"))

    def one_step(state: TrainState, frozen, data: Samples, idx, key):
        batch = gather(data, idx)
        if batch_sharding is not None:
            batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.trainable, frozen, batch, key)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        trainable = optax.apply_updates(state.trainable, updates)
        metrics = {"loss": loss, **metrics, "grad_norm": optax.tree.norm(grads)}
        return TrainState(trainable, opt_state, state.step + 1), metrics

    def epoch(state: TrainState, frozen, data: Samples, key):
        if data.capacity % batch_size:
            raise ValueError(f"capacity {data.capacity} is not a multiple of batch {batch_size}")
        steps = data.capacity // batch_size
        k_perm, k_steps = jax.random.split(key)
        # Real samples first, in a random order; padding (weight 0) last.
        order = jnp.where(data.weight > 0, jax.random.uniform(k_perm, data.weight.shape), 2.0)
        perm = jnp.argsort(order)
        active = (data.count + batch_size - 1) // batch_size
        shapes = jax.eval_shape(one_step, state, frozen, data, perm[:batch_size], k_steps)[1]

        def body(state, i):
            idx = jax.lax.dynamic_slice(perm, (i * batch_size,), (batch_size,))
            k = jax.random.fold_in(k_steps, i)
            state, metrics = jax.lax.cond(
                i < active,
                lambda s: one_step(s, frozen, data, idx, k),
                lambda s: (s, jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), shapes)),
                state)
            return state, {**metrics, "active": (i < active).astype(jnp.float32)}

        return jax.lax.scan(body, state, jnp.arange(steps))

    if max_traces is not None:
        epoch = chex.assert_max_traces(epoch, n=max_traces)
    return jax.jit(epoch, donate_argnums=(0,) if donate else (),
                   compiler_options=compiler_options)


def with_ema(optimizer: optax.GradientTransformation, decay: float
             ) -> optax.GradientTransformation:
    """`optimizer` that also keeps an exponential moving average of the updated parameters.

    Its state is `(inner_state, (t, m))`: after the t-th update p_t (the parameters the update
    produces), m_t = d·m_{t−1} + (1 − d)·p_t with m_0 = 0, and `ema_params` returns the
    bias-corrected m_t / (1 − d^t) (as Adam corrects its moments), a weighted mean of
    p_1 … p_t. The updates are `optimizer`'s unchanged, so training follows the same iterates;
    only what `ema_params` reads differs. `decay = 0` returns `optimizer` itself.
    """
    if decay == 0:
        return optimizer
    if not 0.0 < decay < 1.0:
        raise ValueError(f"EMA decay must be in [0, 1), got {decay}")

    def init(params):
        return optimizer.init(params), (jnp.zeros((), jnp.int32),
                                        jax.tree.map(jnp.zeros_like, params))

    def update(grads, state, params=None):
        inner, (t, m) = state
        updates, inner = optimizer.update(grads, inner, params)
        new = optax.apply_updates(params, updates)
        m = jax.tree.map(lambda a, p: decay * a + (1.0 - decay) * p, m, new)
        return updates, (inner, (t + 1, m))

    return optax.GradientTransformation(init, update)


def ema_params(state: TrainState, decay: float) -> Any:
    """What a training run with `with_ema(…, decay)` yields: the bias-corrected moving
    average of its iterates (`state.trainable` itself when `decay` is 0 or no step was taken)."""
    if decay == 0:
        return state.trainable
    t, m = state.opt_state[1]
    t = int(t)
    if t == 0:
        return state.trainable
    c = 1.0 / (1.0 - decay ** t)
    return jax.tree.map(lambda a: a * c, m)


def make_optimizer(train) -> optax.GradientTransformation:
    """The configured optimiser: Adam at `train.lr` (SPEC §7), with the EMA of `train.ema`.
    `train`: a `TrainConfig`, or any config with those two fields (`oracle.OracleConfig`)."""
    return with_ema(optax.adam(train.lr), train.ema)


def stage_epoch(loss_fn: LossFn, train: TrainConfig):
    """A continual method's compiled stage epoch: `make_train_epoch` of `loss_fn` on scenes
    shifted by `train.shift` (`shifted_loss`) with the configured optimiser
    (`make_optimizer`), batch size and host sharding (`train.shard`; without it the epoch
    runs on one device, `on_one_device`)."""
    return placed_epoch(shifted_loss(loss_fn, train.shift), make_optimizer(train),
                        train.batch_size, train.shard)


def placed_epoch(loss_fn: LossFn, optimizer: optax.GradientTransformation, batch_size: int,
                 shard: bool):
    """`make_train_epoch`, each minibatch split over the host devices (`shard`) or the whole
    epoch on one device (`on_one_device`)."""
    if shard:
        return make_train_epoch(loss_fn, optimizer, batch_size, mesh=host_mesh())
    return on_one_device(make_train_epoch(loss_fn, optimizer, batch_size))


def on_one_device(epoch):
    """`epoch(state, frozen, data, key)` with its inputs moved to the first local device.

    The sample sets and the optimiser state are replicated over the host devices
    (`to_device`, `init_state`); an epoch without a batch sharding given such inputs runs its
    whole computation once on every device, at the cost of all of them: on the 2-core machine
    of 2026-12-25, `train.py demo --stream S1 S4 S12 S13 --train.no-shard` so trained S12 in
    62 s (Seq-FT) where the sharded epoch took 35 s. Moved to one device it computes them once
    (`tests/test_training.py`: the same state up to rounding, on one device); at the `demo`
    batch of 32 that is no slower than the sharded epoch: `benchmarks/shard_epoch.py`, medians
    of five beside a training run, one device 0.95×, replicated 1.39× the sharded epoch's time
    (`reports/shard_epoch_2026-12-25.json`)."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def run(state, frozen, data, key):
        state, frozen, data = jax.device_put((state, frozen, data), device)
        return epoch(state, frozen, data, key)

    return run


# ----- scene-shift augmentation --------------------------------------------------------------
SHIFT_SALT = 0x5C1F7  # folded into a step's key for the shifts: the loss keeps its own key
MAX_SHIFT = 0.2  # m: the largest shift half-range accepted (the scenes span about ±0.3 m)


def check_shift(shift: float, name: str = "shift") -> None:
    """Refuse a negative or absurd shift half-range (m; above `MAX_SHIFT`)."""
    if not 0.0 <= shift <= MAX_SHIFT:
        raise ValueError(f"{name} must be in [0, {MAX_SHIFT:g}] m, got {shift}")


def shift_scenes(obs: dict, key: jax.Array, shift: float) -> dict:
    """Each observation of a batch (`proprio [B, PROPRIO_DIM]`, `objects [B, S, OBJECT_DIM]`,
    `mask [B, S]`) with its scene moved rigidly by an independent uniform offset in
    `[-shift, shift]²` m in the table plane (z unchanged; `tasks.obs.translate`).

    The actions are deltas from the measured pose towards waypoints placed on the objects and
    the trace is relative to the TCP, so a sample's targets hold for its moved scene: the
    policy sees each demonstration step at many positions of the table instead of one.
    """
    lead = obs["proprio"].shape[:-1]
    xy = jax.random.uniform(key, lead + (2,), minval=-shift, maxval=shift)
    return obs_lib.translate(obs, jnp.concatenate([xy, jnp.zeros(lead + (1,))], axis=-1))


def shifted_loss(loss_fn: LossFn, shift: float) -> LossFn:
    """`loss_fn` on `shift_scenes` of each minibatch (the shifts drawn from the step's key
    folded with `SHIFT_SALT`; `loss_fn` gets the step's key unchanged); `loss_fn` itself when
    `shift` is 0."""
    check_shift(shift)
    if not shift:
        return loss_fn

    def loss(trainable, frozen, batch: Batch, key):
        obs = shift_scenes(batch.obs, jax.random.fold_in(key, SHIFT_SALT), shift)
        return loss_fn(trainable, frozen, batch.replace(obs=obs), key)

    return loss


def make_evaluate(loss_fn: LossFn, batch_size: int = 512):
    """A jitted `evaluate(trainable, frozen, data, key) -> metrics` over all real samples.

    The metrics of `loss_fn` averaged over every real sample of `data` (e.g. held-out
    validation), in order, with the same fixed-shape scan as the epoch.
    """

    def evaluate(trainable, frozen, data: Samples, key):
        steps = -(-data.capacity // batch_size)
        rows = jnp.arange(steps * batch_size).reshape(steps, batch_size)

        def body(_, r):
            batch = gather(data, jnp.minimum(r, data.capacity - 1))
            batch = batch.replace(weight=batch.weight * (r < data.count))
            _, m = loss_fn(trainable, frozen, batch, key)
            w = jnp.sum(batch.weight)
            return None, (jax.tree.map(lambda v: v * w, m), w)

        _, (sums, w) = jax.lax.scan(body, None, rows)
        total = jnp.maximum(jnp.sum(w), 1.0)
        return jax.tree.map(lambda v: jnp.sum(v) / total, sums)

    return jax.jit(evaluate)


def init_state(trainable: Any, optimizer: optax.GradientTransformation,
               sharding: jax.sharding.Sharding | None = None) -> TrainState:
    """Optimiser state for `trainable`, both put on `sharding` (default replicated)."""
    if sharding is None:
        sharding = NamedSharding(host_mesh(), P())
    trainable = jax.device_put(trainable, sharding)
    return TrainState(trainable, jax.device_put(optimizer.init(trainable), sharding),
                      jax.device_put(jnp.zeros((), jnp.int32), sharding))


def summarize(metrics: dict[str, jax.Array]) -> dict[str, float]:
    """Mean of every per-step metric over the active steps of one epoch (host floats)."""
    m = jax.device_get(metrics)
    active = np.asarray(m["active"])
    n = max(float(active.sum()), 1.0)
    return {k: float((np.asarray(v) * active).sum() / n) for k, v in m.items() if k != "active"}


def fit(epoch_fn, state: TrainState, frozen: Any, data: Samples, key: jax.Array, epochs: int,
        *, progress: bool = True, desc: str = "train") -> tuple[TrainState, list[dict]]:
    """Run `epochs` jitted epochs (keys `fold_in(key, e)`); returns the state and summaries.

    The host syncs once per epoch (for the progress bar and the summary), never inside one.
    """
    from tqdm import tqdm

    history = []
    bar = tqdm(range(epochs), desc=desc, unit="epoch", disable=not progress, leave=False)
    for e in bar:
        t0 = time.perf_counter()
        state, metrics = epoch_fn(state, frozen, data, jax.random.fold_in(key, e))
        summary = summarize(metrics)
        summary["seconds"] = time.perf_counter() - t0
        history.append(summary)
        bar.set_postfix(loss=f"{summary['loss']:.3f}")
    return state, history


# ----- behaviour cloning loss ----------------------------------------------------------------
def bc_loss(config: policy_lib.PolicyConfig, *, train: str = "adapters",
            trace_weight: float = 0.0, gates: policy_lib.Gates = None) -> LossFn:
    """Eq. 4 (+ the optional trace term) as a `loss_fn` for `make_train_epoch`.

    Args:
      config: the policy architecture.
      train: `"adapters"` — trainable = adapter pytree, frozen = base params (the oracle);
        `"base"` — trainable = base params, frozen unused (pretraining).
      trace_weight: weight of `policy.trace_loss`.
      gates: fixed gates for the adapters (None: every layer injects).
    """
    if train not in ("adapters", "base"):
        raise ValueError(f"train must be 'adapters' or 'base', not {train!r}")

    def loss_fn(trainable, frozen, batch: Batch, key):
        params, adapters = (frozen, trainable) if train == "adapters" else (trainable, None)
        logits, aux = policy_lib.apply(params, adapters, gates, batch.obs,
                                               batch.instruction, config=config)
        return bc_terms(logits, aux, batch, config, trace_weight)

    return loss_fn


def bc_terms(logits: jax.Array, aux: dict, batch: Batch, config: policy_lib.PolicyConfig,
             trace_weight: float = 0.0) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`bc_loss`'s `(loss, metrics)` from the policy's output on `batch` (`policy.apply`'s
    logits and aux), for a loss that adds its own terms to it (`methods.lwf`)."""
    nll = policy_lib.batch_nll(logits, batch.actions, batch.valid, config)
    acc = jax.vmap(policy_lib.token_accuracy)(logits, batch.actions, batch.valid)
    metrics = {"nll": weighted_mean(nll, batch.weight),
               "token_acc": weighted_mean(acc, batch.weight)}
    loss = metrics["nll"]
    if trace_weight:
        tr = jax.vmap(functools.partial(policy_lib.trace_loss, config=config))(
            aux["trace"], batch.trace, batch.trace_valid)
        metrics["trace"] = weighted_mean(tr, batch.weight)
        loss = loss + trace_weight * metrics["trace"]
    return loss, metrics
