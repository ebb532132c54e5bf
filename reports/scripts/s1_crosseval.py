"""S1: SkillsCrafter's stage-1 adapter (seed-3 run, KB v0001) vs the oracle's seed-3 adapter,
each through the oracle's rollout with and without the SC gate networks, on the oracle's seed-3
episodes and on the run's SR_gt episodes."""
import json, sys
sys.path.insert(0, "/work/main")
from sc_jax import runtime
runtime.configure()
import jax, jax.numpy as jnp, numpy as np
import tasks, train as train_mod
from tasks import runner
from sc_jax import oracle as oracle_lib, agent, knowledge, policy as policy_lib, evaluation
from sc_jax.methods import base as mbase

run = "runs/demo_s3"
cfg, _ = train_mod.load_run(run)
ocfg = oracle_lib.config_for(cfg.data, cfg.train, base="runs/base_demo", out="runs/oracle_s3", report="/tmp/r.md", progress=False)
orc = oracle_lib.Oracle(ocfg)
pc = orc.policy
kb = knowledge.KnowledgeBase.load(run + "/skillscrafter/kb", policy_lib.init_adapters(jax.random.key(0), pc), mbase.constant_gates(pc), base_hash=knowledge.tree_hash(orc.params), version="v0001")
e = kb.entries[0]; assert e.skill_id == "S1"
sc_ad, sc_gates = e.adapters, e.gates
or_ad, _ = orc.adapter("S1", 3)
env = tasks.make("S1")
out = {}
for ep_name, key in (("oracle_eps", oracle_lib.episode_key(3, "S1")),):
    eps = runner.sample_episodes(env, key, 200, "test")
    ctx = orc.context(env, eps)
    for name, ad, g in (("sc_adapter_no_gates", sc_ad, None), ("sc_adapter_sc_gates", sc_ad, sc_gates), ("oracle_adapter", or_ad, None), ("oracle_adapter_sc_gates", or_ad, sc_gates)):
        res = runner.rollout(agent.make_agent(pc, 1), env, key, 200, episodes=eps, params=agent.agent_params(orc.params, ad, g), context=ctx)
        out[f"{ep_name}/{name}"] = float(np.mean(np.asarray(res.success)))
        print(f"{ep_name}/{name}", out[f"{ep_name}/{name}"], flush=True)
print(json.dumps(out))
