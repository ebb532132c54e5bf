"""Training throughput of the default policy, its FLOPs, and model FLOPs utilisation.

    python benchmarks/train_throughput.py [--preset default] [--repeats 5]

Prints one JSON object:
- `samples_per_s`: LoRA training (the oracle's / SkillsCrafter's step: rank 8, batch 128,
  minibatch sharded over the host devices) and full-parameter training (pretraining), each
  the median over `repeats` jitted epochs of 8192 samples;
- `flops_per_sample`: XLA's count for one training sample (fwd + bwd, from the compiled
  step's cost analysis) and the analytic forward count (`policy.flops_per_sample`);
- `matmul_gflops`: the machine's f32 matmul throughput measured in the same run (2048³ on
  every host device at once), and `mfu` = achieved training FLOP/s ÷ that;
- `plain_vs_flax`: the same LoRA training step with the forward pass written in plain
  `jax.numpy` over the same parameter tree (checked equal to the Flax module's output), its
  samples/s and the ratio flax/plain (≥ 1 means the Flax module is not slower);
- `shard_speedup`: LoRA samples/s with the minibatch sharded over the devices ÷ unsharded
  (no sharding constraint on replicated inputs: every device computes the whole minibatch);
- `one_device_over_sharded`: LoRA samples/s with the samples, parameters and step on the
  first device alone (XLA's intra-op threads are the only parallelism; no all-reduce) ÷ the
  sharded step's.

Every variant is compiled first and then timed interleaved (A, B, A, B, …): the machine is
shared, so ratios within a run are meaningful and absolute numbers drift.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sc_jax import lora, runtime, training
from sc_jax import policy as policy_lib
from tasks import obs as obs_lib

CAPACITY = 8192


def synthetic_samples(config: policy_lib.PolicyConfig, n: int = CAPACITY,
                      slots: int = obs_lib.MAX_OBJECTS) -> training.Samples:
    """`n` random samples with 4 objects each, kept in `slots` object slots (default all 8,
    the most tokens a sample has: a skill with 4 objects trains on 4, `training.to_device`)."""
    rng = np.random.default_rng(0)
    mask = (np.arange(obs_lib.MAX_OBJECTS) < 4).astype(np.float32)[None].repeat(n, 0)
    host = {
        "proprio": rng.standard_normal((n, obs_lib.PROPRIO_DIM)).astype(np.float32),
        "objects": (rng.standard_normal((n, obs_lib.MAX_OBJECTS, obs_lib.OBJECT_DIM))
                    * mask[..., None]).astype(np.float32),
        "mask": mask,
        "instruction": rng.integers(0, 20, n).astype(np.int32),
        "embeddings": rng.standard_normal((20, config.text_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, config.chunk, 5)).astype(np.float32),
        "valid": np.ones((n, config.chunk), np.float32),
        "trace": np.zeros((n, config.chunk, 3), np.float32),
        "trace_valid": np.ones((n, config.chunk), np.float32),
    }
    return training.to_device(host, capacity=n, slots=slots)


def demo_stage_problem(rows: int, slots: int, batch: int = 32, **train):
    """`(policy config, samples, base params, TrainConfig)` of a stage-epoch benchmark: the
    default policy, `rows` synthetic samples in `slots` object slots, a random base and the
    `demo` preset's optimisation (Adam 1e-3, weight EMA 0.99, one epoch of minibatches of
    `batch`); `train`: other `TrainConfig` fields (e.g. `shard`)."""
    config = policy_lib.PRESETS["default"]
    return (config, synthetic_samples(config, n=rows, slots=slots),
            policy_lib.init_params(jax.random.key(0), config),
            training.TrainConfig(lr=1e-3, epochs=1, batch_size=batch, ema=0.99, **train))


# ----- the same forward pass in plain jax.numpy ----------------------------------------------
def _ln(x, p, eps):
    m = jnp.mean(x, -1, keepdims=True)
    v = jnp.mean(jnp.square(x - m), -1, keepdims=True)
    return (x - m) * jax.lax.rsqrt(v + eps) * p["scale"] + p["bias"]


def _dense(x, p, adapter=None, scale=0.0, gate=1.0, merge=False):
    if adapter is None:
        return x @ p["kernel"] + p["bias"]
    if merge:  # one product with W + s·g·AᵀBᵀ (Eq. 6 with the low-rank term folded into W)
        return x @ (p["kernel"] + (scale * gate) * (adapter.A.T @ adapter.B.T)) + p["bias"]
    return lora.apply(x, p["kernel"], adapter, scale, gate) + p["bias"]


def plain_apply(params, adapters, obs, instruction, config, merge=False):
    """`policy.apply` (batched, gates ≡ 1) without Flax: logits `[B, chunk, 5, bins]`.

    `merge`: every adapted map multiplies by `W + s·AᵀBᵀ` (formed once per step) instead of
    adding `s·(x Aᵀ) Bᵀ` to `x W` (`lora.apply`): the same function, fewer and larger products.
    """
    c = config
    b, n_obj = obs["objects"].shape[:2]
    d, h = c.d_model, c.num_heads
    m = jnp.mean(instruction, -1, keepdims=True)
    instruction = (instruction - m) * jax.lax.rsqrt(
        jnp.mean(jnp.square(instruction - m), -1, keepdims=True) + c.layer_norm_eps)
    tokens = jnp.concatenate([
        _dense(instruction, params["embed_instruction"])[:, None],
        _dense(obs["proprio"], params["embed_proprio"])[:, None],
        _dense(obs["objects"].reshape(b * n_obj, -1), params["embed_object"]).reshape(
            b, n_obj, d) * (1.0 + _dense(instruction, params["condition_object"])[:, None]),
        jnp.broadcast_to(params["action_queries"], (b, c.chunk, d)),
    ], axis=1)
    valid = jnp.concatenate([jnp.ones((b, 2)), obs["mask"], jnp.ones((b, c.chunk))], axis=1)
    t = valid.shape[1]
    x = tokens.reshape(b * t, d)
    s = c.lora_scale
    for i in range(c.num_layers):
        p, a = params[f"layer_{i}"], adapters[i]
        y = _ln(x, p["ln_attn"], c.layer_norm_eps)
        q, k, v = (_dense(y, p[n], a[n], s, merge=merge).reshape(b, t, h, d // h)
                   for n in ("q", "k", "v"))
        logits = jnp.einsum("bqhc,bkhc->bhqk", q, k) / math.sqrt(d // h)
        logits = jnp.where(valid[:, None, None, :] > 0, logits, jnp.finfo(logits.dtype).min)
        att = jnp.einsum("bhqk,bkhc->bqhc", jax.nn.softmax(logits, axis=-1), v)
        x = x + _dense(att.reshape(b * t, d), p["o"], a["o"], s, merge=merge)
        y = _ln(x, p["ln_mlp"], c.layer_norm_eps)
        y = jax.nn.gelu(_dense(y, p["mlp_in"], a["mlp_in"], s, merge=merge))
        x = x + _dense(y, p["mlp_out"], a["mlp_out"], s, merge=merge)
    out = _ln(x.reshape(b, t, d)[:, -c.chunk:].reshape(b * c.chunk, d), params["ln_out"],
              c.layer_norm_eps)
    head = adapters[-1].get(policy_lib.HEAD)
    return _dense(out, params["action_head"], head, s, merge=merge).reshape(
        b, c.chunk, 5, c.num_bins)


def plain_lora_loss(config, merge=False):
    def loss_fn(adapters, params, batch, key):
        logits = plain_apply(params, adapters, batch.obs, batch.instruction, config, merge)
        nll = policy_lib.batch_nll(logits, batch.actions, batch.valid, config)
        m = training.weighted_mean(nll, batch.weight)
        return m, {"nll": m}

    return loss_fn


# ----- measurement ---------------------------------------------------------------------------
def problem_parser(doc: str) -> argparse.ArgumentParser:
    """The command line the training benchmarks share: `--preset` (policy) and `--batch`."""
    ap = argparse.ArgumentParser(description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", choices=sorted(policy_lib.PRESETS))
    ap.add_argument("--batch", type=int, default=128)
    return ap


def lora_problem(preset: str = "default", nonzero: bool = True):
    """The LoRA training problem these benchmarks time (also `train_profile.py`,
    `train_variants.py`): `(config, samples, base params, adapters, Adam)`.

    Synthetic samples (`CAPACITY` rows); rank-8 adapters from `policy.init_adapters`, shifted by
    0.01 when `nonzero` (B ≠ 0, so the low-rank term is not trivially zero).
    """
    cfg = policy_lib.PRESETS[preset]
    data = synthetic_samples(cfg)
    params = policy_lib.init_params(jax.random.key(0), cfg)
    adapters = policy_lib.init_adapters(jax.random.key(1), cfg)
    if nonzero:
        adapters = jax.tree.map(lambda x: x + 0.01, adapters)
    return cfg, data, params, adapters, optax.adam(1e-3)


def matmul_gflops(n: int = 2048, repeats: int = 5) -> dict:
    """f32 matmul GFLOP/s: one device alone, and every host device at once (sharded batch)."""
    devs = jax.local_devices()
    mesh = training.host_mesh()
    x1 = jnp.ones((n, n), jnp.float32)
    one = jax.jit(lambda a: a @ a)
    xs = jax.device_put(jnp.ones((len(devs), n, n), jnp.float32), NamedSharding(mesh, P("batch")))
    every = jax.jit(lambda a: jnp.einsum("bij,bjk->bik", a, a))
    out = {}
    for name, fn, x, flops in (("one_device", one, x1, 2 * n**3),
                               ("all_devices", every, xs, 2 * n**3 * len(devs))):
        jax.block_until_ready(fn(x))
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x))
            ts.append(time.perf_counter() - t0)
        out[name] = flops / float(np.median(ts)) / 1e9
    return out


def step_flops(loss, trainable, frozen, batch, batch_size: int) -> float:
    """XLA's FLOP count of one loss + gradient evaluation, per sample (optimiser excluded)."""
    grad = jax.jit(lambda t, f, b: jax.value_and_grad(loss, has_aux=True)(
        t, f, b, jax.random.key(0)))
    cost = grad.lower(trainable, frozen, batch).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"]) / batch_size if cost and "flops" in cost else float("nan")


def main() -> None:
    runtime.configure()  # before the first JAX computation: XLA flags, 2 host devices
    ap = problem_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg, data, params, adapters, opt = lora_problem(args.preset)  # B ≠ 0: a non-trivial check
    mesh = training.host_mesh()

    # The plain forward is the Flax module's, on the same parameters.
    batch = training.gather(data, jnp.arange(8))
    ref = policy_lib.apply(params, adapters, None, batch.obs, batch.instruction, config=cfg)[0]
    mine = plain_apply(params, adapters, batch.obs, batch.instruction, cfg)
    max_diff = float(jnp.max(jnp.abs(ref - mine)))
    if max_diff > 1e-4:
        raise AssertionError(f"plain forward differs from the Flax module by {max_diff}")

    variants = {
        "lora": (training.bc_loss(cfg, train="adapters"), adapters, params, mesh),
        "lora_unsharded": (training.bc_loss(cfg, train="adapters"), adapters, params, None),
        "lora_one_device": (training.bc_loss(cfg, train="adapters"), adapters, params, "one"),
        "lora_plain": (plain_lora_loss(cfg), adapters, params, mesh),
        "full": (training.bc_loss(cfg, train="base"), params, None, mesh),
    }
    compiled, states, compile_s, flops, inputs = {}, {}, {}, {}, {}
    for name, (loss, trainable, frozen, m) in variants.items():
        d, where = data, None
        if m == "one":  # everything on the first device: the step runs there alone
            m, dev = None, jax.local_devices()[0]
            d, trainable, frozen = jax.device_put((data, trainable, frozen), dev)
            where = jax.sharding.SingleDeviceSharding(dev)
        epoch = training.make_train_epoch(loss, opt, args.batch, mesh=m, donate=False)
        state = training.init_state(trainable, opt, where)
        t0 = time.perf_counter()
        lowered = epoch.lower(state, frozen, d, jax.random.key(0))
        exe = lowered.compile()
        compile_s[name] = time.perf_counter() - t0
        flops[name] = step_flops(loss, trainable, frozen, training.gather(
            d, jnp.arange(args.batch)), args.batch)
        compiled[name], states[name], inputs[name] = (exe, frozen), state, d
    times = {k: [] for k in variants}
    for r in range(args.repeats + 1):
        for name, (exe, frozen) in compiled.items():
            t0 = time.perf_counter()
            out = exe(states[name], frozen, inputs[name], jax.random.key(r))
            jax.block_until_ready(out)
            if r:  # the first round warms up
                times[name].append(time.perf_counter() - t0)
    sps = {k: CAPACITY / float(np.median(v)) for k, v in times.items()}
    mm = matmul_gflops()
    achieved = {k: sps[k] * flops[k] / 1e9 for k in ("lora", "full")}
    print(json.dumps({
        "machine": runtime.machine(),
        "preset": args.preset, "config": cfg.__dict__, "batch": args.batch,
        "devices": len(jax.local_devices()),
        "samples_per_s": {"lora": round(sps["lora"]), "full": round(sps["full"])},
        "flops_per_sample": {"lora_step_xla": flops["lora"], "full_step_xla": flops["full"],
                             "forward_analytic": policy_lib.flops_per_sample(cfg, 8)},
        "matmul_gflops": {k: round(v, 1) for k, v in mm.items()},
        "achieved_gflops": {k: round(v, 2) for k, v in achieved.items()},
        "mfu": {k: round(v / mm["all_devices"], 4) for k, v in achieved.items()},
        "plain_vs_flax": {"plain_samples_per_s": round(sps["lora_plain"]),
                          "flax_over_plain": round(sps["lora"] / sps["lora_plain"], 3),
                          "max_abs_output_diff": max_diff},
        "shard_speedup": round(sps["lora"] / sps["lora_unsharded"], 3),
        "one_device_over_sharded": round(sps["lora_one_device"] / sps["lora"], 3),
        "compile_seconds": {k: round(v, 1) for k, v in compile_s.items()},
        "epoch_seconds_median": {k: round(float(np.median(v)), 3) for k, v in times.items()},
        "note": "2 shared CPU cores: ratios within this run are meaningful, absolute rates "
                "drift with the other processes' load",
    }))


if __name__ == "__main__":
    main()
