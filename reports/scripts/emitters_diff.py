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
t0=time.perf_counter(); a = low.compile(); ta=time.perf_counter()-t0
t0=time.perf_counter(); b = low.compile(compiler_options={"xla_cpu_use_fusion_emitters": True}); tb=time.perf_counter()-t0
sa, ma = a(state, params, data, key); sb, mb = b(state, params, data, key)
d = [float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(sa.trainable), jax.tree.leaves(sb.trainable))]
scale = [float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(sa.trainable)]
print(json.dumps({"compile_s": [ta, tb], "max_abs_diff": max(d), "max_rel": max(x/(s+1e-12) for x, s in zip(d, scale)),
  "nll_diff": float(np.max(np.abs(np.asarray(ma["nll"]) - np.asarray(mb["nll"])))), "nll_first_diff_step": int(np.argmax(np.asarray(ma["nll"]) != np.asarray(mb["nll"])))}))
