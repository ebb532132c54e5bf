"""Does the token-accuracy metric cost training time? Same epoch with and without it."""
import json, sys, time
sys.path.insert(0, "/work/main/benchmarks"); sys.path.insert(0, "/work/main")
from sc_jax import runtime
runtime.configure(cache_dir=None)
import jax, jax.numpy as jnp, numpy as np
from sc_jax import policy as policy_lib, training
from train_throughput import CAPACITY, lora_problem

cfg, data, params, adapters, opt = lora_problem("default")
mesh = training.host_mesh()
state = training.init_state(adapters, opt)
key = jax.random.key(0)

def nll_only(config):
    def loss_fn(trainable, frozen, batch, key):
        logits, aux = policy_lib.apply(frozen, trainable, None, batch.obs, batch.instruction, config=config)
        nll = policy_lib.batch_nll(logits, batch.actions, batch.valid, config)
        m = {"nll": training.weighted_mean(nll, batch.weight)}
        return m["nll"], m
    return loss_fn

def comp(loss):
    return training.make_train_epoch(loss, opt, 128, mesh=mesh, donate=False).lower(state, params, data, key).compile()
import dataclasses
cfg0 = dataclasses.replace(cfg, label_sigma=0.0)
ex = {"default": comp(training.bc_loss(cfg)), "nll_only": comp(nll_only(cfg)), "onehot_nll_only": comp(nll_only(cfg0))}
times = {k: [] for k in ex}; out = {}
for r in range(9):
    for k, e in ex.items():
        t0 = time.perf_counter(); s, m = jax.block_until_ready(e(state, params, data, key))
        if r: times[k].append(time.perf_counter() - t0)
        out[k] = (s, m)
same = all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(out["default"][0].trainable), jax.tree.leaves(out["nll_only"][0].trainable)))
med = {k: float(np.median(v)) for k, v in times.items()}
print(json.dumps({"median_s": med, "ratio_default_over_nll_only": med["default"] / med["nll_only"], "ratio_nll_only_over_onehot": med["nll_only"] / med["onehot_nll_only"], "adapters_bitwise_equal": same,
                  "max_nll_diff": float(np.max(np.abs(np.asarray(out["default"][1]["nll"]) - np.asarray(out["nll_only"][1]["nll"]))))}, indent=1))
