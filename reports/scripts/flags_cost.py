"""The LoRA epoch compiled with per-program XLA options: speed and bitwise equality."""
import json, sys, time
sys.path.insert(0, "/work/main/benchmarks"); sys.path.insert(0, "/work/main")
from sc_jax import runtime
runtime.configure(cache_dir=None)
import jax, jax.numpy as jnp, numpy as np
from sc_jax import training
from train_throughput import lora_problem

cfg, data, params, adapters, opt = lora_problem("default")
mesh = training.host_mesh()
state = training.init_state(adapters, opt)
key = jax.random.key(0)
low = training.make_train_epoch(training.bc_loss(cfg), opt, 128, mesh=mesh, donate=False).lower(state, params, data, key)
variants = {"default": {}, "fusion_emitters": {"xla_cpu_use_fusion_emitters": True}}
for extra in sys.argv[1:]:
    k, v = extra.split("=")
    variants[k] = {k: {"true": True, "false": False}.get(v, v)}
ex = {}
for k, o in variants.items():
    try:
        ex[k] = low.compile(compiler_options=o) if o else low.compile()
    except Exception as e:
        print(k, "failed", repr(e)[:200])
times = {k: [] for k in ex}; out = {}
for r in range(11):
    for k, e in ex.items():
        t0 = time.perf_counter(); s, m = jax.block_until_ready(e(state, params, data, key))
        if r: times[k].append(time.perf_counter() - t0)
        out[k] = s
med = {k: float(np.median(v)) for k, v in times.items()}
res = {k: {"median_s": round(med[k], 3), "speed_vs_default": round(med["default"] / med[k], 3),
           "bitwise_equal": all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(out["default"].trainable), jax.tree.leaves(out[k].trainable)))} for k in ex}
print(json.dumps(res, indent=1))
