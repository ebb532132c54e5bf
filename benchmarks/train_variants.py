"""Candidate speed-ups of the LoRA training step, against the project's epoch in the same run.

    python benchmarks/train_variants.py [--preset default] [--batch 128] [--repeats 8]

Issue 5 asks for one skill's LoRA in ≤ 60 s at the default data size; S11 takes 88.5 s
(`reports/lora_fit.json`), so the step would have to run ~1.5× as fast. Each variant below
trains the same synthetic samples (`train_throughput.lora_problem`, 8192 rows, B ≠ 0) from the
same state with the same keys, compiled first and then timed interleaved (A, B, C, …, A, B,
C, …; the first round warms up):
- `default`: `training.make_train_epoch(training.bc_loss(cfg))`, the minibatch sharded over
  the host devices (what the oracle and the methods run);
- `fast_math`: the same lowered epoch compiled with `xla_cpu_enable_fast_math` (per program,
  through `compiler_options`: the MJX rollouts would keep their flags);
- `fusion_emitters`: the same lowered epoch compiled with `xla_cpu_use_fusion_emitters=true`
  (per program: `sc_jax.runtime` turns the emitters off for the whole process, for MJX's hinge
  chains; the training step has none). Not the same arithmetic (its NLLs differ from the
  first step);
- `eigen_one_thread`: the same with `xla_cpu_multi_thread_eigen=false` (the two host devices
  already occupy both cores);
- `one_psum`: the step under `jax.shard_map`, each device differentiating the sum of its rows'
  losses over the global weight and the gradient reduced as one raveled vector — one
  all-reduce per step instead of XLA:CPU's one per gradient array (`train_profile.py`: 17% of
  the device time in the all-reduce and its rendezvous);
- `plain` / `plain_merged`: the forward written in plain `jax.numpy` (`train_throughput.
  plain_apply`), with the low-rank term added as `s·(x Aᵀ) Bᵀ` or folded into the kernel
  (`W + s·AᵀBᵀ`, one product per adapted map); `plain_merged` is compared with `plain`;
- `ndtr_labels`: the soft labels through `jax.scipy.stats.norm.cdf` (erf and erfc, selected),
  as `policy.soft_labels` computed them until 2026-12-21 (now Φ from erf alone);
- `slots4`: the same samples (4 objects each) in 4 object slots instead of 8, as
  `training.to_device` now keeps them for a skill with 4 objects (fewer tokens per sample).

Prints one JSON object: per variant its median samples/s, the ratio to its baseline, and the
largest difference of its per-step NLL from the baseline's over the epoch (0: the same
arithmetic; ~1e-6: a reordering of float sums).
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax.sharding import PartitionSpec as P

from sc_jax import policy as policy_lib
from sc_jax import runtime, training


def one_psum_epoch(cfg, optimizer, batch_size: int, mesh):
    """`make_train_epoch`'s epoch (same permutation, same steps) with one gradient all-reduce."""

    def grads(adapters, params, batch):
        w_all = jax.lax.psum(jnp.sum(batch.weight), "batch")

        def loss(ad):
            logits, _ = policy_lib.apply(params, ad, None, batch.obs, batch.instruction,
                                         config=cfg)
            nll = policy_lib.batch_nll(logits, batch.actions, batch.valid, cfg)
            return jnp.sum(nll * batch.weight) / jnp.maximum(w_all, 1.0)

        value, g = jax.value_and_grad(loss)(adapters)
        flat, unravel = ravel_pytree(g)
        total = jax.lax.psum(jnp.concatenate([flat, value[None]]), "batch")
        return unravel(total[:-1]), total[-1]

    sharded = jax.shard_map(grads, mesh=mesh, in_specs=(P(), P(), P("batch")),
                            out_specs=(P(), P()), check_vma=False)

    def epoch(state, frozen, data, key):
        k_perm, _ = jax.random.split(key)
        order = jnp.where(data.weight > 0, jax.random.uniform(k_perm, data.weight.shape), 2.0)
        perm = jnp.argsort(order)

        def body(state, i):
            batch = training.gather(data, jax.lax.dynamic_slice(perm, (i * batch_size,),
                                                                (batch_size,)))
            g, nll = sharded(state.trainable, frozen, batch)
            updates, opt_state = optimizer.update(g, state.opt_state, state.trainable)
            trainable = optax.apply_updates(state.trainable, updates)
            return training.TrainState(trainable, opt_state, state.step + 1), {"nll": nll}

        return jax.lax.scan(body, state, jnp.arange(data.capacity // batch_size))

    return jax.jit(epoch)


def ndtr_soft_labels(actions, num_bins: int, sigma: float):
    """`policy.soft_labels` as it was until 2026-12-21: Φ by `jax.scipy.stats.norm.cdf`."""
    if sigma == 0:
        return jax.nn.one_hot(policy_lib.discretize(actions, num_bins), num_bins)
    edges = -1.0 + jnp.arange(num_bins + 1) * (2.0 / num_bins)
    edges = edges.at[0].set(-jnp.inf).at[-1].set(jnp.inf)
    a = jnp.clip(actions, -1.0, 1.0)[..., None]
    cdf = jax.scipy.stats.norm.cdf((edges - a) / (sigma * 2.0 / num_bins))
    return cdf[..., 1:] - cdf[..., :-1]


def main() -> None:
    runtime.configure()
    from train_throughput import (
        CAPACITY,
        lora_problem,
        plain_lora_loss,
        problem_parser,
        synthetic_samples,
    )

    ap = problem_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=8)
    args = ap.parse_args()
    cfg, data, params, adapters, opt = lora_problem(args.preset)
    mesh = training.host_mesh()
    state = training.init_state(adapters, opt)
    key = jax.random.key(0)

    data4 = synthetic_samples(cfg, slots=4)
    inputs = {"slots4": data4}  # the variants that train on other inputs than `data`

    def lowered(loss, samples=data):
        return training.make_train_epoch(loss, opt, args.batch, mesh=mesh,
                                         donate=False).lower(state, params, samples, key)

    def ndtr_lowered():
        # The labels are a trace-time global of `policy.action_nll`: swapped while tracing.
        current = policy_lib.soft_labels
        policy_lib.soft_labels = ndtr_soft_labels
        try:
            return lowered(training.bc_loss(cfg))
        finally:
            policy_lib.soft_labels = current

    default = lowered(training.bc_loss(cfg))
    compiled = {
        "default": default.compile(),
        "fast_math": default.compile(compiler_options={"xla_cpu_enable_fast_math": True}),
        "fusion_emitters": default.compile(
            compiler_options={"xla_cpu_use_fusion_emitters": True}),
        "eigen_one_thread": default.compile(
            compiler_options={"xla_cpu_multi_thread_eigen": False}),
        "one_psum": one_psum_epoch(cfg, opt, args.batch, mesh).lower(
            state, params, data, key).compile(),
        "plain": lowered(plain_lora_loss(cfg)).compile(),
        "plain_merged": lowered(plain_lora_loss(cfg, merge=True)).compile(),
        "ndtr_labels": ndtr_lowered().compile(),
        "slots4": lowered(training.bc_loss(cfg), data4).compile(),
    }
    baseline = {k: "default" for k in compiled} | {"plain_merged": "plain"}
    times = {k: [] for k in compiled}
    nll = {}
    for r in range(args.repeats + 1):
        for name, exe in compiled.items():
            t0 = time.perf_counter()
            _, metrics = jax.block_until_ready(exe(state, params, inputs.get(name, data),
                                                   key))
            if r:
                times[name].append(time.perf_counter() - t0)
            nll[name] = np.asarray(metrics["nll"])
    sps = {k: CAPACITY / float(np.median(v)) for k, v in times.items()}
    print(json.dumps({
        "machine": runtime.machine(),
        "preset": args.preset, "batch": args.batch, "devices": len(jax.local_devices()),
        "samples": CAPACITY, "repeats": args.repeats,
        "variants": {k: {"samples_per_s": round(sps[k]), "baseline": baseline[k],
                         "ratio": round(sps[k] / sps[baseline[k]], 3),
                         "max_nll_diff": float(np.max(np.abs(nll[k] - nll[baseline[k]])))}
                     for k in compiled},
        "note": "2 shared CPU cores: ratios within this run are meaningful, absolute rates "
                "drift with the other processes' load"}, indent=1))


if __name__ == "__main__":
    main()
