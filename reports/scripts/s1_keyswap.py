"""S1 LoRA trained the oracle's way (bc_loss, no gates) under SC's seed-3 stage-1 keys vs the
oracle's seed-3 keys, init and minibatch order swapped; evaluated on the oracle's seed-3 episodes."""
import json, sys
sys.path.insert(0, "/work/main")
from sc_jax import runtime
runtime.configure()
import jax, jax.numpy as jnp, numpy as np
import tasks, train as train_mod
from tasks import runner, dataset
from sc_jax import oracle as oracle_lib, agent, policy as policy_lib, training

run = "runs/demo_s3"
cfg, _ = train_mod.load_run(run)
ocfg = oracle_lib.config_for(cfg.data, cfg.train, base="runs/base_demo", out="/tmp/o", report="/tmp/r.md", progress=False)
orc = oracle_lib.Oracle(ocfg)
pc = orc.policy
demos = dataset.load("data/demos", "S1")
data, k_init_or, k_fit_or = orc.training_set(demos, 3)
seeds = [int(a) for a in sys.argv[1:]] or [3]
env = tasks.make("S1")
key_ep = oracle_lib.episode_key(3, "S1")
eps = runner.sample_episodes(env, key_ep, 200, "test")
ctx = orc.context(env, eps)
for sd in seeds:
    sk = train_mod.stage_key(cfg.__class__(**{**cfg.__dict__, "seed": sd}), "skillscrafter", 0)
    k_a, k_h, k_train = jax.random.split(sk, 3)
    combos = {"sc_init+sc_order": (k_a, k_train)} if sd != 3 else {"sc_init+sc_order": (k_a, k_train), "sc_init+or_order": (k_a, k_fit_or), "or_init+sc_order": (k_init_or, k_train), "or_init+or_order": (k_init_or, k_fit_or)}
    for name, (ki, kf) in combos.items():
        ad = policy_lib.init_adapters(ki, pc, ocfg.rank)
        state = training.init_state(ad, orc.opt)
        state, hist = training.fit(orc.epoch, state, orc.params, data, kf, ocfg.epochs, progress=False)
        res = runner.rollout(agent.make_agent(pc, 1), env, key_ep, 200, episodes=eps, params=agent.agent_params(orc.params, state.trainable), context=ctx)
        print(json.dumps({"sc_seed": sd, "combo": name, "success": float(np.mean(np.asarray(res.success))), "nll": round(hist[-1]["nll"], 4)}), flush=True)
